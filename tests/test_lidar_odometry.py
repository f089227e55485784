"""KISS-ICP odometry on simulated 3D scans: per-frame increments against the truth."""

from __future__ import annotations

import numpy as np

from api.schemas import Lidar3DParams
from gpc_server import se2
from gpc_server.config import SimConfig
from gpc_server.lidar_odometry import SIGMA_THETA_RAD, SIGMA_XY_M, KissOdometry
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


def test_scan_odometry_sigmas_come_from_the_config() -> None:
    """`fusion.scan_odometry_sigma_*` set the covariance of every scan-icp increment; by default
    the Intel log's (SCAN_SIGMA_*)."""
    from gpc_server.config import GPCConfig
    from gpc_server.lidar_odometry import SCAN_SIGMA_THETA_RAD, SCAN_SIGMA_XY_M
    from gpc_server.methods import make_estimator

    run = simulate(SimConfig(agents=1, steps=3, seed=3, sensor="lidar2d", threads=1))
    spec = run.header.agents[0]
    for fusion, sigmas in (
        ({}, (SCAN_SIGMA_XY_M, SCAN_SIGMA_THETA_RAD)),
        ({"scan_odometry_sigma_xy_m": 0.02, "scan_odometry_sigma_theta_rad": 0.001}, (0.02, 0.001)),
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
