"""The shipped weights (the main model, the NoPerceiver ablation's CNN encoder, the main model
fine-tuned on the Intel log's odometry): load weights-only, fit in 5 MB together, beat an
untrained model of the same variant on unseen pairs; the fine-tuned one beats the main weights
on Intel relations after the scans it was tuned on."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from frontend_model.calibrator import Calibrator
from frontend_model.model import GPCModel
from frontend_model.train import (
    ADAPTED_WEIGHTS,
    DEFAULT_WEIGHTS,
    load_adapted_model,
    load_default_model,
    weights_path,
)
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


def test_adapted_weights_load_weights_only_and_name_what_they_were_tuned_on():
    payload = torch.load(ADAPTED_WEIGHTS, weights_only=True)
    prov = payload["provenance"]
    assert prov["adapted_on"] == "carmen:intel" and prov["until_index"] > 0
    model, provenance = load_adapted_model()
    assert provenance == prov and model.config.variant == "gpc"
    assert model.config.num_latents == load_default_model().config.num_latents


def test_adapted_weights_beat_the_main_weights_on_held_out_intel_relations(data_dir):
    """40 seeded relations whose two scans both come after the last scan the fine-tune used:
    the yaw before ICP is better, and ICP seeded from it succeeds at least as often."""
    from gpc_server.config import GPCConfig
    from gpc_server.datasets.carmen import load_carmen_log, load_carmen_relations
    from gpc_server.frontend.bench import BenchSettings, bench_real

    adapted, prov = load_adapted_model()
    cfg = GPCConfig(data_dir=data_dir)
    log_ = load_carmen_log("intel", cfg)
    rel = load_carmen_relations("intel", cfg, log_)
    held = np.minimum(rel.index_a, rel.index_b) >= prov["until_index"]
    assert held.sum() > 500
    settings = BenchSettings(real_pairs=40)
    scores = {}
    after = prov["until_index"]
    for name, model in (("main", load_default_model()), ("adapted", adapted)):
        out = bench_real(Calibrator(model=model), "carmen:intel", cfg, settings, after)
        scores[name] = out["held_out"]
    main, tuned = scores["main"], scores["adapted"]
    assert tuned["pairs"] == main["pairs"] == 40
    assert tuned["before_icp_yaw_err_median_deg"] < main["before_icp_yaw_err_median_deg"]
    assert tuned["success_frac"] >= main["success_frac"]
