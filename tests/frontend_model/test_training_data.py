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


def _odometry_log(n: int = 400):
    from api.schemas import Lidar2DParams
    from gpc_server.datasets.carmen import CarmenLog

    rng = np.random.default_rng(3)
    steps = np.column_stack(
        [rng.uniform(0, 0.05, n), rng.normal(0, 0.01, n), rng.normal(0, 0.05, n)]
    )
    xyt = np.zeros((n, 3))
    for k in range(1, n):  # a drive: forward steps in the body frame, small turns
        c, s = np.cos(xyt[k - 1, 2]), np.sin(xyt[k - 1, 2])
        dx, dy, dth = steps[k]
        xyt[k] = xyt[k - 1] + [c * dx - s * dy, s * dx + c * dy, dth]
    ranges = np.arange(n, dtype=np.float64)[:, None] + np.zeros((n, 180))  # scan k: all k
    sensor = Lidar2DParams(num_beams=180, angle_min_rad=-np.pi / 2, angle_increment_rad=np.pi / 179)
    return CarmenLog("toy", sensor, np.arange(n) * 0.2, ranges, xyt)


def test_odometry_pairs_are_labelled_by_the_odometry_before_the_cut():
    from gpc_server.frontend.training_data import odometry_pairs

    log_ = _odometry_log()
    p = odometry_pairs(
        log_, np.random.default_rng(0), count=500, until_index=300, max_gap_scans=20, max_dist_m=0.6
    )
    i, j = p.scans_a[:, 0].astype(int), p.scans_b[:, 0].astype(int)  # the toy scans name themselves
    assert len(i) > 100 and p.overlap.all()
    assert max(i.max(), j.max()) < 300 and np.all((np.abs(j - i) >= 1) & (np.abs(j - i) <= 20))
    assert (i > j).any() and (i < j).any()  # a or b first
    assert np.linalg.norm(p.T_a_b[:, :2], axis=1).max() <= 0.6
    # scan a's odometry pose composed with the label is scan b's odometry pose
    a, b, t = log_.odom_xyt[i], log_.odom_xyt[j], p.T_a_b
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    xy = a[:, :2] + np.stack([c * t[:, 0] - s * t[:, 1], s * t[:, 0] + c * t[:, 1]], 1)
    np.testing.assert_allclose(xy, b[:, :2], atol=1e-12)
    np.testing.assert_allclose(np.sin(a[:, 2] + t[:, 2] - b[:, 2]), 0.0, atol=1e-12)
    q = odometry_pairs(
        log_, np.random.default_rng(0), count=500, until_index=300, max_gap_scans=20, max_dist_m=0.6
    )
    np.testing.assert_array_equal(p.T_a_b, q.T_a_b)


def test_odometry_pairs_refuse_a_cut_that_leaves_no_pair():
    from gpc_server.frontend.training_data import odometry_pairs

    with pytest.raises(ValueError, match="use more of the log"):
        odometry_pairs(
            _odometry_log(),
            np.random.default_rng(0),
            count=10,
            until_index=15,
            max_gap_scans=20,
            max_dist_m=1.0,
        )
