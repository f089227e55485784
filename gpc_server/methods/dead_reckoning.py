"""Dead reckoning: integrate each agent's odometry from its start pose; no other sensor.

The covariance follows the right-perturbation convention of `Trajectory.cov_xyt`:
T_t = T_{t-1} D, so P_t = Ad(D^-1) P_{t-1} Ad(D^-1)^T + Q_t (Q_t from `odometry_increment`).
An agent with no registered start pose starts at the origin of its own frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from api.errors import InputError
from api.schemas import AgentSpec, MeasurementPacket
from gpc_server import se2
from gpc_server.config import GPCConfig
from gpc_server.methods.base import AgentEstimate
from gpc_server.odometry import odometry_increment
from gpc_server.runlog import RunMeta
from gpc_server.trajectory import Trajectory
from graph.types import own_frame


@dataclass
class _Track:
    spec: AgentSpec
    pose: np.ndarray
    cov: np.ndarray
    stamps: list[float] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)
    covs: list[np.ndarray] = field(default_factory=list)

    @property
    def frame(self) -> str:
        return "world" if self.spec.start_pose is not None else own_frame(self.spec.agent_id)


class DeadReckoning:
    """Odometry only, one independent integrator per agent."""

    def __init__(self, meta: RunMeta, cfg: GPCConfig) -> None:
        self._prior_sigmas = cfg.graph.prior_sigma_xy_m, cfg.graph.prior_sigma_theta_rad
        sxy, sth = self._prior_sigmas
        self._p0 = np.diag([sxy**2, sxy**2, sth**2])
        self._tracks: dict[str, _Track] = {}

    def add_agent(self, spec: AgentSpec) -> None:
        sp = spec.start_pose
        start = np.zeros(3) if sp is None else np.array([sp.x, sp.y, sp.theta])
        p0 = spec.start_cov_xyt(*self._prior_sigmas)  # the declared start sigmas, if any
        self._tracks[spec.agent_id] = _Track(spec, start, self._p0.copy() if p0 is None else p0)

    def ingest(self, packet: MeasurementPacket) -> None:
        track = self._tracks.get(packet.agent_id)
        if track is None:
            raise InputError(f"agent {packet.agent_id!r} is not registered: register it first")
        if packet.odometry is not None:
            delta, q = odometry_increment(packet.odometry, track.spec.odometry_noise)
            ad = se2.adjoint(se2.inverse(delta))
            track.pose, track.cov = se2.compose(track.pose, delta), ad @ track.cov @ ad.T + q
        track.stamps.append(packet.stamp_s)
        track.poses.append(track.pose)
        track.covs.append(track.cov)

    def latest(self) -> dict[str, AgentEstimate]:
        return {
            a: AgentEstimate(
                a,
                t.stamps[-1],
                t.pose,
                t.cov,
                t.frame,
                "merged" if t.frame == "world" else "unmerged",
            )
            for a, t in self._tracks.items()
            if t.stamps
        }

    def trajectories(self) -> dict[str, Trajectory]:
        return {
            a: Trajectory(
                stamps_s=np.array(t.stamps),
                xyt=np.stack(t.poses),
                cov_xyt=np.stack(t.covs),
                frame=t.frame,
            )
            for a, t in self._tracks.items()
            if t.stamps
        }

    def stats(self) -> dict[str, Any]:
        return {"packets": sum(len(t.stamps) for t in self._tracks.values())}
