"""3DMA-GNSS-DCL: decentralized collaborative localization from 3D-mapping-aided absolute fixes
plus inter-agent ranging.

Kept: every agent runs its own EKF (decentralized: no joint state, neighbours' cross-
correlations unknown) that fuses (a) absolute "satellite" measurements corrected with a known
building map (the 3DMA idea: predict from the map which links are blocked / reflected, then
model them instead of trusting them) and (b) inter-agent ranges to neighbours, whose broadcast
estimate and covariance enter as an uncertain anchor (R = sigma^2 + u^T P_j u).
The ranges enter by split covariance intersection (`common.split_ci_update`: sigma^2 fresh,
u^T P_j u possibly correlated), the beacons' RSSI by the plain EKF update (fresh, independent
noise). The plain EKF update used before for the ranges treated the neighbour's error
u^T P_j u as fresh noise at every stamp, although it is the same error re-sent ten times a
second and is itself correlated with ours (the neighbour ranged us): information counted many
times over, and ANEES 4.6-12.3 on 300-step episodes where the centralised UWB-CL, which keeps
the cross-correlations, scores about 2 (`docs/evaluation.md`, before and after).
Adapted: we simulate no GNSS. The radio sensor's fixed beacons (`RadioParams.beacon_xy_m`)
play the satellites: each RSSI is a pseudo-range-like measurement through the log-distance
model, and the known walls (`RunMeta.map_walls_xy_m`) predict the NLOS attenuation at the
current estimate, which is added to the model, with `nlos_sigma_db` more noise on NLOS links.
Lidar agents have no such signal: on lidar runs the method is its DCL part only (odometry and
inter-agent ranges), which the tables should be read with.
"""

from __future__ import annotations

import numpy as np

from api.schemas import MeasurementPacket
from gpc_server.methods.baselines.common import (
    SyncedFleet,
    gate_threshold,
    range_and_gradient,
)


class GnssDcl(SyncedFleet):
    """One EKF per agent: map-aided beacon RSSI and neighbour ranges."""

    def _step(self, stamp_s: float, packets: dict[str, MeasurementPacket]) -> None:
        for a, pk in packets.items():
            t = self.tracks[a]
            self.predict(a, pk)
            if t.known_start and pk.scan is not None and pk.scan.rssi_dbm is not None:
                self._absolute_update(a, pk.scan.rssi_dbm)
        shared = {a: (t.xyt.copy(), t.cov_world.copy()) for a, t in self.tracks.items()}
        for a in packets:
            self.broadcast_estimate(a, stamp_s)
        for a, pk in packets.items():
            if self.tracks[a].known_start:
                self._ranging_update(pk, shared)
            self._record(a, stamp_s)

    def _absolute_update(self, agent_id: str, rssi_dbm: np.ndarray) -> None:
        t, radio = self.tracks[agent_id], self.radio
        heard = rssi_dbm > radio.floor_dbm
        if not np.any(heard):
            return
        walls = radio.walls(t.xyt[:2])
        pred, jac = radio.predict(t.xyt[:2], walls)
        sigma = radio.sigma_db + self.params.nlos_sigma_db * (walls > 0)
        h = np.zeros((int(heard.sum()), 3))
        h[:, :2] = jac[heard]
        ok = self.update(
            agent_id,
            (rssi_dbm - pred)[heard].astype(float),
            h,
            np.diag(sigma[heard] ** 2),
            gate=gate_threshold(int(heard.sum()), self.params.gate_prob),
        )
        self.count("fixes_applied" if ok else "fixes_gated")
        self.count("nlos_links", int(np.sum((walls > 0) & heard)))

    def _ranging_update(
        self, pk: MeasurementPacket, shared: dict[str, tuple[np.ndarray, np.ndarray]]
    ) -> None:
        t = self.tracks[pk.agent_id]
        gate = gate_threshold(1, self.params.gate_prob)
        for r in pk.ranges:
            if r.to_agent not in shared or not self.tracks[r.to_agent].known_start:
                continue
            xj, pj = shared[r.to_agent]
            d, u = range_and_gradient(t.xyt[:2], xj[:2])
            sigma = self.range_sigma_m(pk, r.sigma_m)
            h = np.array([[u[0], u[1], 0.0]])
            ok = self.update(
                pk.agent_id,
                np.array([r.range_m - d]),
                h,
                np.array([[sigma**2]]),
                np.array([[u @ pj[:2, :2] @ u]]),
                gate=gate,
            )
            self.count("ranges_applied" if ok else "ranges_gated")
