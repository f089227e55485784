"""LiDAR odometry: KISS-ICP on simulated 3D scans, scan-to-local-map ICP on 2D scans, against the
truth."""

from __future__ import annotations

import numpy as np
import pytest

from api.schemas import Lidar3DParams
from gpc_server import se2
from gpc_server.config import GPCConfig, SimConfig
from gpc_server.lidar_odometry import SIGMA_THETA_RAD, SIGMA_XY_M, KissOdometry, horizon_sigmas
from gpc_server.methods import make_estimator
from gpc_server.sim import simulate


def test_kiss_increments_match_the_truth_within_the_modelled_sigma() -> None:
    run = simulate(SimConfig(agents=1, steps=60, seed=3, sensor="lidar3d", threads=1))
    sensor = run.header.agents[0].sensor
    assert isinstance(sensor, Lidar3DParams)
    odo = KissOdometry(sensor)
    truth = run.truth_trajectories()["a0"].xyt
    errors = []
    for k, packet in enumerate(run.packets):
        step = odo.register(packet.scan.values())
        if k == 0:
            assert step is None
            continue
        errors.append(se2.log(se2.between(step[0], se2.between(truth[k - 1], truth[k]))))
    e = np.array(errors)
    assert np.all(e[:, :2].std(axis=0) < SIGMA_XY_M)
    assert e[:, 2].std() < SIGMA_THETA_RAD


def test_scan_odometry_beats_noisy_wheels_on_a_simulated_lidar2d_run() -> None:
    """Scan-to-local-map ICP seeded by the wheel increments drifts less than the wheels."""
    from gpc_server.lidar_odometry import ScanOdometry
    from gpc_server.odometry import odometry_increment

    run = simulate(SimConfig(agents=1, steps=120, seed=3, sensor="lidar2d", threads=1))
    spec = run.header.agents[0]
    odo = ScanOdometry(spec.sensor)
    truth = run.truth_trajectories()["a0"].xyt
    wheel_pose, scan_pose = truth[0], truth[0]
    for k, packet in enumerate(run.packets):
        wheel = None
        if packet.odometry is not None and k > 0:
            wheel, _ = odometry_increment(packet.odometry, spec.odometry_noise)
            wheel_pose = se2.compose(wheel_pose, wheel)
        step = odo.register(packet.scan.values(), wheel)
        if k == 0:
            assert step is None
            continue
        scan_pose = se2.compose(scan_pose, step[0])
    wheel_err = np.hypot(*(wheel_pose[:2] - truth[-1, :2]))
    scan_err = np.hypot(*(scan_pose[:2] - truth[-1, :2]))
    assert scan_err < 0.5 * wheel_err
    assert odo.fallbacks < 0.1 * odo.matches


def test_scan_odometry_sigmas_come_from_the_agent_or_else_the_config() -> None:
    """An agent's `scan_odometry_noise` sets the covariance of its scan-icp increments (the
    simulator's lidar2d agents declare `sim.scan_odometry_noise`); an agent that declares none
    gets `fusion.scan_odometry_sigma_*`, by default the Intel log's (SCAN_SIGMA_*)."""
    from gpc_server.config import GPCConfig
    from gpc_server.lidar_odometry import SCAN_SIGMA_THETA_RAD, SCAN_SIGMA_XY_M
    from gpc_server.methods import make_estimator

    run = simulate(SimConfig(agents=1, steps=3, seed=3, sensor="lidar2d", threads=1))
    declared = run.header.agents[0]
    assert declared.scan_odometry_noise == SimConfig().scan_odometry_noise
    silent = declared.model_copy(update={"scan_odometry_noise": None})
    sim_noise = (
        declared.scan_odometry_noise.sigma_xy_m,
        declared.scan_odometry_noise.sigma_theta_rad,
    )
    configured = {"scan_odometry_sigma_xy_m": 0.02, "scan_odometry_sigma_theta_rad": 0.001}
    for spec, fusion, sigmas in (
        (silent, {}, (SCAN_SIGMA_XY_M, SCAN_SIGMA_THETA_RAD)),
        (silent, configured, (0.02, 0.001)),
        (declared, configured, sim_noise),
    ):
        cfg = GPCConfig(fusion={"odometry_source": "scan-icp", **fusion})
        est = make_estimator("odom-range-icp", run.header.meta, cfg)
        est.add_agent(spec)
        odo = est._agents[spec.agent_id].scan_odometry
        assert odo is not None
        assert odo.register(run.packets[0].scan.values(), None) is None
        _, cov = odo.register(run.packets[1].scan.values(), np.zeros(3))
        xy, theta = sigmas
        assert np.array_equal(cov, np.diag([xy**2, xy**2, theta**2]))


