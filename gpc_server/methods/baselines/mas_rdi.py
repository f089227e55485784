"""MAS-RDI: every agent tracks the other agents with a multi-sensor EKF (range and bearing).

Kept: each agent i runs one EKF whose state is its own pose and the positions of all other
agents it tracks; the others move by a random-walk target model (speed bound
`target_speed_mps`) and are observed by i's own relative sensors, range (UWB, eq. (3)) and
bearing where the packet carries one (`range_bearings`, e.g. MRCLAM), plus the position each
neighbour broadcasts (communication as one more sensor). Because the own pose and the tracks
share one filter, a range to a well-localised neighbour corrects i's own pose. On radio runs
the RSSI of the known beacons is a further sensor of the own pose (log-distance model).
The broadcast positions enter by split covariance intersection (`common.split_ci_update`, the
whole broadcast covariance counted as possibly correlated, w chosen for the own pose): a
neighbour re-sends the same estimate, with the same error, at every stamp, and that estimate
already holds what we told it. Fused by the plain EKF update as a fresh independent
measurement (before), the track of a neighbour shrank below the neighbour's own covariance
and the ranges to that over-trusted track made the own pose overconfident. Own ranges and
RSSI (fresh noise) use the plain EKF update.
Adapted: the simulator gives no bearings between agents, so on simulated runs the relative
sensor is range only; the original's radar/vision detections are not simulated.
"""

from __future__ import annotations

import numpy as np

from api.schemas import AgentSpec, MeasurementPacket
from gpc_server import se2
from gpc_server.methods.baselines.common import (
    SyncedFleet,
    gate_threshold,
    motion_jacobians,
    range_and_gradient,
    split_ci_update,
)
from gpc_server.odometry import odometry_increment

_INITIAL_TRACK_SIGMA_M = 10.0


