"""The training loop: reproducible by seed, checkpoints with config and metrics, loss goes down."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch
from synthetic_scans import scan_pairs

from api.errors import ModelError
from api.schemas import RadioParams
from frontend_model.train import PairBatch, load_checkpoint, train


@pytest.fixture
def lidar_batches(lidar2d_params):
    return [PairBatch(lidar2d_params, *scan_pairs(10 + i, 4, lidar2d_params)) for i in range(3)]


def test_two_quick_runs_with_one_seed_give_identical_losses(tiny_model_config, lidar_batches):
    a = train(lidar_batches, config=tiny_model_config, quick=True)
    b = train(lidar_batches, config=tiny_model_config, quick=True)
    assert len(a.losses) == tiny_model_config.train.quick_steps
    assert [h["loss"] for h in a.losses] == [h["loss"] for h in b.losses]
    for p, q in zip(a.model.parameters(), b.model.parameters(), strict=True):
        assert torch.equal(p, q)
    assert {"ce", "pose", "nce", "tau"} <= set(a.losses[0])


def test_checkpoint_round_trip_with_weights_only(tiny_model_config, lidar_batches):
    buf = io.BytesIO()
    result = train(lidar_batches, config=tiny_model_config, quick=True, checkpoint=buf)
    buf.seek(0)
    payload = torch.load(buf, weights_only=True)
    assert payload["config"]["num_latents"] == 12 and "final_loss" in payload["metrics"]
    buf.seek(0)
    model, _ = load_checkpoint(buf)
    assert model.config == tiny_model_config
    polar = torch.rand(2, 1, 360) * 5
    torch.testing.assert_close(model.encode_lidar(polar), result.model.encode_lidar(polar))


def test_bad_checkpoint_is_a_model_error():
    buf = io.BytesIO()
    torch.save({"format": 99}, buf)
    buf.seek(0)
    with pytest.raises(ModelError, match="not a GPC checkpoint"):
        load_checkpoint(buf)


def test_radio_batches_train_the_descriptor(tiny_model_config):
    radio = RadioParams(beacon_ids=list("abc"), beacon_xy_m=[(0, 0), (10, 0), (0, 10)])
    rng = np.random.default_rng(0)
    rssi = rng.uniform(-90, -40, (2, 4, 3)).astype(np.float32)
    batch = PairBatch(radio, rssi[0], rssi[1], np.zeros((4, 3)))
    result = train([batch], config=tiny_model_config, quick=True)
    assert set(result.losses[0]) >= {"nce"} and "ce" not in result.losses[0]


def test_a_tiny_training_run_lowers_the_loss(tiny_model_config, lidar2d_params):
    cfg = tiny_model_config.model_copy(
        update={"train": tiny_model_config.train.model_copy(update={"steps": 60, "lr": 3e-3})}
    )
    batches = [PairBatch(lidar2d_params, *scan_pairs(10 + i, 4, lidar2d_params)) for i in range(2)]
    losses = [h["ce"] for h in train(batches, config=cfg).losses]
    assert np.mean(losses[-5:]) < 0.95 * np.mean(losses[:5])


def test_a_fine_tune_starts_from_the_given_weights_and_leaves_them(
    tiny_model_config, lidar_batches
):
    base = train(lidar_batches, config=tiny_model_config, quick=True).model
    before = {k: v.clone() for k, v in base.state_dict().items()}
    slow = tiny_model_config.model_copy(
        update={"train": tiny_model_config.train.model_copy(update={"lr": 1e-9})}
    )
    tuned = train(lidar_batches, config=slow, quick=True, init=base).model
    fresh = train(lidar_batches, config=slow, quick=True).model
    for k, v in base.state_dict().items():
        assert torch.equal(v, before[k])  # init is not trained in place
    tuned_sd, fresh_sd = tuned.state_dict(), fresh.state_dict()
    gap_tuned = max(float((tuned_sd[k] - v).abs().max()) for k, v in before.items())
    gap_fresh = max(float((fresh_sd[k] - v).abs().max()) for k, v in before.items())
    assert gap_tuned < 1e-6 < gap_fresh
