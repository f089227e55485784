"""UWB-CL: EKF cooperative localization from odometry and inter-agent UWB ranges.

Kept: the classic centralised cooperative-localization EKF (Roumeliotis & Bekey): one joint
state of every agent's pose (3N), odometry propagating each agent's block, and every UWB range
d_ij updating the joint state through h = |p_i - p_j| (eq. (3)), so the cross-correlations
between agents are kept exactly. Innovations are chi-square gated.
Adapted: the original runs on UWB-equipped UAVs with IMU propagation; here wheel odometry
(`odometry_increment`) drives the prediction and the sensor scans are not used.
"""

from __future__ import annotations

import numpy as np

from api.schemas import AgentSpec, MeasurementPacket
from gpc_server import se2
from gpc_server.methods.baselines.common import (
    SyncedFleet,
    ekf_update,
    gate_threshold,
    motion_jacobians,
    range_and_gradient,
)
from gpc_server.odometry import odometry_increment


class UwbCl(SyncedFleet):
    """Joint EKF over all agents' poses; one range update per measured pair and stamp."""

    def _on_agent(self, spec: AgentSpec) -> None:
        self._ids = list(self.tracks)
        n = len(self._ids)
        x = np.concatenate([self.tracks[a].xyt for a in self._ids])
        p = np.zeros((3 * n, 3 * n))
        for i, a in enumerate(self._ids):
            p[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] = self.tracks[a].cov_world
        self._x, self._p = x, p

    def _step(self, stamp_s: float, packets: dict[str, MeasurementPacket]) -> None:
        for a, pk in packets.items():
            if pk.odometry is not None:
                self._predict(self._ids.index(a), pk)
        gate = gate_threshold(1, self.params.gate_prob)
        for a, pk in packets.items():
            for r in pk.ranges:
                if r.to_agent not in self.tracks or not self._cooperates(a, r.to_agent):
                    continue
                self._range_update(
                    a, r.to_agent, r.range_m, self.range_sigma_m(pk, r.sigma_m), gate
                )
        for i, a in enumerate(self._ids):
            t = self.tracks[a]
            t.xyt, t.cov_world = self._x[3 * i : 3 * i + 3].copy(), self._block(i)
            if a in packets:
                self._record(a, stamp_s)

    def _cooperates(self, a: str, b: str) -> bool:
        return self.tracks[a].known_start and self.tracks[b].known_start

    def _block(self, i: int) -> np.ndarray:
        return self._p[3 * i : 3 * i + 3, 3 * i : 3 * i + 3].copy()

    def _predict(self, i: int, pk: MeasurementPacket) -> None:
        assert pk.odometry is not None
        delta, q = odometry_increment(pk.odometry, self.tracks[pk.agent_id].spec.odometry_noise)
        sl = slice(3 * i, 3 * i + 3)
        f, g = motion_jacobians(self._x[sl], delta)
        self._x[sl] = se2.compose(self._x[sl], delta)
        self._p[sl, :] = f @ self._p[sl, :]
        self._p[:, sl] = self._p[:, sl] @ f.T
        self._p[sl, sl] += g @ q @ g.T

    def _range_update(self, a: str, b: str, range_m: float, sigma_m: float, gate: float) -> None:
        i, j = self._ids.index(a), self._ids.index(b)
        d, u = range_and_gradient(self._x[3 * i : 3 * i + 2], self._x[3 * j : 3 * j + 2])
        h = np.zeros((1, len(self._x)))
        h[0, 3 * i : 3 * i + 2], h[0, 3 * j : 3 * j + 2] = u, -u
        self._x, self._p, ok = ekf_update(
            self._x, self._p, np.array([range_m - d]), h, np.array([[sigma_m**2]]), gate=gate
        )
        self.count("ranges_applied" if ok else "ranges_gated")
