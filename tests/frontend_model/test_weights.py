"""The shipped weights: load weights-only, fit in 5 MB, beat an untrained model on unseen pairs."""

from __future__ import annotations

import numpy as np
import torch

from frontend_model.calibrator import Calibrator
from frontend_model.model import GPCModel
from frontend_model.train import DEFAULT_WEIGHTS, load_default_model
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


def test_shipped_weights_load_weights_only_and_are_small():
    assert DEFAULT_WEIGHTS.stat().st_size < 5 * 2**20
    payload = torch.load(DEFAULT_WEIGHTS, weights_only=True)
    assert {"config", "state_dict", "metrics"} <= set(payload)
    assert load_default_model().config.num_latents == payload["config"]["num_latents"]


def test_shipped_weights_beat_an_untrained_model_on_unseen_seeds():
    kf = simulate_keyframes("indoor", "lidar2d", BENCH_SEEDS.start + 500, agents=4, steps=300)
    pairs = sample_pairs(kf, np.random.default_rng(0), positives=8)
    trained = load_default_model()
    torch.manual_seed(0)
    untrained = GPCModel(config=trained.config).eval()
    err_trained, err_untrained = _yaw_errors_deg(trained, pairs), _yaw_errors_deg(untrained, pairs)
    assert np.median(err_trained) < 5.0
    assert np.median(err_trained) < np.median(err_untrained)
    assert np.mean(err_trained < 10.0) > np.mean(err_untrained < 10.0)
