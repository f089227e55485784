"""`mrclam:N`: counts, units, time order, truth, measurement sigmas, and a dead-reckoning replay."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from api.errors import DatasetError
from gpc_server import se2
from gpc_server.config import GPCConfig
from gpc_server.datasets import load_dataset
from gpc_server.datasets.mrclam import CAMERA, ODOMETRY_LAG_S, ar1_inflation
from gpc_server.datasets.mrclam_calibration import fit_odometry_timing, robust_std, turn_pairs
from gpc_server.replay import replay
from gpc_server.runlog import RunLog

ROBOTS = [f"robot{i}" for i in range(1, 6)]


@pytest.fixture(scope="module")
def mrclam6_slice(data_cfg: GPCConfig) -> RunLog:
    """Dataset 6, the first 120 s on the 10 Hz fleet clock."""
    return load_dataset("mrclam:6,duration=120", data_cfg)


def test_every_robot_has_a_packet_at_every_tick(mrclam6_slice: RunLog) -> None:
    run = mrclam6_slice
    assert [a.agent_id for a in run.header.agents] == ROBOTS
    assert len(run.packets) == 5 * 1201
    stamps = np.array([p.stamp_s for p in run.packets])
    assert np.all(np.diff(stamps) >= 0)
    for agent in ROBOTS:
        own = [p for p in run.packets if p.agent_id == agent]
        assert [p.seq for p in own] == list(range(1201))
        assert own[0].odometry is None
        assert all(p.odometry is not None and p.odometry.dt_s == 0.1 for p in own[1:])
        speeds = np.array([p.odometry.v_mps for p in own[1:]])  # type: ignore[union-attr]
        assert np.max(np.abs(speeds)) < 0.5  # iRobot Create: m/s, not mm/s


def test_landmarks_and_robot_measurements(mrclam6_slice: RunLog) -> None:
    meta = mrclam6_slice.header.meta
    assert meta.landmarks_xy_m is not None and len(meta.landmarks_xy_m) == 15
    assert meta.landmarks_xy_m["L6"] == pytest.approx((0.58831396, -4.28264845))
    rbs = [rb for p in mrclam6_slice.packets for rb in p.range_bearings]
    to_robots = [rb for rb in rbs if rb.to_agent is not None]
    to_marks = [rb for rb in rbs if rb.landmark_id is not None]
    assert len(to_robots) > 100 and len(to_marks) > 500
    assert {rb.to_agent for rb in to_robots} <= set(ROBOTS)
    assert {rb.landmark_id for rb in to_marks} <= set(meta.landmarks_xy_m)
    ranges = np.array([rb.range_m for rb in rbs])
    assert 0.0 < np.median(ranges) < 8.0  # metres in a 6 m x 8 m room
    assert all(abs(rb.bearing_rad) <= np.pi for rb in rbs)


def test_truth_starts_at_the_registered_start_pose(mrclam6_slice: RunLog) -> None:
    truth = mrclam6_slice.truth_trajectories()
    assert set(truth) == set(ROBOTS)
    for spec in mrclam6_slice.header.agents:
        assert spec.start_pose is not None
        first = truth[spec.agent_id]
        assert first.stamps_s[0] == 0.0
        start = np.array([spec.start_pose.x, spec.start_pose.y, spec.start_pose.theta])
        np.testing.assert_allclose(first.xyt[0], start, atol=1e-9)


def _landmark_residuals(run: RunLog) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(range error, bearing error, true range, sigma_range written) of every landmark
    range-bearing against Vicon at its tick."""
    truth = {
        a: dict(zip(t.stamps_s.round(6), t.xyt, strict=True))
        for a, t in run.truth_trajectories().items()
    }
    marks = run.header.meta.landmarks_xy_m
    assert marks is not None
    rows = []
    for p in run.packets:
        pose = truth[p.agent_id].get(round(p.stamp_s, 6))
        for rb in p.range_bearings:
            if rb.landmark_id is None or pose is None:
                continue
            d = np.asarray(marks[rb.landmark_id]) - pose[:2]
            bearing_error = se2.wrap_angle(rb.bearing_rad - np.arctan2(d[1], d[0]) + pose[2])
            rows.append((rb.range_m - np.hypot(*d), bearing_error, np.hypot(*d), rb.sigma_range_m))
    out = np.array(rows)
    return out[:, 0], out[:, 1], out[:, 2], out[:, 3]


