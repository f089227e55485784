"""Dead reckoning: integrate each agent's odometry from its start pose; no other sensor.

The covariance follows the right-perturbation convention of `Trajectory.cov_xyt`:
T_t = T_{t-1} D, so P_t = Ad(D^-1) P_{t-1} Ad(D^-1)^T + Q_t (Q_t from `odometry_increment`).
An agent with no registered start pose starts at the origin of its own frame `agent:<id>`.
"""

from __future__ import annotations

import numpy as np

from gpc_server import se2
from gpc_server.config import GPCConfig
from gpc_server.methods.base import MethodResult, agent_frame
from gpc_server.odometry import odometry_increment
from gpc_server.runlog import RunLog
from gpc_server.trajectory import Trajectory


def dead_reckoning(run: RunLog, cfg: GPCConfig) -> MethodResult:
    specs = run.agents
    p0 = np.diag(
        [
            cfg.graph.prior_sigma_xy_m**2,
            cfg.graph.prior_sigma_xy_m**2,
            cfg.graph.prior_sigma_theta_rad**2,
        ]
    )
    state: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    rows: dict[str, tuple[list[float], list[np.ndarray], list[np.ndarray]]] = {}
    for packet in run.packets:
        a = packet.agent_id
        if a not in state:
            sp = specs[a].start_pose
            start = np.zeros(3) if sp is None else np.array([sp.x, sp.y, sp.theta])
            state[a] = (start, p0.copy())
        pose, cov = state[a]
        if packet.odometry is not None:
            delta, q = odometry_increment(packet.odometry, specs[a].odometry_noise)
            ad = se2.adjoint(se2.inverse(delta))
            pose, cov = se2.compose(pose, delta), ad @ cov @ ad.T + q
            state[a] = (pose, cov)
        stamps, poses, covs = rows.setdefault(a, ([], [], []))
        stamps.append(packet.stamp_s)
        poses.append(pose)
        covs.append(cov)
    estimates = {
        a: Trajectory(
            stamps_s=np.array(s),
            xyt=np.stack(p),
            cov_xyt=np.stack(c),
            frame="world" if specs[a].start_pose is not None else agent_frame(a),
        )
        for a, (s, p, c) in rows.items()
    }
    return MethodResult(estimates=estimates)
