"""MS/AE-CL: localization as source localization, by analytical then iterative multilateration.

Kept: at every stamp each agent is a "source" located from its ranges to anchors of known
position: first in closed form (the linearised range equations, each minus the first, solved by
least squares), then refined by Gauss-Newton / Levenberg-Marquardt (`common.multilaterate`),
whose inverse Gauss-Newton information is the fix's covariance.
Adapted: the anchors are the neighbours' broadcast estimates (their covariance added to the
range variance) and, on radio runs, the known beacons with ranges from path-loss inversion of
the RSSI. A snapshot fix gives no heading, so the fix enters an odometry Kalman filter as a
position measurement (chi-square gated), and the heading comes from odometry alone. With fewer
than `fix_min_anchors` anchors (or a collinear geometry) the agent dead-reckons.
A fix that used a neighbour as an anchor carries that neighbour's error, the same error at
every stamp and correlated with ours (the neighbour ranged us too); it enters by split
covariance intersection (`common.split_ci_update`), its whole covariance counted as possibly
correlated. A fix from the fixed beacons alone has fresh, independent noise and enters by the
plain EKF update. Fusing neighbour-anchored fixes as independent made the filter
overconfident (`docs/evaluation.md`, ANEES before and after).
"""

from __future__ import annotations

import numpy as np

from api.schemas import MeasurementPacket
from gpc_server.methods.baselines.common import (
    SyncedFleet,
    gate_threshold,
    multilaterate,
)

_H_POSITION = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


class MsAeCl(SyncedFleet):
    """Per-agent snapshot multilateration fused with odometry."""

    def _step(self, stamp_s: float, packets: dict[str, MeasurementPacket]) -> None:
        for a, pk in packets.items():
            self.predict(a, pk)
        shared = {a: (t.xyt[:2].copy(), t.cov_world[:2, :2].copy()) for a, t in self.tracks.items()}
        for a, pk in packets.items():
            self.broadcast_estimate(a, stamp_s)
            if self.tracks[a].known_start:
                self._fix_update(pk, shared)
            self._record(a, stamp_s)

    def _anchors(
        self, pk: MeasurementPacket, shared: dict[str, tuple[np.ndarray, np.ndarray]]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """Anchor positions, ranges, sigmas, and how many anchors are neighbours."""
        xy, rng, sig = [], [], []
        for r in pk.ranges:
            if r.to_agent in shared and self.tracks[r.to_agent].known_start:
                pj, cj = shared[r.to_agent]
                xy.append(pj)
                rng.append(r.range_m)
                sig.append(np.sqrt(self.range_sigma_m(pk, r.sigma_m) ** 2 + np.trace(cj) / 2))
        neighbours = len(xy)
        if pk.scan is not None and pk.scan.rssi_dbm is not None:
            heard = pk.scan.rssi_dbm > self.radio.floor_dbm
            d, s = self.radio.ranges_m(pk.scan.rssi_dbm.astype(float))
            xy.extend(self.radio.beacons_xy_m[heard])
            rng.extend(d[heard])
            sig.extend(s[heard])
        return np.reshape(xy, (-1, 2)), np.asarray(rng), np.asarray(sig), neighbours

    def _fix_update(
        self, pk: MeasurementPacket, shared: dict[str, tuple[np.ndarray, np.ndarray]]
    ) -> None:
        anchors, ranges, sigmas, neighbours = self._anchors(pk, shared)
        if len(anchors) < self.params.fix_min_anchors:
            self.count("too_few_anchors")
            return
        fix = multilaterate(anchors, ranges, sigmas)
        if fix is None:
            self.count("degenerate_geometry")
            return
        t = self.tracks[pk.agent_id]
        zero = np.zeros((2, 2))
        ok = self.update(
            pk.agent_id,
            fix.xy_m - t.xyt[:2],
            _H_POSITION,
            zero if neighbours else fix.cov_xy,
            fix.cov_xy if neighbours else None,
            gate=gate_threshold(2, self.params.gate_prob),
        )
        self.count("fixes_applied" if ok else "fixes_gated")