def test_camera_model_calibrated_elsewhere_explains_the_vicon_range_error(
    mrclam6_slice: RunLog, data_cfg: GPCConfig
) -> None:
    """The range model self-calibrated on Dataset 1 (no truth) removes most of Dataset 6's
    range error against Vicon, and the sigmas it writes (before the AR(1) inflation) match."""
    raw = load_dataset("mrclam:6,duration=120,camera=0", data_cfg)
    raw_range, raw_bearing, _, raw_sigma = _landmark_residuals(raw)
    range_error, bearing_error, true_range, sigma = _landmark_residuals(mrclam6_slice)
    inlier = np.abs(range_error) < 0.5
    assert robust_std(raw_range) > 0.08
    assert robust_std(range_error[inlier]) < 0.6 * robust_std(raw_range)
    single = CAMERA.sigma_range_floor_m + CAMERA.sigma_range_frac * true_range
    assert 0.5 < robust_std(range_error[inlier] / single[inlier]) < 1.5
    assert np.all(sigma >= single * 0.95)  # inflated for correlated sightings, never shrunk
    # bearings are not rescaled; their robust std is within the sigma written
    assert 0.4 * CAMERA.sigma_bearing_rad < robust_std(bearing_error) < CAMERA.sigma_bearing_rad
    np.testing.assert_allclose(raw_bearing, bearing_error, atol=0.05)
    assert 0.5 < robust_std(raw_range / raw_sigma) < 1.5  # the session-2 model, camera=0


def test_correlated_sightings_are_inflated_by_the_ar1_factor(mrclam6_slice: RunLog) -> None:
    """A sighting of a landmark `gap` s after the previous one of the same landmark by the same
    robot has its sigmas multiplied by sqrt((1 + rho) / (1 - rho)), rho = exp(-gap / tau)."""
    last: dict[tuple[str, str], float] = {}
    factors = []
    for p in mrclam6_slice.packets:
        for rb in p.range_bearings:
            if rb.landmark_id is None:
                continue
            key = (p.agent_id, rb.landmark_id)
            single = CAMERA.sigma_range_floor_m + CAMERA.sigma_range_frac * rb.range_m
            if key in last:
                gap_s = round(p.stamp_s - last[key], 1)
                factor = ar1_inflation(gap_s, CAMERA.tau_range_s)
                assert rb.sigma_range_m == pytest.approx(single * factor, rel=1e-6)
                assert rb.sigma_bearing_rad == pytest.approx(
                    CAMERA.sigma_bearing_rad * ar1_inflation(gap_s, CAMERA.tau_bearing_s), rel=1e-6
                )
                factors.append(factor)
            else:
                assert rb.sigma_range_m == pytest.approx(single, rel=1e-9)
            last[key] = p.stamp_s
    assert len(factors) > 500
    assert np.median(factors) > 3.0  # tau of seconds, sightings every few tenths: correlated


@pytest.mark.slow
def test_odometry_lag_self_calibrates_the_same_on_datasets_1_2_and_6(data_cfg: GPCConfig) -> None:
    """Bearing changes during in-place turns put the odometry's lag at ~0.3 s in every data set
    (no truth used), and the lag halves the heading-change residual."""
    root = Path(data_cfg.data_dir) / "mrclam"
    fits = {}
    for sets in (("1", "2"), ("6",)):
        pairs = [turn_pairs(root / f"MRCLAM_Dataset{d}", i) for d in sets for i in range(1, 6)]
        fits[sets] = fit_odometry_timing(pairs)
    calibration = fits[("1", "2")]
    assert calibration.lag_s == pytest.approx(ODOMETRY_LAG_S, abs=0.021)
    assert calibration.rms_rad < 0.6 * calibration.rms_unfitted_rad
    assert calibration.pairs > 1000
    assert abs(fits[("6",)].lag_s - calibration.lag_s) < 0.1


