"""The simulator: determinism, physical sanity against independent brute force, noise levels."""

from __future__ import annotations

import io

import numpy as np
import pytest

from api.schemas import Lidar2DParams
from gpc_server.config import SimConfig
from gpc_server.runlog import write_run_log
from gpc_server.sim import simulate
from gpc_server.sim.worlds import make_world, point_segment_distance, sample_free_poses


def _bytes(cfg: SimConfig) -> bytes:
    buf = io.BytesIO()
    write_run_log(buf, simulate(cfg))
    return buf.getvalue()


@pytest.mark.parametrize("sensor", ["lidar2d", "radio"])
def test_same_arguments_give_identical_bytes(sensor: str) -> None:
    cfg = SimConfig(agents=3, steps=30, seed=5, sensor=sensor, threads=1)
    assert _bytes(cfg) == _bytes(cfg)


def test_different_seeds_give_different_runs() -> None:
    a = SimConfig(agents=3, steps=30, seed=5, threads=1)
    assert _bytes(a) != _bytes(a.model_copy(update={"seed": 6}))


def test_sensor_choice_does_not_change_trajectories() -> None:
    lidar = simulate(SimConfig(agents=3, steps=30, seed=5, sensor="lidar2d", threads=1))
    radio = simulate(SimConfig(agents=3, steps=30, seed=5, sensor="radio", threads=1))
    assert [g.pose for g in lidar.truth] == [g.pose for g in radio.truth]


