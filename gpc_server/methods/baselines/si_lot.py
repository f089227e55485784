"""SI-LoT: soft-information fusion of inter- and intra-agent measurements with particles.

Kept: the soft-information idea (Conti, Win et al.): every measurement enters as a full,
non-Gaussian likelihood over the agent's state rather than a Gaussian point estimate, and the
belief itself is a sample set. Intra-agent soft information: odometry sampled through the motion
model, and on radio runs the RSSI likelihood of every known beacon as a mixture over the number
of walls (0..3 equally likely a priori: the map is not assumed). Inter-agent soft information:
the range likelihood p(d_ij | x_i) marginalised over the neighbour's belief, a subsample of its
particles (`shared_particles`, the message actually sent), with a uniform outlier part
(`outlier_weight`) so NLOS / wrong ranges cannot empty the particle set.
Adapted: one bootstrap particle filter per agent with systematic resampling when the effective
sample size falls below half; the reported pose is the weighted mean and its covariance the
weighted sample covariance in the body tangent (positive definite by a 1e-6 floor).
"""

from __future__ import annotations

import numpy as np

from api.schemas import AgentSpec, MeasurementPacket
from gpc_server import se2
from gpc_server.methods.baselines.common import SyncedFleet
from gpc_server.odometry import odometry_increment

_MAX_WALLS = 3
_COV_FLOOR = 1e-6
_OUTLIER_RANGE_M = 30.0


class SiLot(SyncedFleet):
    """Particle filter per agent with soft range and RSSI likelihoods."""

    def _on_agent(self, spec: AgentSpec) -> None:
        if not hasattr(self, "_rng"):
            self._rng = np.random.default_rng(self.params.seed)
            self._particles: dict[str, np.ndarray] = {}
            self._weights: dict[str, np.ndarray] = {}
        n = self.params.particles
        t = self.tracks[spec.agent_id]
        noise = self._rng.multivariate_normal(np.zeros(3), t.cov_world, n)
        self._particles[spec.agent_id] = t.xyt + noise
        self._weights[spec.agent_id] = np.full(n, 1.0 / n)

    def _step(self, stamp_s: float, packets: dict[str, MeasurementPacket]) -> None:
        for a, pk in packets.items():
            if pk.odometry is not None:
                self._propagate(a, pk)
        shared = {a: self._share(a, stamp_s) for a in packets}
        for a, pk in packets.items():
            log_lik = np.zeros(self.params.particles)
            if self.tracks[a].known_start:
                log_lik += self._range_log_lik(a, pk, shared)
            if pk.scan is not None and pk.scan.rssi_dbm is not None:
                log_lik += self._rssi_log_lik(a, pk.scan.rssi_dbm)
            self._reweight(a, log_lik)
            self._summarise(a)
            self._record(a, stamp_s)

    def _propagate(self, a: str, pk: MeasurementPacket) -> None:
        assert pk.odometry is not None
        delta, q = odometry_increment(pk.odometry, self.tracks[a].spec.odometry_noise)
        pts = self._particles[a]
        noise = self._rng.multivariate_normal(np.zeros(3), q, len(pts))
        self._particles[a] = se2.compose(pts, delta + noise)

    def _share(self, a: str, stamp_s: float) -> np.ndarray:
        """The soft information a neighbour receives: a resampled subset of positions."""
        idx = self._rng.choice(
            len(self._weights[a]), self.params.shared_particles, p=self._weights[a]
        )
        sample = self._particles[a][idx, :2]
        self.send(a, {"agent_id": a, "stamp_s": stamp_s, "xy": sample.astype("<f4").tobytes()})
        return sample

    def _range_log_lik(
        self, a: str, pk: MeasurementPacket, shared: dict[str, np.ndarray]
    ) -> np.ndarray:
        out = np.zeros(self.params.particles)
        xy = self._particles[a][:, :2]
        w_out = self.params.outlier_weight
        for r in pk.ranges:
            if r.to_agent not in shared or not self.tracks[r.to_agent].known_start:
                continue
            sigma = self.range_sigma_m(pk, r.sigma_m)
            d = np.linalg.norm(xy[:, None, :] - shared[r.to_agent][None], axis=-1)  # (P, S)
            gauss = np.exp(-0.5 * ((r.range_m - d) / sigma) ** 2) / (np.sqrt(2 * np.pi) * sigma)
            out += np.log((1 - w_out) * gauss.mean(axis=1) + w_out / _OUTLIER_RANGE_M)
            self.count("ranges_applied")
        return out

    def _rssi_log_lik(self, a: str, rssi_dbm: np.ndarray) -> np.ndarray:
        radio = self.radio
        heard = rssi_dbm > radio.floor_dbm
        xy = self._particles[a][:, :2]
        d = np.maximum(np.linalg.norm(xy[:, None] - radio.beacons_xy_m[heard][None], axis=-1), 0.1)
        free = radio.p0_dbm - 10 * radio.exponent * np.log10(d)  # (P, K)
        walls = np.arange(_MAX_WALLS + 1)[:, None, None] * radio.wall_db
        resid = (rssi_dbm[heard][None, None] - (free[None] - walls)) / radio.sigma_db
        lik = np.exp(-0.5 * resid**2).mean(axis=0)  # mixture over wall counts, (P, K)
        self.count("rssi_applied")
        return np.log(lik + 1e-300).sum(axis=1)

    def _reweight(self, a: str, log_lik: np.ndarray) -> None:
        logw = np.log(self._weights[a] + 1e-300) + log_lik
        w = np.exp(logw - logw.max())
        w /= w.sum()
        if 1.0 / np.sum(w**2) < 0.5 * len(w):
            n = len(w)
            positions = (self._rng.random() + np.arange(n)) / n
            idx = np.minimum(np.searchsorted(np.cumsum(w), positions), n - 1)
            self._particles[a] = self._particles[a][idx]
            w = np.full(n, 1.0 / n)
            self.count("resamples")
        self._weights[a] = w

    def _summarise(self, a: str) -> None:
        """Weighted mean pose and covariance (world frame; `_record` converts it)."""
        pts, w = self._particles[a], self._weights[a]
        theta = np.arctan2(w @ np.sin(pts[:, 2]), w @ np.cos(pts[:, 2]))
        mean = np.array([w @ pts[:, 0], w @ pts[:, 1], theta])
        dev = pts - mean
        dev[:, 2] = se2.wrap_angle(dev[:, 2])
        t = self.tracks[a]
        t.xyt = mean
        t.cov_world = (dev * w[:, None]).T @ dev + _COV_FLOOR * np.eye(3)
