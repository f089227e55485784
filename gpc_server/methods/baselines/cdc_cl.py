"""CDC-CL: cooperative localization by consensus among neighbours.

Kept: the distributed consensus scheme: at every stamp all agents iterate `consensus_rounds`
synchronous (Jacobi) rounds in which each agent re-solves its own pose from its odometry prior
and its neighbours' estimates of the previous round, exchanging one message per round; the
fleet converges towards the joint range-consistent configuration without a central solver.
Each round is an iterated-EKF (Gauss-Newton) step of agent i on
    |x_i - x_i^pred|^2_{P_pred^-1} + sum_j (d_ij - |p_i - p_j^(k)|)^2 / (sigma^2 + u^T P_j u),
so a range is used once per stamp whatever the number of rounds.
Adapted: the continuum-deformation part (leaders steering an affine transformation that the
followers track) describes formation control; our agents move independently, so no affine
formation is imposed and only its consensus estimator is kept. Odometry replaces the
double-integrator dynamics of the original.
"""

from __future__ import annotations

import numpy as np

from api.schemas import MeasurementPacket
from gpc_server import se2
from gpc_server.methods.baselines.common import SyncedFleet, predict_pose, range_and_gradient
from gpc_server.odometry import odometry_increment


class CdcCl(SyncedFleet):
    """Synchronous consensus rounds of per-agent Gauss-Newton range updates."""

    def _step(self, stamp_s: float, packets: dict[str, MeasurementPacket]) -> None:
        prior: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for a, pk in packets.items():
            t = self.tracks[a]
            if pk.odometry is not None:
                delta, q = odometry_increment(pk.odometry, t.spec.odometry_noise)
                t.xyt, t.cov_world = predict_pose(t.xyt, t.cov_world, delta, q)
            prior[a] = (t.xyt.copy(), t.cov_world.copy())
        current = {a: t.xyt.copy() for a, t in self.tracks.items()}
        posterior = {a: p for a, (_, p) in prior.items()}
        for _ in range(self.params.consensus_rounds):
            nxt = dict(current)
            for a, pk in packets.items():
                if self.tracks[a].known_start:
                    nxt[a], posterior[a] = self._solve(pk, prior[a], current)
                self.broadcast_estimate(a, stamp_s)
            current = nxt
        for a in packets:
            t = self.tracks[a]
            t.xyt, t.cov_world = current[a], posterior[a]
            self._record(a, stamp_s)

    def _solve(
        self,
        pk: MeasurementPacket,
        prior: tuple[np.ndarray, np.ndarray],
        current: dict[str, np.ndarray],
    ) -> tuple[np.ndarray, np.ndarray]:
        """One Gauss-Newton step from the prior, linearised at the current estimate."""
        x_pred, p_pred = prior
        x_k = current[pk.agent_id]
        info = np.linalg.inv(p_pred)
        grad = info @ np.append(x_pred[:2] - x_k[:2], se2.wrap_angle(x_pred[2] - x_k[2]))
        for r in pk.ranges:
            if r.to_agent not in current or not self.tracks[r.to_agent].known_start:
                continue
            d, u = range_and_gradient(x_k[:2], current[r.to_agent][:2])
            p_j = self.tracks[r.to_agent].cov_world[:2, :2]
            var = self.range_sigma_m(pk, r.sigma_m) ** 2 + u @ p_j @ u
            h = np.array([u[0], u[1], 0.0])
            info = info + np.outer(h, h) / var
            grad = grad + h * (r.range_m - d) / var
        cov = np.linalg.inv(info)
        return x_k + cov @ grad, 0.5 * (cov + cov.T)
