"""Simulator pairs for the front-end: true poses, labels, seeds, radio positions."""

from __future__ import annotations

import numpy as np
import pytest

from gpc_server.frontend.training_data import (
    QUICK_PLAN,
    DataPlan,
    relative_poses,
    sample_pairs,
    simulate_keyframes,
    training_batches,
)


@pytest.fixture(scope="module")
def indoor_lidar():
    return simulate_keyframes("indoor", "lidar2d", 3, agents=4, steps=200)


def test_relative_pose_composes_back_to_the_world_pose():
    rng = np.random.default_rng(0)
    a, b = rng.uniform(-3, 3, (5, 3)), rng.uniform(-3, 3, (5, 3))
    t = relative_poses(a, b)
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    xy = a[:, :2] + np.stack([c * t[:, 0] - s * t[:, 1], s * t[:, 0] + c * t[:, 1]], 1)
    np.testing.assert_allclose(xy, b[:, :2], atol=1e-12)
    np.testing.assert_allclose(np.cos(a[:, 2] + t[:, 2]), np.cos(b[:, 2]), atol=1e-12)


def test_pairs_are_labelled_by_distance_and_seeded(indoor_lidar):
    p = sample_pairs(indoor_lidar, np.random.default_rng(1), positives=20, negatives=20)
    q = sample_pairs(indoor_lidar, np.random.default_rng(1), positives=20, negatives=20)
    np.testing.assert_array_equal(p.scans_a, q.scans_a)
    dist = np.linalg.norm(p.xy_a_m - p.xy_b_m, axis=1)
    assert p.overlap.sum() == 20 and (~p.overlap).sum() == 20
    assert dist[p.overlap].max() <= 3.0 and dist[~p.overlap].min() >= 8.0
    np.testing.assert_allclose(np.linalg.norm(p.T_a_b[:, :2], axis=1), dist, atol=1e-9)


def test_quick_plan_covers_lidar_and_radio():
    batches = training_batches(seed=0, batch_size=4, plan=QUICK_PLAN)
    kinds = {b.sensor.kind for b in batches}
    assert kinds == {"lidar2d", "radio"} and len(batches) == 4
    assert DataPlan().worlds == ("indoor", "outdoor", "mixed")
    radio = next(b for b in batches if b.sensor.kind == "radio")
    assert radio.xy_a_m is not None and radio.xy_a_m.shape == (4, 2)


def test_fov_crop_keeps_only_front_beams_and_the_pose():
    from api.schemas import Lidar2DParams
    from frontend_model.train import PairBatch
    from gpc_server.frontend.training_data import crop_fov

    ones = np.ones((2, 360), np.float32)
    batch = PairBatch(Lidar2DParams(), ones, ones, np.zeros((2, 3)))
    cut = crop_fov(
        batch, DataPlan(fov_crop_frac=1.0, fov_deg=(180.0, 180.0)), np.random.default_rng(0)
    )
    assert (cut.scans_a[0] > 0).sum() == 181 and cut.scans_a[0, 0] == 0.0  # beam 0 looks back
    np.testing.assert_array_equal(cut.T_a_b, batch.T_a_b)
