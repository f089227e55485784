"""SI-LoT: soft-information fusion of inter- and intra-agent measurements with particles.

Kept: the soft-information idea (Conti, Win et al.): every measurement enters as a full,
non-Gaussian likelihood over the agent's state rather than a Gaussian point estimate, and the
belief itself is a sample set. Intra-agent soft information: odometry sampled through the motion
model, and on radio runs the RSSI likelihood of every known beacon as a mixture over the number
of walls (0..3 equally likely a priori: the map is not assumed). Inter-agent soft information:
the range likelihood p(d_ij | x_i) marginalised over the neighbour's belief, a subsample of its
particles (`shared_particles`, the message actually sent), with a uniform outlier part
(`outlier_weight`) so NLOS / wrong ranges cannot empty the particle set. The number of walls
between an agent and a beacon (0..3, the map is not assumed) is a hidden state of each
particle, not noise: it stays the same while the agent moves (a bias along the path), so every
particle carries, per beacon, a discrete belief over the wall count (a hidden Markov chain,
changing with probability 0.02 per stamp, updated by Bayes' rule from that particle's RSSI
likelihoods: Rao-Blackwellised). Drawn afresh as an equal mixture at every stamp, the same
bias counted as new evidence ten times a second: radio/indoor and mixed, seed 0, ANEES 7.4 /
22.3 and RMSE 0.146 / 0.238 m, against 1.6 / 1.9 and 0.067 / 0.076 m with the RSSI left out.
Adapted: one bootstrap particle filter per agent with systematic resampling when the effective
sample size falls below half; the reported pose is the weighted mean and its covariance the
weighted sample covariance in the body tangent (positive definite by a 1e-6 floor).

Re-sent beliefs (split covariance intersection on the clouds). A neighbour's belief is sent at
every stamp (10 Hz) and was itself built from ranges to us: its error is the same from one
stamp to the next and correlated with ours. Marginalising the range likelihood over it as if it
were fresh at every stamp counts that information ten times a second; measured on
lidar2d/indoor and mixed, seed 0: ANEES 5.0 / 8.5 growing over the episode (3.3 -> 7.2 and
2.4 -> 16.7 from the first to the last third), 2.1 / 1.9 with no ranges, and unchanged with
1000 particles instead of 200 (4.6 / 10.5), so neither the particle count nor the clouds'
spread is the cause (docs/evaluation.md). Each range update is therefore the particle form of
`common.split_ci_update`: the part of the own cloud not known to be independent (its
covariance minus `cov_ind`, the start prior and odometry noise, tracked to first order) is
inflated by 1/w about its mean, the neighbour's shared particles by 1/(1 - w) about theirs,
and the range's own sigma stays fresh; w is the split-CI weight of the moment-matched update
(`common.split_ci_weight`), and the likelihood itself stays the full non-Gaussian one. RSSI
against the fixed beacons is independent information and is applied as before.
"""

from __future__ import annotations

import numpy as np

from api.schemas import AgentSpec, MeasurementPacket
from gpc_server import se2
from gpc_server.methods.baselines.common import SyncedFleet, motion_jacobians, split_ci_weight
from gpc_server.odometry import odometry_increment

