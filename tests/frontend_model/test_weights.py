"""The shipped weights (the main model and the NoPerceiver ablation's CNN encoder): load
weights-only, fit in 5 MB together, beat an untrained model of the same variant on unseen pairs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from frontend_model.calibrator import Calibrator
from frontend_model.model import GPCModel
from frontend_model.train import DEFAULT_WEIGHTS, load_default_model, weights_path
from gpc_server.frontend.evaluation import pose_errors
from gpc_server.frontend.training_data import BENCH_SEEDS, sample_pairs, simulate_keyframes


def _yaw_errors_deg(model: GPCModel, pairs) -> np.ndarray:
    cal = Calibrator(model=model)
    T = np.array(
        [
            cal.calibrate(a, b, pairs.sensor).T_a_b
            for a, b in zip(pairs.scans_a, pairs.scans_b, strict=True)
        ]
    )
    return pose_errors(T, pairs.T_a_b)[1]


VARIANTS = ["gpc", "no_perceiver"]


def test_shipped_weights_are_small_together():
    assert sum(p.stat().st_size for p in DEFAULT_WEIGHTS.parent.glob("*.pt")) < 5 * 2**20


@pytest.mark.parametrize("variant", VARIANTS)
def test_shipped_weights_load_weights_only(variant: str):
    payload = torch.load(weights_path(variant), weights_only=True)
    assert {"config", "state_dict", "metrics"} <= set(payload)
    assert payload["config"]["variant"] == variant
    model = load_default_model(variant)
    assert model.config.num_latents == payload["config"]["num_latents"]
    assert model.config.variant == variant


@pytest.mark.parametrize("variant", VARIANTS)
def test_shipped_weights_beat_an_untrained_model_on_unseen_seeds(variant: str):
    kf = simulate_keyframes("indoor", "lidar2d", BENCH_SEEDS.start + 500, agents=4, steps=300)
    pairs = sample_pairs(kf, np.random.default_rng(0), positives=8)
    trained = load_default_model(variant)
    torch.manual_seed(0)
    untrained = GPCModel(config=trained.config).eval()
    err_trained, err_untrained = _yaw_errors_deg(trained, pairs), _yaw_errors_deg(untrained, pairs)
    assert np.median(err_trained) < 5.0
    assert np.median(err_trained) < np.median(err_untrained)
    assert np.mean(err_trained < 10.0) > np.mean(err_untrained < 10.0)
