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