_MAX_WALLS = 8
_WALL_SWITCH = 0.02  # per stamp: a beacon's wall count changes every ~50 stamps (~5 m at 1 m/s)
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
        self._walls: dict[str, np.ndarray] = getattr(self, "_walls", {})  # (P, K, walls + 1)

    def _step(self, stamp_s: float, packets: dict[str, MeasurementPacket]) -> None:
        for a, pk in packets.items():
            if pk.odometry is not None:
                self._propagate(a, pk)
        shared = {a: self._share(a, stamp_s) for a in packets}
        for a, pk in packets.items():
            self._summarise(a)
            if self.tracks[a].known_start:
                self._apply_ranges(a, pk, shared)
            if pk.scan is not None and pk.scan.rssi_dbm is not None:
                self._reweight(a, self._rssi_log_lik(a, pk.scan.rssi_dbm))
                self._summarise(a)
            self._record(a, stamp_s)

    def _propagate(self, a: str, pk: MeasurementPacket) -> None:
        assert pk.odometry is not None
        t = self.tracks[a]
        delta, q = odometry_increment(pk.odometry, t.spec.odometry_noise)
        f, g = motion_jacobians(t.xyt, delta)
        t.cov_ind = f @ t.cov_ind @ f.T + g @ q @ g.T  # the start prior and odometry noise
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

    def _apply_ranges(self, a: str, pk: MeasurementPacket, shared: dict[str, np.ndarray]) -> None:
        """One split-CI particle update per range to a world-frame neighbour (module doc)."""
        t = self.tracks[a]
        for r in pk.ranges:
            if r.to_agent not in shared or not self.tracks[r.to_agent].known_start:
                continue
            sigma = self.range_sigma_m(pk, r.sigma_m)
            sample = shared[r.to_agent]
            mu_j = sample.mean(axis=0)
            dev_j = sample - mu_j
            p_j = dev_j.T @ dev_j / max(len(sample) - 1, 1)
            diff = t.xyt[:2] - mu_j
            d = max(float(np.hypot(*diff)), 0.1)
            h = np.array([[diff[0] / d, diff[1] / d, 0.0]])
            p, p_ind = t.cov_world, self._independent_part(t.cov_world, t.cov_ind)
            r_dep = h[:, :2] @ p_j @ h[:, :2].T
            w = split_ci_weight(p, p_ind, h, np.array([[sigma**2]]), r_dep)
            if w is None:
                self.count("ranges_unused")
                continue
            self._inflate(a, (p - p_ind) / w + p_ind)
            inflated = mu_j + dev_j / np.sqrt(1.0 - w)
            self._reweight(a, self._range_log_lik(a, r.range_m, sigma, inflated))
            # the independent part after the update: the Gaussian gain of the same update
            p1 = (p - p_ind) / w + p_ind
            k = p1 @ h.T / float((h @ p1 @ h.T + r_dep / (1.0 - w))[0, 0] + sigma**2)
            i_kh = np.eye(3) - k @ h
            t.cov_ind = i_kh @ p_ind @ i_kh.T + sigma**2 * (k @ k.T)
            self._summarise(a)
            self.count("ranges_applied")

    @staticmethod
    def _independent_part(p: np.ndarray, p_ind: np.ndarray) -> np.ndarray:
        """`p_ind` shrunk until p - p_ind is positive semi-definite (the cloud's covariance is
        a sample estimate; the independent part can never exceed it)."""
        lc = np.linalg.cholesky(p)
        m = np.linalg.solve(lc, np.linalg.solve(lc, p_ind).T)
        top = float(np.max(np.linalg.eigvalsh(0.5 * (m + m.T))))
        return p_ind if top <= 1.0 else p_ind / top

    def _inflate(self, a: str, target: np.ndarray) -> None:
        """Move the particles about their weighted mean so that their covariance is `target`."""
        t = self.tracks[a]
        pts = self._particles[a]
        dev = pts - t.xyt
        dev[:, 2] = se2.wrap_angle(dev[:, 2])
        a_map = np.linalg.cholesky(target) @ np.linalg.inv(np.linalg.cholesky(t.cov_world))
        self._particles[a] = t.xyt + dev @ a_map.T

    def _range_log_lik(
        self, a: str, range_m: float, sigma: float, neighbour_xy: np.ndarray
    ) -> np.ndarray:
        """log p(d | x_a), marginalised over the neighbour's (inflated) shared particles, with a
        uniform outlier part."""
        xy = self._particles[a][:, :2]
        w_out = self.params.outlier_weight
        d = np.linalg.norm(xy[:, None, :] - neighbour_xy[None], axis=-1)  # (P, S)
        gauss = np.exp(-0.5 * ((range_m - d) / sigma) ** 2) / (np.sqrt(2 * np.pi) * sigma)
        return np.log((1 - w_out) * gauss.mean(axis=1) + w_out / _OUTLIER_RANGE_M)

    def _rssi_log_lik(self, a: str, rssi_dbm: np.ndarray) -> np.ndarray:
        """log p(rssi | x, past) per particle, the wall count of each beacon marginalised over
        that particle's belief about it, which the same measurement then updates."""
        radio = self.radio
        n_states = _MAX_WALLS + 1
        n, k = self.params.particles, len(radio.beacons_xy_m)
        belief = self._walls.get(a)
        if belief is None:
            belief = np.full((n, k, n_states), 1.0 / n_states)
        stay = 1.0 - _WALL_SWITCH
        belief = stay * belief + (1.0 - stay) / n_states  # the chain's transition
        heard = rssi_dbm > radio.floor_dbm
        xy = self._particles[a][:, :2]
        d = np.maximum(np.linalg.norm(xy[:, None] - radio.beacons_xy_m[heard][None], axis=-1), 0.1)
        free = radio.p0_dbm - 10 * radio.exponent * np.log10(d)  # (P, K_heard)
        walls = np.arange(n_states)[None, None, :] * radio.wall_db
        resid = (rssi_dbm[heard][None, :, None] - (free[:, :, None] - walls)) / radio.sigma_db
        lik = np.exp(-0.5 * resid**2) + 1e-300  # (P, K_heard, walls)
        joint = belief[:, heard] * lik
        per_beacon = joint.sum(axis=2)  # (P, K_heard)
        belief[:, heard] = joint / per_beacon[:, :, None]
        self._walls[a] = belief
        self.count("rssi_applied")
        return np.log(per_beacon).sum(axis=1)

    def _reweight(self, a: str, log_lik: np.ndarray) -> None:
        logw = np.log(self._weights[a] + 1e-300) + log_lik
        w = np.exp(logw - logw.max())
        w /= w.sum()
        if 1.0 / np.sum(w**2) < 0.5 * len(w):
            n = len(w)
            positions = (self._rng.random() + np.arange(n)) / n
            idx = np.minimum(np.searchsorted(np.cumsum(w), positions), n - 1)
            self._particles[a] = self._particles[a][idx]
            if a in self._walls:
                self._walls[a] = self._walls[a][idx]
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