def test_packets_without_a_scan_move_the_scan_odometry_by_the_wheels() -> None:
    """A scan in every 3rd packet (`sim.scan_every`): the packets between move the agent on its
    wheels (`ScanOdometry.coast`), so each scan is seeded from where the agent is and still
    registers; the graph's estimate stays near the truth, well below the wheels'."""
    from gpc_server.methods import run_method
    from gpc_server.metrics import rmse_m

    run = simulate(SimConfig(agents=1, steps=150, seed=3, sensor="lidar2d", scan_every=3))
    truth = run.truth_trajectories()
    scans = sum(p.scan is not None for p in run.packets)
    assert 0 < scans < 0.4 * len(run.packets)
    rmse = {}
    for source in ("wheel", "scan-icp"):
        cfg = GPCConfig(fusion={"odometry_source": source})
        res = run_method("odom-range", run, cfg)
        rmse[source] = rmse_m(res.estimates, truth).rmse_m
        if source == "scan-icp":
            counts = res.stats["counts"]
            assert counts["odometry_scan_icp"] == scans - 1  # the first starts the map
    est = make_estimator("odom-range", run.header.meta, cfg)  # scan-icp's
    est.add_agent(run.header.agents[0])
    for p in run.packets:
        est.ingest(p)
    odo = est._agents["a0"].scan_odometry
    assert odo is not None and odo.matches == scans - 1
    assert odo.fallbacks == 0
    assert rmse["scan-icp"] < 0.5 * rmse["wheel"], rmse


def test_horizon_sigmas_read_a_random_walk_flat_and_white_noise_falling() -> None:
    """`horizon_sigmas`: increments with independent errors (a random walk) read the same
    sigma at every horizon; a pose error that does not add up (white, per pose) reads
    sqrt(2) sigma_w / sqrt(h) at h packets."""
    rng = np.random.default_rng(0)
    n = 20000
    truth = np.zeros((n, 3))
    for k in range(1, n):
        truth[k] = se2.compose(truth[k - 1], [0.05, 0.0, 0.002])
    walks = {}  # a heading error moves the later positions too: one walk per component
    for name, sigma in (("xy", [0.002, 0.002, 0.0]), ("theta", [0.0, 0.0, 0.0005])):
        walks[name] = truth.copy()
        for k in range(1, n):
            step = se2.between(truth[k - 1], truth[k]) + rng.normal(0, sigma)
            walks[name][k] = se2.compose(walks[name][k - 1], step)
    white = se2.compose(truth, rng.normal(0, [0.003, 0.003, 0.0004], (n, 3)))
    for h in (1, 10, 100):
        xy, theta = horizon_sigmas(walks["xy"], truth, h)
        assert abs(xy / 0.002 - 1) < 0.1 and theta < 1e-12, (h, xy, theta)
        assert abs(horizon_sigmas(walks["theta"], truth, h)[1] / 0.0005 - 1) < 0.1
        xy, theta = horizon_sigmas(white, truth, h)
        root = np.sqrt(2.0 / h)
        assert abs(xy / (0.003 * root) - 1) < 0.1 and abs(theta / (0.0004 * root) - 1) < 0.1


def test_coasting_before_the_first_scan_does_nothing_and_after_it_moves_by_the_wheels() -> None:
    """A fleet whose first packets carry no scan: `coast` has no pose to move until a scan
    starts the map; from then on it composes the wheel increment (None: stays)."""
    from gpc_server.lidar_odometry import ScanOdometry

    run = simulate(SimConfig(agents=1, steps=3, seed=3, sensor="lidar2d", threads=1))
    odo = ScanOdometry(run.header.agents[0].sensor)
    odo.coast(np.array([1.0, 0.0, 0.1]))
    assert odo._xyt is None and odo._map == []
    assert odo.register(run.packets[0].scan.values(), np.array([1.0, 0.0, 0.1])) is None
    np.testing.assert_array_equal(odo._xyt, np.zeros(3))
    odo.coast(np.array([0.2, 0.1, 0.3]))
    odo.coast(None)
    np.testing.assert_allclose(odo._xyt, [0.2, 0.1, 0.3])
    with pytest.raises(ValueError, match="map_scans must be at least 1"):
        ScanOdometry(run.header.agents[0].sensor, map_scans=0)


def test_a_fallback_step_carries_the_wheels_covariance() -> None:
    """A scan with too few returns to match falls back to the wheel increment, and so to the
    wheels' covariance when it is given (not the scan model's, which no scan measured)."""
    from gpc_server.lidar_odometry import ScanOdometry

    run = simulate(SimConfig(agents=1, steps=3, seed=3, sensor="lidar2d", threads=1))
    odo = ScanOdometry(run.header.agents[0].sensor)
    odo.register(run.packets[0].scan.values(), None)
    wheel, wheel_cov = np.array([0.05, 0.0, 0.01]), np.diag([4e-4, 4e-4, 1e-4])
    empty = np.zeros_like(run.packets[1].scan.values())  # no returns: nothing to match
    step, cov = odo.register(empty, wheel, wheel_cov)
    assert odo.fallbacks == 1
    np.testing.assert_allclose(step, wheel, atol=1e-12)
    np.testing.assert_array_equal(cov, wheel_cov)
    step, cov = odo.register(run.packets[2].scan.values(), wheel, wheel_cov)  # a match
    assert odo.fallbacks == 1
    np.testing.assert_array_equal(cov, odo.covariance())
    _, cov = odo.register(empty, wheel)  # no wheel covariance given: the scan model's
    np.testing.assert_array_equal(cov, odo.covariance())
