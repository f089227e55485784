"""CDC-CL: cooperative localization by consensus among neighbours.

Kept: the distributed consensus scheme: at every stamp all agents iterate `consensus_rounds`
synchronous (Jacobi) rounds in which each agent re-solves its own pose from its odometry prior
and its neighbours' estimates of the previous round, exchanging one message per round; the
fleet converges towards the joint range-consistent configuration without a central solver.
Each round is an iterated-EKF (Gauss-Newton) step of agent i on
    |x_i - x_i^pred|^2_{P_pred^-1} + sum_j (d_ij - |p_i - p_j^(k)|)^2 / (sigma^2 + u^T P_j u),
so a range is used once per stamp whatever the number of rounds. The neighbours' estimates
p_j^(k) carry the same errors at every stamp and round, and those errors are correlated with
ours (they were solved from our estimates): the step is the iterated form of a split
covariance-intersection update (`common.split_ci_update`; sigma^2 fresh, u^T P_j u possibly
correlated) from the prior. Summing them as independent information (the plain Gauss-Newton
step used before) re-counted the neighbours' information at every stamp and made the filter
overconfident (`docs/evaluation.md`, ANEES before and after).
Adapted: the continuum-deformation part (leaders steering an affine transformation that the
followers track) describes formation control; our agents move independently, so no affine
formation is imposed and only its consensus estimator is kept. Odometry replaces the
double-integrator dynamics of the original.
"""

from __future__ import annotations

import numpy as np

from api.schemas import MeasurementPacket
from gpc_server import se2
from gpc_server.methods.baselines.common import SyncedFleet, range_and_gradient, split_ci_update


class CdcCl(SyncedFleet):
    """Synchronous consensus rounds of per-agent Gauss-Newton range updates."""

    def _step(self, stamp_s: float, packets: dict[str, MeasurementPacket]) -> None:
        prior: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        for a, pk in packets.items():
            self.predict(a, pk)
            t = self.tracks[a]
            prior[a] = (t.xyt.copy(), t.cov_world.copy(), t.cov_ind.copy())
        current = {a: t.xyt.copy() for a, t in self.tracks.items()}
        posterior = {a: (p, p_ind) for a, (_, p, p_ind) in prior.items()}
        for _ in range(self.params.consensus_rounds):
            nxt = dict(current)
            for a, pk in packets.items():
                if self.tracks[a].known_start:
                    nxt[a], *post = self._solve(pk, prior[a], current)
                    posterior[a] = (post[0], post[1])
                self.broadcast_estimate(a, stamp_s)
            current = nxt
        for a in packets:
            t = self.tracks[a]
            t.xyt, (t.cov_world, t.cov_ind) = current[a], posterior[a]
            self._record(a, stamp_s)

    def _solve(
        self,
        pk: MeasurementPacket,
        prior: tuple[np.ndarray, np.ndarray, np.ndarray],
        current: dict[str, np.ndarray],
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One Gauss-Newton step from the prior, linearised at the current estimate:
        x = x_pred + K (z - h(x_k) - H (x_pred - x_k)), K from split CI."""
        x_pred, p_pred, p_ind = prior
        x_k = current[pk.agent_id]
        rows, resid, r_ind, r_dep = [], [], [], []
        dx = np.append(x_pred[:2] - x_k[:2], se2.wrap_angle(x_pred[2] - x_k[2]))
        for r in pk.ranges:
            if r.to_agent not in current or not self.tracks[r.to_agent].known_start:
                continue
            d, u = range_and_gradient(x_k[:2], current[r.to_agent][:2])
            h = np.array([u[0], u[1], 0.0])
            rows.append(h)
            resid.append(r.range_m - d - h @ dx)
            r_ind.append(self.range_sigma_m(pk, r.sigma_m) ** 2)
            r_dep.append(u @ self.tracks[r.to_agent].cov_world[:2, :2] @ u)
        if not rows:
            return x_pred, p_pred, p_ind
        x, p, p_ind, _ = split_ci_update(
            x_pred, p_pred, p_ind, np.array(resid), np.array(rows), np.diag(r_ind), np.diag(r_dep)
        )
        return x, p, p_ind