def _brute_force_ranges(walls: np.ndarray, origin: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """First hit of each 2D ray with any wall segment, by explicit loops (independent code)."""
    out = np.full(len(angles), np.inf)
    for k, a in enumerate(angles):
        d = np.array([np.cos(a), np.sin(a)])
        for x0, y0, x1, y1 in walls:
            e = np.array([x1 - x0, y1 - y0])
            m = np.array([[d[0], -e[0]], [d[1], -e[1]]])
            if abs(np.linalg.det(m)) < 1e-12:
                continue
            t, u = np.linalg.solve(m, np.array([x0, y0]) - origin)
            if t > 0 and 0 <= u <= 1:
                out[k] = min(out[k], t)
    return out


@pytest.mark.parametrize("world", ["indoor", "outdoor", "mixed"])
def test_no_range_passes_through_a_wall(world: str) -> None:
    lidar = Lidar2DParams(range_sigma_m=1e-6, range_max_m=200.0)
    cfg = SimConfig(
        world=world, agents=2, steps=20, seed=3, lidar2d=lidar, lidar_dropout_prob=0.0, threads=1
    )
    run = simulate(cfg)
    walls = np.asarray(run.header.meta.map_walls_xy_m)
    beams = np.arange(0, 360, 23)  # a few beams, spread around
    for packet, truth in list(zip(run.packets, run.truth, strict=True))[::7]:
        pose = truth.pose
        expected = _brute_force_ranges(
            walls, np.array([pose.x, pose.y]), pose.theta + lidar.beam_angles_rad()[beams]
        )
        got = packet.scan.ranges_m[beams].astype(float)
        hit = np.isfinite(expected) & (expected <= lidar.range_max_m)
        np.testing.assert_allclose(got[hit], expected[hit], atol=2e-3)
        assert np.all(got[~hit] == 0.0)


@pytest.mark.parametrize("world", ["indoor", "outdoor", "mixed"])
def test_trajectories_stay_clear_of_walls(world: str) -> None:
    run = simulate(SimConfig(world=world, agents=4, steps=300, seed=2, threads=1))
    walls = np.asarray(run.header.meta.map_walls_xy_m)
    xy = np.array([[g.pose.x, g.pose.y] for g in run.truth])
    assert point_segment_distance(xy, walls).min() > 0.2
    moved = np.linalg.norm(xy[-4:] - xy[:4], axis=1)
    assert np.all(moved > 0.5), "every agent moves"


def test_start_poses_are_free_and_separated() -> None:
    world = make_world("outdoor", np.random.default_rng(0))
    poses = sample_free_poses(world, np.random.default_rng(1), 20)
    assert world.clearance_m(poses[:, :2]).min() > 1.0
    d = np.linalg.norm(poses[:, None, :2] - poses[None, :, :2], axis=-1) + 10 * np.eye(20)
    assert d.min() > 1.5


def test_inter_agent_ranges_match_eq3_noise() -> None:
    cfg = SimConfig(agents=4, steps=200, seed=4, comm_range_m=1e3, threads=1)
    run = simulate(cfg)
    truth = {(g.agent_id, g.stamp_s): g.pose for g in run.truth}
    errors = []
    for p in run.packets:
        a = truth[(p.agent_id, p.stamp_s)]
        for r in p.ranges:
            b = truth[(r.to_agent, p.stamp_s)]
            errors.append(r.range_m - np.hypot(a.x - b.x, a.y - b.y))
    errors_arr = np.array(errors)
    assert len(errors_arr) == 4 * 3 * 201
    assert abs(errors_arr.mean()) < 0.01
    assert errors_arr.std() == pytest.approx(cfg.range_sigma_m, rel=0.05)


def test_ranges_only_inside_comm_range() -> None:
    cfg = SimConfig(world="outdoor", agents=6, steps=50, seed=4, comm_range_m=15.0, threads=1)
    run = simulate(cfg)
    truth = {(g.agent_id, g.stamp_s): g.pose for g in run.truth}
    for p in run.packets:
        a = truth[(p.agent_id, p.stamp_s)]
        for r in p.ranges:
            b = truth[(r.to_agent, p.stamp_s)]
            assert np.hypot(a.x - b.x, a.y - b.y) < 15.0


def test_radio_rssi_follows_log_distance_path_loss() -> None:
    cfg = SimConfig(
        world="outdoor",
        agents=2,
        steps=5,
        seed=9,
        sensor="radio",
        radio_shadowing_sigma_db=0.0,
        threads=1,
    )
    run = simulate(cfg)
    params = run.header.agents[0].sensor
    beacons = np.asarray(params.beacon_xy_m)
    walls = np.asarray(run.header.meta.map_walls_xy_m)
    g, p = run.truth[0], run.packets[0]
    d = np.linalg.norm(beacons - [g.pose.x, g.pose.y], axis=1)
    free = cfg.radio_p0_dbm - 10 * cfg.radio_path_loss_exponent * np.log10(d)
    # independent line-of-sight test: the first wall along the ray to each beacon
    offset = beacons - [g.pose.x, g.pose.y]
    first_hit = _brute_force_ranges(
        walls, np.array([g.pose.x, g.pose.y]), np.arctan2(offset[:, 1], offset[:, 0])
    )
    clear = first_hit > d
    assert clear.any() and (~clear).any()
    np.testing.assert_allclose(p.scan.rssi_dbm[clear], np.maximum(free[clear], -100), atol=1e-3)
    assert np.all(p.scan.rssi_dbm[~clear] <= free[~clear] - cfg.radio_wall_attenuation_db + 1e-3)


def test_lidar3d_sees_the_floor_at_the_right_distance() -> None:
    cfg = SimConfig(
        world="outdoor",
        agents=1,
        steps=1,
        seed=1,
        sensor="lidar3d",
        lidar_dropout_prob=0.0,
        threads=1,
    )
    params = cfg.lidar3d.model_copy(update={"range_sigma_m": 1e-6})
    run = simulate(cfg.model_copy(update={"lidar3d": params}))
    image = run.packets[0].scan.ranges_m.reshape(params.rows, params.cols)
    elev = np.linspace(params.elevation_min_rad, params.elevation_max_rad, params.rows)
    floor = params.mount_height_m / np.sin(-elev[0])  # lowest ring
    hits = image[0][image[0] > 0]
    # every lowest-ring return is the floor unless a wall is nearer
    assert np.all(hits <= floor + 1e-3)
    assert np.median(hits) == pytest.approx(floor, abs=1e-3)