class MasRdi(SyncedFleet):
    """One EKF per agent over [own pose, others' positions]."""

    def _on_agent(self, spec: AgentSpec) -> None:
        # per agent: state, covariance, and the covariance's independent part (split CI)
        self._filters: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._last_s: dict[str, float] = {}
        ids = list(self.tracks)
        for a in ids:  # (re)build: the tracked set is every other registered agent
            x = np.concatenate(
                [self.tracks[a].xyt, *[self.tracks[b].xyt[:2] for b in ids if b != a]]
            )
            p = np.eye(len(x)) * _INITIAL_TRACK_SIGMA_M**2
            p[:3, :3] = self.tracks[a].cov_world
            self._filters[a] = (x, p, p.copy())
        self._others = {a: [b for b in ids if b != a] for a in ids}

    def _slot(self, a: str, b: str) -> int:
        return 3 + 2 * self._others[a].index(b)

    def _step(self, stamp_s: float, packets: dict[str, MeasurementPacket]) -> None:
        for a, pk in packets.items():
            self._predict(a, pk, stamp_s)
        shared = {
            a: (self._filters[a][0][:2].copy(), self._filters[a][1][:2, :2].copy()) for a in packets
        }
        for a in packets:
            self.broadcast_estimate(a, stamp_s)
        for a, pk in packets.items():
            if self.tracks[a].known_start:
                self._communicated(a, shared)
                self._relative(a, pk)
                if pk.scan is not None and pk.scan.rssi_dbm is not None:
                    self._rssi(a, pk.scan.rssi_dbm)
            x, p, _ = self._filters[a]
            self.tracks[a].xyt, self.tracks[a].cov_world = x[:3].copy(), p[:3, :3].copy()
            self._record(a, stamp_s)

    def _predict(self, a: str, pk: MeasurementPacket, stamp_s: float) -> None:
        x, p, p_ind = self._filters[a]
        dt = max(stamp_s - self._last_s.get(a, stamp_s), 0.0)
        self._last_s[a] = stamp_s
        q_full = np.eye(len(x)) * (self.params.target_speed_mps * dt) ** 2
        q_full[:3, :3] = 0.0
        if pk.odometry is not None:
            delta, q = odometry_increment(pk.odometry, self.tracks[a].spec.odometry_noise)
            f, g = motion_jacobians(x[:3], delta)
            x = x.copy()
            x[:3] = se2.compose(x[:3], delta)
            p, p_ind = p.copy(), p_ind.copy()
            for m in (p, p_ind):
                m[:3, :] = f @ m[:3, :]
                m[:, :3] = m[:, :3] @ f.T
            q_full[:3, :3] = g @ q @ g.T
        self._filters[a] = (x, p + q_full, p_ind + q_full)

    def _update(
        self,
        a: str,
        residual: np.ndarray,
        h: np.ndarray,
        r: np.ndarray,
        name: str,
        *,
        correlated: bool = False,
    ) -> None:
        """EKF update of a's filter; `correlated`: r may be correlated with the state (split
        covariance intersection, `common.split_ci_update`)."""
        x, p, p_ind = self._filters[a]
        r_ind, r_dep = (np.zeros_like(r), r) if correlated else (r, None)
        gate = gate_threshold(len(residual), self.params.gate_prob)
        x, p, p_ind, ok = split_ci_update(x, p, p_ind, residual, h, r_ind, r_dep, gate=gate)
        self._filters[a] = (x, p, p_ind)
        self.count(f"{name}_applied" if ok else f"{name}_gated")

    def _communicated(self, a: str, shared: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
        x = self._filters[a][0]
        for b, (xy_b, p_b) in shared.items():
            if b == a or not self.tracks[b].known_start:
                continue
            k = self._slot(a, b)
            h = np.zeros((2, len(x)))
            h[:, k : k + 2] = np.eye(2)
            r = p_b + 1e-6 * np.eye(2)
            self._update(a, xy_b - x[k : k + 2], h, r, "broadcasts", correlated=True)

    def _relative(self, a: str, pk: MeasurementPacket) -> None:
        for r in pk.ranges:
            if r.to_agent not in self._others[a] or not self.tracks[r.to_agent].known_start:
                continue
            x = self._filters[a][0]
            k = self._slot(a, r.to_agent)
            d, u = range_and_gradient(x[:2], x[k : k + 2])
            h = np.zeros((1, len(x)))
            h[0, :2], h[0, k : k + 2] = u, -u
            sigma = self.range_sigma_m(pk, r.sigma_m)
            self._update(a, np.array([r.range_m - d]), h, np.array([[sigma**2]]), "ranges")
        for rb in pk.range_bearings:
            if rb.to_agent is None or rb.to_agent not in self._others[a]:
                continue
            x = self._filters[a][0]
            k = self._slot(a, rb.to_agent)
            d, u = range_and_gradient(x[k : k + 2], x[:2])
            bearing = np.arctan2(u[1], u[0]) - x[2]
            perp = np.array([-u[1], u[0]]) / d
            h = np.zeros((2, len(x)))
            h[0, :2], h[0, k : k + 2] = -u, u
            h[1, :2], h[1, 2], h[1, k : k + 2] = -perp, -1.0, perp
            resid = np.array([rb.range_m - d, float(se2.wrap_angle(rb.bearing_rad - bearing))])
            sr = rb.sigma_range_m or self.cfg.fusion.range_bearing_sigma_range_m
            sb = rb.sigma_bearing_rad or self.cfg.fusion.range_bearing_sigma_bearing_rad
            self._update(a, resid, h, np.diag([sr**2, sb**2]), "range_bearings")

    def _rssi(self, a: str, rssi_dbm: np.ndarray) -> None:
        radio = self.radio
        heard = rssi_dbm > radio.floor_dbm
        if not np.any(heard):
            return
        x = self._filters[a][0]
        pred, jac = radio.predict(x[:2], np.zeros(len(rssi_dbm)))
        h = np.zeros((int(heard.sum()), len(x)))
        h[:, :2] = jac[heard]
        sigma = radio.sigma_db + self.cfg.fusion.rssi_model_sigma_db
        r = np.eye(int(heard.sum())) * sigma**2
        self._update(a, (rssi_dbm - pred)[heard].astype(float), h, r, "rssi")
