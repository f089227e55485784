"""Eq. (14) search on synthetic polygon rooms: rotation recovery, determinism, outputs, hooks."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from synthetic_scans import lidar2d_scan, random_room, relative_pose

from api.schemas import RadioParams
from frontend_model.calibrator import Calibrator, observe
from frontend_model.model import GPCModel


def _model(config, variant="gpc", seed=0):
    torch.manual_seed(seed)
    return GPCModel(config=config.model_copy(update={"variant": variant}))


@pytest.mark.parametrize("k", [3, 7, -4])
def test_untrained_equivariant_model_recovers_sector_rotation(
    k, tiny_model_config, room, lidar2d_params
):
    """A rotation by whole sectors is an exact candidate, so g = 1 there and greedy finds it."""
    sector = 2 * np.pi / tiny_model_config.num_latents
    pa = np.array([0.3, -0.2, 0.4])
    pb = pa + np.array([0.0, 0.0, k * sector])
    cal = Calibrator(model=_model(tiny_model_config, "no_gumbel"))
    rel = cal.calibrate(
        lidar2d_scan(room, pa, lidar2d_params),
        lidar2d_scan(room, pb, lidar2d_params),
        lidar2d_params,
    )
    truth = relative_pose(pa, pb)
    np.testing.assert_allclose(rel.T_a_b, truth, atol=1e-6)
    assert rel.confidence > 0.999


def test_outputs_are_well_formed_and_deterministic_for_a_seed(
    tiny_model_config, room, lidar2d_params
):
    scan_a = lidar2d_scan(room, np.array([0.0, 0.0, 0.0]), lidar2d_params)
    scan_b = lidar2d_scan(room, np.array([0.5, 0.2, 1.0]), lidar2d_params)
    runs = [
        Calibrator(model=_model(tiny_model_config), seed=5).calibrate(
            scan_a, scan_b, lidar2d_params, agent_a="a1", agent_b="a2", stamp_a_s=1.0
        )
        for _ in range(2)
    ]
    np.testing.assert_array_equal(runs[0].T_a_b, runs[1].T_a_b)
    rel = runs[0]
    assert rel.agent_a == "a1" and rel.stamp_a_s == 1.0 and rel.provenance == "gpc:lidar2d"
    assert 0.0 <= rel.confidence <= 1.0
    np.testing.assert_allclose(rel.cov_xyt, rel.cov_xyt.T)
    assert np.all(np.linalg.eigvalsh(rel.cov_xyt) > 0)


def test_refine_hook_gets_points_and_its_result_wins(tiny_model_config, room, lidar2d_params):
    seen = {}

    def fake_icp(points_a, points_b, T_init):
        seen["shapes"] = (points_a.shape[1], points_b.shape[1], T_init.shape)
        return np.array([1.0, 2.0, 0.1]), np.eye(3) * 1e-4

    cal = Calibrator(model=_model(tiny_model_config, "no_gumbel"))
    scan = lidar2d_scan(room, np.zeros(3), lidar2d_params)
    rel = cal.calibrate(scan, scan, lidar2d_params, refine=fake_icp)
    assert seen["shapes"] == (3, 3, (3,))
    np.testing.assert_array_equal(rel.T_a_b, [1.0, 2.0, 0.1])
    assert rel.provenance == "gpc:lidar2d+icp"


def test_no_gestalt_matches_randomly(tiny_model_config, room, lidar2d_params):
    scan = lidar2d_scan(room, np.zeros(3), lidar2d_params)
    cal = Calibrator(model=_model(tiny_model_config, "no_gestalt"), seed=1)
    poses = {tuple(np.round(cal.calibrate(scan, scan, lidar2d_params).T_a_b, 6)) for _ in range(4)}
    assert len(poses) > 1


def test_radio_gives_translation_only(tiny_model_config):
    beacons = [(0.0, 0.0), (10.0, 0.0), (0.0, 10.0), (10.0, 10.0)]
    radio = RadioParams(beacon_ids=list("abcd"), beacon_xy_m=beacons)

    def rssi(xy):
        d = np.linalg.norm(np.array(beacons) - xy, axis=1).clip(min=0.1)
        return (radio.p0_dbm - 20 * np.log10(d)).astype(np.float32)

    cal = Calibrator(model=_model(tiny_model_config, "no_gumbel"))
    rel = cal.calibrate(rssi(np.array([2.0, 3.0])), rssi(np.array([6.0, 5.0])), radio)
    assert rel.provenance == "gpc:radio:world_xy"
    assert rel.T_a_b[2] == 0.0 and rel.cov_xyt[2, 2] == pytest.approx(np.pi**2)
    assert np.all(np.linalg.eigvalsh(rel.cov_xyt[:2, :2]) > 0)


def test_place_recognition_ranks_pairs(tiny_model_config, lidar2d_params):
    rng = np.random.default_rng(3)
    rooms = [random_room(rng), random_room(rng)]
    cal = Calibrator(model=_model(tiny_model_config))
    cal.config = cal.config.model_copy(update={"place_threshold": -1.0})
    obs = [
        observe(
            lidar2d_scan(r, np.array([0.1 * i, 0.0, 0.0]), lidar2d_params), lidar2d_params, bins=360
        )
        for r in rooms
        for i in range(2)
    ]
    pairs = cal.candidate_pairs(obs)
    assert len(pairs) == 6 and pairs == sorted(pairs, key=lambda p: -p[2])


@pytest.mark.slow
def test_quickly_trained_model_recovers_pose_on_unseen_rooms(tiny_model_config, lidar2d_params):
    from synthetic_scans import scan_pairs

    from frontend_model.train import PairBatch, train

    cfg = tiny_model_config.model_copy(
        update={"train": tiny_model_config.train.model_copy(update={"steps": 120, "lr": 3e-3})}
    )
    batches = [
        PairBatch(lidar2d_params, *scan_pairs(100 + i, 8, lidar2d_params)) for i in range(40)
    ]
    model = train(batches, config=cfg).model
    cal = Calibrator(model=model.eval())
    a, b, T = scan_pairs(999, 12, lidar2d_params, max_shift_m=0.8)
    yaw_err, trans_err = [], []
    for i in range(len(a)):
        rel = cal.calibrate(a[i], b[i], lidar2d_params)
        yaw_err.append(abs((rel.T_a_b[2] - T[i, 2] + np.pi) % (2 * np.pi) - np.pi))
        trans_err.append(np.linalg.norm(rel.T_a_b[:2] - T[i, :2]))
    assert np.degrees(np.median(yaw_err)) < 10.0
    assert np.median(trans_err) < 0.5


def test_planar_view_of_a_3d_scan_is_its_horizontal_slice():
    from api.schemas import Lidar3DParams
    from frontend_model.calibrator import PLANAR_ELEVATION_RAD, observe_planar
    from frontend_model.scans import lidar3d_elevations_rad

    sensor = Lidar3DParams(rows=16, cols=256)
    image = np.full((sensor.rows, sensor.cols), 5.0)
    image[:, :64] = 0.0  # a sector without returns
    obs = observe_planar(image.ravel(), sensor, bins=90)
    elev = lidar3d_elevations_rad(sensor)
    flat = elev[np.abs(elev) <= PLANAR_ELEVATION_RAD]
    assert obs.kind == "lidar2d" and obs.grid.shape == (1, 90)
    assert len(obs.points) == len(flat) * (sensor.cols - 64)
    np.testing.assert_allclose(obs.points[:, 2], 0.0)
    returns = obs.grid[obs.grid > 0]
    np.testing.assert_allclose(returns, 5.0 * np.cos(flat).max(), rtol=1e-6)
    assert (obs.grid == 0).sum() >= 90 * 64 // 256 - 1  # the empty quarter stays empty