def test_options_slice_and_filter(data_cfg: GPCConfig) -> None:
    run = load_dataset("mrclam:6,duration=10,landmarks=0,start=first", data_cfg)
    assert len(run.packets) == 5 * 101
    assert all(rb.to_agent is not None for p in run.packets for rb in p.range_bearings)
    starts = [a.start_pose is not None for a in run.header.agents]
    assert starts == [True, False, False, False, False]
    with pytest.raises(DatasetError, match="KEY=VALUE"):
        load_dataset("mrclam:6,bogus=1", data_cfg)
    with pytest.raises(DatasetError, match="dataset number"):
        load_dataset("mrclam:six", data_cfg)


def test_dataset_1_loads_without_truth(data_cfg: GPCConfig) -> None:
    run = load_dataset("mrclam:1,duration=30", data_cfg)
    assert run.truth == []
    assert all(a.start_pose is None for a in run.header.agents)
    assert len(run.packets) == 5 * 301
    result = replay(run, "dead-reckoning", data_cfg)
    assert result.metrics is None and set(result.result.estimates) == set(ROBOTS)


def test_dead_reckoning_replay_on_a_slice(mrclam6_slice: RunLog, data_cfg: GPCConfig) -> None:
    res = replay(mrclam6_slice, "dead-reckoning", data_cfg).to_json()
    assert res["n_poses"] > 5 * 1100
    assert 0.01 < res["rmse_m"] < 1.5  # 2 minutes of wheel odometry drift
    assert res["nees_mean"] < 30.0


@pytest.mark.slow
def test_cora_pyfg_landmark_edges_are_in_our_loader(data_cfg: GPCConfig) -> None:
    """Cross-check against CORA's factor graph of Dataset 6 (`mrclam/cora_pyfg`): every
    landmark edge (EDGE_SE2_XY: robot pose -> landmark, in the body frame) is one of our loader's
    landmark range-bearings of the same robot and landmark within 0.1 s, range within 5 cm and
    bearing within 0.03 rad (our sightings sit on the nearest 0.1 s tick, CORA's on 5 Hz poses).
    CORA keeps the raw camera ranges and odometry stamps, so this checks the raw conversion
    (`camera=0,odo_timing=0`); the camera model is tested above."""
    import gzip

    path = data_cfg.data_dir / "mrclam" / "cora_pyfg" / "mrclam6_range_and_rpm.pyfg.gz"
    if not path.is_file():
        pytest.skip("no CORA pyfg of MRCLAM 6 in the data directory")
    edges = []
    with gzip.open(path, "rt") as f:
        for line in f:
            if line.startswith("EDGE_SE2_XY"):
                _, t, pose, lm, dx, dy, *_ = line.split()
                edges.append(
                    (float(t), f"robot{ord(pose[0]) - ord('A') + 1}", lm, float(dx), float(dy))
                )
    run = load_dataset("mrclam:6,robots=0,camera=0,odo_timing=0", data_cfg)
    t0 = float(run.header.meta.config["t0_unix_s"])
    ours: dict[tuple[str, str], list[tuple[float, float, float]]] = {}
    for p in run.packets:
        for rb in p.range_bearings:
            ours.setdefault((p.agent_id, str(rb.landmark_id)), []).append(
                (p.stamp_s, rb.range_m, rb.bearing_rad)
            )
    tables = {k: np.array(v) for k, v in ours.items()}
    matched = 0
    for t, robot, lm, dx, dy in edges:
        table = tables.get((robot, lm))
        if table is None:
            continue
        near = np.abs(table[:, 0] - (t - t0)) <= 0.1 + 1e-6
        ok = near & (np.abs(table[:, 1] - np.hypot(dx, dy)) < 0.05)
        ok &= np.abs(np.angle(np.exp(1j * (table[:, 2] - np.arctan2(dy, dx))))) < 0.03
        matched += bool(ok.any())
    assert len(edges) == 13121
    assert matched == len(edges), f"{matched} of {len(edges)} CORA landmark edges matched"
