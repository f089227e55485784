"""VIO-UWB-CLSR: odometry and inter-agent UWB ranges fused in a sliding-window optimisation.

Kept: the sliding-window (fixed-lag) nonlinear least squares of the original: every agent's
keyframe poses of the last `window_s` seconds are optimised jointly from odometry between
factors (eq. (16)) and inter-agent range factors (eq. (17)); older states are marginalised
into a prior. GTSAM's `IncrementalFixedLagSmoother` does the windowing and marginalisation;
the per-pose covariance is the smoother's marginal at the newest keyframe.
Adapted: wheel odometry stands in for VIO (no camera is simulated), a keyframe is taken every
`keyframe_every` packets, and only the ranges measured at keyframe stamps enter the window.
Poses between keyframes are the last keyframe composed with the odometry since (causal, like
the online output of the original).
"""

from __future__ import annotations

import gtsam
import numpy as np

from api.schemas import AgentSpec, MeasurementPacket
from gpc_server import se2
from gpc_server.methods.baselines.common import SyncedFleet
from gpc_server.odometry import odometry_increment
from graph.factors import odometry_factor, prior_factor, range_factor
from graph.keys import pose_key
from graph.lie import as_xyt, pose2


class VioUwbClsr(SyncedFleet):
    """Fixed-lag smoother over all agents' keyframes."""

    def _on_agent(self, spec: AgentSpec) -> None:
        if not hasattr(self, "_smoother"):
            self._smoother = gtsam.IncrementalFixedLagSmoother(
                self.params.window_s, gtsam.ISAM2Params()
            )
            self._index: dict[str, int] = {}
            self._kf: dict[str, int] = {}  # next keyframe index
            self._acc: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # odometry since keyframe
            self._kf_state: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # xyt, body cov
            self._stamps = 0
        self._index[spec.agent_id] = len(self._index)
        self._kf[spec.agent_id] = 0

    def _step(self, stamp_s: float, packets: dict[str, MeasurementPacket]) -> None:
        for a, pk in packets.items():
            self._accumulate(a, pk)
        keyframe = self._stamps % self.params.keyframe_every == 0 or any(
            a not in self._kf_state for a in packets
        )
        self._stamps += 1
        if keyframe:
            self._optimise(stamp_s, packets)
        for a in packets:
            pose, cov = self._current(a)
            self.tracks[a].xyt = pose
            self._record(a, stamp_s, cov_body=cov)

    def _accumulate(self, a: str, pk: MeasurementPacket) -> None:
        if pk.odometry is None or a not in self._kf_state:
            return
        delta, q = odometry_increment(pk.odometry, self.tracks[a].spec.odometry_noise)
        d_acc, q_acc = self._acc[a]
        ad = se2.adjoint(se2.inverse(delta))
        self._acc[a] = (se2.compose(d_acc, delta), ad @ q_acc @ ad.T + q)

    def _current(self, a: str) -> tuple[np.ndarray, np.ndarray]:
        kf_xyt, kf_cov = self._kf_state[a]
        d_acc, q_acc = self._acc[a]
        ad = se2.adjoint(se2.inverse(d_acc))
        cov = ad @ kf_cov @ ad.T + q_acc
        return se2.compose(kf_xyt, d_acc), 0.5 * (cov + cov.T)

    def _optimise(self, stamp_s: float, packets: dict[str, MeasurementPacket]) -> None:
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        stamps = gtsam.FixedLagSmootherKeyTimestampMap()
        new_keys: dict[str, int] = {}
        for a in packets:
            key = pose_key(self._index[a], self._kf[a])
            if self._kf[a] == 0:
                t = self.tracks[a]
                graph.add(
                    prior_factor(
                        key,
                        t.xyt,
                        sigma_xy_m=np.sqrt(self.p0_world[0, 0]),
                        sigma_theta_rad=np.sqrt(self.p0_world[2, 2]),
                    )
                )
                values.insert(key, pose2(t.xyt))
            else:
                prev = pose_key(self._index[a], self._kf[a] - 1)
                d_acc, q_acc = self._acc[a]
                graph.add(odometry_factor(prev, key, d_acc, q_acc))
                values.insert(key, pose2(self._current(a)[0]))
            stamps.insert((key, stamp_s))
            new_keys[a] = key
        for a, pk in packets.items():
            for r in pk.ranges:
                if r.to_agent in new_keys and self._cooperates(a, r.to_agent):
                    sigma = self.range_sigma_m(pk, r.sigma_m)
                    graph.add(
                        range_factor(new_keys[a], new_keys[r.to_agent], r.range_m, sigma_m=sigma)
                    )
                    self.count("ranges_applied")
        self._smoother.update(graph, values, stamps)
        estimate = self._smoother.calculateEstimate()
        for a, key in new_keys.items():
            self._kf_state[a] = (
                as_xyt(estimate.atPose2(key)),
                self._smoother.marginalCovariance(key),
            )
            self._acc[a] = (np.zeros(3), np.zeros((3, 3)))
            self._kf[a] += 1

    def _cooperates(self, a: str, b: str) -> bool:
        return self.tracks[a].known_start and self.tracks[b].known_start
