"""What the eight comparison methods share: stamp-synchronised stepping, world-frame EKF maths,
the radio path-loss model, multilateration and the bytes of peer-to-peer messages.

Filters here keep world-frame states (x_m, y_m, theta_rad) with an additive covariance `P_world`;
`body_cov` turns it into the body-frame tangent covariance of `Trajectory.cov_xyt` (GTSAM
convention, first order): T_true = T_est Exp(xi) gives dp_world = R(theta) xi_xy, so
P_body = J P_world J^T with J = blockdiag(R(theta)^T, 1).

Agents with an unknown start pose are dead-reckoned in their own frame and take part in no
cooperative update (every baseline here assumes known starts, as eq. (4) does).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np
from scipy.optimize import least_squares
from scipy.stats import chi2

from api.errors import InputError
from api.schemas import AgentSpec, MeasurementPacket, RadioParams
from gpc_server import se2
from gpc_server.config import GPCConfig
from gpc_server.methods.base import AgentEstimate
from gpc_server.odometry import odometry_increment
from gpc_server.runlog import RunMeta
from gpc_server.sim.sensors import walls_crossed
from gpc_server.sim.worlds import World
from gpc_server.trajectory import Trajectory
from graph.types import own_frame

_LN10 = float(np.log(10.0))
_MIN_RANGE_M = 0.1


@dataclass
class AgentTrack:
    """One agent's recorded estimates (one per packet) and its current filter state."""

    spec: AgentSpec
    xyt: np.ndarray
    cov_world: np.ndarray
    cov_ind: np.ndarray  # the part of cov_world independent of the neighbours (split CI)
    stamps_s: list[float] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)
    covs: list[np.ndarray] = field(default_factory=list)

    @property
    def known_start(self) -> bool:
        return self.spec.start_pose is not None

    @property
    def frame(self) -> str:
        return "world" if self.known_start else own_frame(self.spec.agent_id)


class SyncedFleet(ABC):
    """Base of the baselines: buffers the packets of one stamp, then calls `_step` once.

    Packets of equal stamp (to 1 us) form a group; a packet with another stamp closes it, and
    `trajectories()` closes the last one. Subclasses implement `_step` and call `_record`.
    """

    def __init__(self, meta: RunMeta, cfg: GPCConfig) -> None:
        self.meta, self.cfg, self.params = meta, cfg, cfg.eval.baselines
        sxy, sth = cfg.graph.prior_sigma_xy_m, cfg.graph.prior_sigma_theta_rad
        self.p0_world = np.diag([sxy**2, sxy**2, sth**2])
        self.tracks: dict[str, AgentTrack] = {}
        self.counts: dict[str, int] = {}
        self.peer_bytes: dict[str, int] = {}
        self._group: list[MeasurementPacket] = []
        self._radio: RadioModel | None = None  # the beacons, from the first radio agent

    @property
    def radio(self) -> RadioModel:
        """The beacons' model; only radio updates (RSSI in a packet) ask for it."""
        assert self._radio is not None, "an RSSI update needs a registered radio agent"
        return self._radio

    # --- Estimator protocol ------------------------------------------------------------------

    def add_agent(self, spec: AgentSpec) -> None:
        if spec.agent_id in self.tracks:
            raise InputError(f"agent {spec.agent_id!r} is already registered")
        sp = spec.start_pose
        start = np.zeros(3) if sp is None else np.array([sp.x, sp.y, sp.theta])
        g = self.cfg.graph
        p0 = spec.start_cov_xyt(g.prior_sigma_xy_m, g.prior_sigma_theta_rad)  # declared, if any
        p0 = self.p0_world if p0 is None else p0
        self.tracks[spec.agent_id] = AgentTrack(spec, start, p0.copy(), p0.copy())
        self.peer_bytes[spec.agent_id] = 0
        if isinstance(spec.sensor, RadioParams) and self._radio is None:
            self._radio = RadioModel.of(spec.sensor, self.meta)
        self._on_agent(spec)

    def ingest(self, packet: MeasurementPacket) -> None:
        if packet.agent_id not in self.tracks:
            raise InputError(f"agent {packet.agent_id!r} is not registered: register it first")
        if self._group and round(self._group[0].stamp_s * 1e6) != round(packet.stamp_s * 1e6):
            self._flush()
        self._group.append(packet)

    def latest(self) -> dict[str, AgentEstimate]:
        self._flush()
        return {
            a: AgentEstimate(
                a,
                t.stamps_s[-1],
                t.poses[-1],
                t.covs[-1],
                t.frame,
                "merged" if t.known_start else "unmerged",
            )
            for a, t in self.tracks.items()
            if t.stamps_s
        }

    def trajectories(self) -> dict[str, Trajectory]:
        self._flush()
        return {
            a: Trajectory(np.array(t.stamps_s), np.stack(t.poses), np.stack(t.covs), t.frame)
            for a, t in self.tracks.items()
            if t.stamps_s
        }

    def stats(self) -> dict[str, Any]:
        return {"counts": dict(sorted(self.counts.items())), "peer_bytes": dict(self.peer_bytes)}

    # --- for subclasses ----------------------------------------------------------------------

    def _on_agent(self, spec: AgentSpec) -> None:  # noqa: B027 - an optional hook
        """Hook: an agent was registered (nothing to do by default)."""

    @abstractmethod
    def _step(self, stamp_s: float, packets: dict[str, MeasurementPacket]) -> None:
        """Apply one stamp's packets of every agent (each baseline's own update)."""

    def _flush(self) -> None:
        if not self._group:
            return
        group, self._group = self._group, []
        self._step(group[0].stamp_s, {p.agent_id: p for p in group})

    def _record(self, agent_id: str, stamp_s: float, cov_body: np.ndarray | None = None) -> None:
        """Append the agent's current state (`xyt`, `cov_world`, or the body-frame `cov_body`
        when given) as its estimate at stamp_s."""
        t = self.tracks[agent_id]
        if t.stamps_s and stamp_s <= t.stamps_s[-1]:
            self.count("packets_out_of_order")
            return
        t.xyt = np.array([t.xyt[0], t.xyt[1], float(se2.wrap_angle(t.xyt[2]))])
        t.stamps_s.append(stamp_s)
        t.poses.append(t.xyt.copy())
        t.covs.append(body_cov(t.xyt, t.cov_world) if cov_body is None else cov_body)

    def predict(self, agent_id: str, packet: MeasurementPacket) -> None:
        """EKF prediction of the agent's pose by the packet's odometry (no odometry: none);
        the odometry noise is independent of everything, so it adds to `cov_ind` too."""
        if packet.odometry is None:
            return
        t = self.tracks[agent_id]
        delta, q = odometry_increment(packet.odometry, t.spec.odometry_noise)
        f, g = motion_jacobians(t.xyt, delta)
        t.cov_ind = f @ t.cov_ind @ f.T + g @ q @ g.T
        t.xyt, t.cov_world = predict_pose(t.xyt, t.cov_world, delta, q)

    def update(
        self,
        agent_id: str,
        residual: np.ndarray,
        h: np.ndarray,
        r_ind: np.ndarray,
        r_dep: np.ndarray | None = None,
        *,
        gate: float | None = None,
    ) -> bool:
        """`split_ci_update` of the agent's pose; True when the gate accepted it."""
        t = self.tracks[agent_id]
        t.xyt, t.cov_world, t.cov_ind, ok = split_ci_update(
            t.xyt, t.cov_world, t.cov_ind, residual, h, r_ind, r_dep, gate=gate
        )
        return ok

    def count(self, name: str, n: int = 1) -> None:
        self.counts[name] = self.counts.get(name, 0) + n

    def send(self, agent_id: str, message: dict[str, Any]) -> None:
        """Count the msgpack bytes of one peer-to-peer message sent by `agent_id`."""
        self.peer_bytes[agent_id] += len(msgpack.packb(message, use_bin_type=True))

    def broadcast_estimate(self, agent_id: str, stamp_s: float) -> None:
        """The message of decentralised methods: own pose and its covariance (float32)."""
        t = self.tracks[agent_id]
        self.send(
            agent_id,
            {
                "agent_id": agent_id,
                "stamp_s": stamp_s,
                "xyt": t.xyt.astype("<f4").tobytes(),
                "cov": t.cov_world[np.triu_indices(3)].astype("<f4").tobytes(),
            },
        )

    def range_sigma_m(self, packet: MeasurementPacket, sigma_m: float | None) -> float:
        return sigma_m or self.tracks[packet.agent_id].spec.range_sigma_m


# --- maths --------------------------------------------------------------------------------------


def body_cov(xyt: np.ndarray, cov_world: np.ndarray) -> np.ndarray:
    """World-frame additive covariance -> body-frame tangent covariance (see module doc)."""
    c, s = np.cos(xyt[2]), np.sin(xyt[2])
    j = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    out = j @ cov_world @ j.T
    return 0.5 * (out + out.T)


def motion_jacobians(xyt: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F, G) of x' = x (+) delta: d x' / d x and d x' / d delta, both 3x3."""
    c, s = np.cos(xyt[2]), np.sin(xyt[2])
    dx, dy = delta[0], delta[1]
    f = np.array([[1.0, 0.0, -s * dx - c * dy], [0.0, 1.0, c * dx - s * dy], [0.0, 0.0, 1.0]])
    g = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return f, g


def predict_pose(
    xyt: np.ndarray, cov_world: np.ndarray, delta: np.ndarray, q: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """EKF prediction of one pose by a body-frame odometry increment with covariance q."""
    f, g = motion_jacobians(xyt, delta)
    return se2.compose(xyt, delta), f @ cov_world @ f.T + g @ q @ g.T


def gate_threshold(dof: int, prob: float) -> float:
    return float(chi2.ppf(prob, dof))


def ekf_update(
    x: np.ndarray,
    p: np.ndarray,
    residual: np.ndarray,
    h: np.ndarray,
    r: np.ndarray,
    *,
    gate: float | None = None,
) -> tuple[np.ndarray, np.ndarray, bool]:
    """Joseph-form EKF update; (x, p, accepted). `gate`: chi-square bound on the innovation."""
    s = h @ p @ h.T + r
    s_inv_r = np.linalg.solve(s, residual)
    if gate is not None and float(residual @ s_inv_r) > gate:
        return x, p, False
    k = p @ h.T @ np.linalg.inv(s)
    i_kh = np.eye(len(x)) - k @ h
    p_new = i_kh @ p @ i_kh.T + k @ r @ k.T
    return x + k @ residual, 0.5 * (p_new + p_new.T), True


_GOLDEN = (np.sqrt(5.0) - 1.0) / 2.0
_CI_ITERATIONS = 8  # golden-section steps for w: the bracket shrinks to 2 % of (0, 1)


def split_ci_update(
    x: np.ndarray,
    p: np.ndarray,
    p_ind: np.ndarray,
    residual: np.ndarray,
    h: np.ndarray,
    r_ind: np.ndarray,
    r_dep: np.ndarray | None = None,
    *,
    gate: float | None = None,
    block: int = 3,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """Split covariance intersection (Julier & Uhlmann 2001; for cooperative localization, Li &
    Nashashibi 2013): (x, P, P_ind, accepted).

    P_ind <= P is the part of the prior's covariance known to be independent of everything else
    (the start prior, odometry noise, fresh sensor noise); P - P_ind may be correlated with the
    measurement in an unknown way. The measurement noise splits the same way: r_ind fresh (a
    range's own sigma^2), r_dep possibly correlated (a neighbour's broadcast covariance, re-sent
    at every stamp and itself built from what we sent it). For w in (0, 1) the Kalman update of
    P1 = (P - P_ind) / w + P_ind with R = r_dep / (1 - w) + r_ind is consistent for ANY such
    correlation; w minimises det of the leading `block` x `block` (the own pose) of the result
    (golden-section search), w = 1 (measurement unused) included. Without r_dep it is the plain
    Joseph-form EKF update, with P_ind carried along. The gate tests the innovation against
    H P H^T + r_ind + r_dep.

    The plain EKF update, used before for such measurements, counts the neighbour's error as
    fresh noise at every stamp: the decentralised baselines reached ANEES 4-12, MS/AE-CL up to
    103 (consistent: 3; `docs/evaluation.md`).
    """
    r_all = r_ind if r_dep is None else r_ind + r_dep
    if gate is not None:
        s = h @ p @ h.T + r_all
        if float(residual @ np.linalg.solve(s, residual)) > gate:
            return x, p, p_ind, False
    if r_dep is None:
        return (*_kalman(x, p, p_ind, residual, h, r_ind, r_ind), True)
    w = split_ci_weight(p, p_ind, h, r_ind, r_dep, block=block)
    if w is None:  # w = 1: the measurement adds nothing
        return x, p, p_ind, True
    p_dep = p - p_ind
    r_w = r_dep / (1.0 - w) + r_ind
    return (*_kalman(x, p_dep / w + p_ind, p_ind, residual, h, r_w, r_ind), True)


def split_ci_weight(
    p: np.ndarray,
    p_ind: np.ndarray,
    h: np.ndarray,
    r_ind: np.ndarray,
    r_dep: np.ndarray,
    *,
    block: int = 3,
) -> float | None:
    """The split-CI weight w of `split_ci_update`: the w in (0, 1) minimising det of the own-pose
    block of the updated covariance (golden-section search), None when no w beats w = 1 (the
    measurement unused). SI-LoT applies it to the moments of its particle clouds."""
    p_dep = p - p_ind

    def det_at(w: float) -> float:
        """det of the own-pose block after the update with weight w (standard form: the
        optimal gain makes it equal to the Joseph form)."""
        p1 = p_dep / w + p_ind
        ph = p1[:block] @ h.T
        s = h @ p1 @ h.T + r_dep / (1.0 - w) + r_ind
        return float(np.linalg.det(p1[:block, :block] - ph @ np.linalg.solve(s, ph.T)))

    # golden-section search of w on (0, 1) (log det is unimodal in w for plain CI)
    lo, hi = 1e-3, 1.0 - 1e-3
    a, b = hi - _GOLDEN * (hi - lo), lo + _GOLDEN * (hi - lo)
    fa, fb = det_at(a), det_at(b)
    for _ in range(_CI_ITERATIONS):
        if fa < fb:
            hi, b, fb = b, a, fa
            a = hi - _GOLDEN * (hi - lo)
            fa = det_at(a)
        else:
            lo, a, fa = a, b, fb
            b = lo + _GOLDEN * (hi - lo)
            fb = det_at(b)
    w, det = (a, fa) if fa < fb else (b, fb)
    if det >= float(np.linalg.det(p[:block, :block])):
        return None
    return w


def _kalman(
    x: np.ndarray,
    p: np.ndarray,
    p_ind: np.ndarray,
    residual: np.ndarray,
    h: np.ndarray,
    r: np.ndarray,
    r_ind: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Joseph-form update of P and of its independent part with the same gain."""
    k = p @ h.T @ np.linalg.inv(h @ p @ h.T + r)
    i_kh = np.eye(len(x)) - k @ h
    p_new = i_kh @ p @ i_kh.T + k @ r @ k.T
    pi_new = i_kh @ p_ind @ i_kh.T + k @ r_ind @ k.T
    return x + k @ residual, 0.5 * (p_new + p_new.T), 0.5 * (pi_new + pi_new.T)


def range_and_gradient(p_a: np.ndarray, p_b: np.ndarray) -> tuple[float, np.ndarray]:
    """|p_a - p_b| and its gradient w.r.t. p_a (the unit vector from b to a)."""
    diff = p_a - p_b
    d = max(float(np.hypot(diff[0], diff[1])), _MIN_RANGE_M)
    return d, diff / d


# --- radio: log-distance path loss against known beacons ----------------------------------------


@dataclass(frozen=True)
class RadioModel:
    """RSSI(p) = p0 - 10 n log10 |p - b| - A walls(p, b): the simulator's model, eq. (2).

    `walls` counts the known map's walls on the line of sight (None when no map is known).
    """

    beacons_xy_m: np.ndarray  # (K, 2)
    p0_dbm: float
    exponent: float
    wall_db: float
    sigma_db: float
    floor_dbm: float
    world: World | None

    @classmethod
    def of(cls, sensor: RadioParams, meta: RunMeta) -> RadioModel:
        world = None
        if meta.map_walls_xy_m:
            walls = np.asarray(meta.map_walls_xy_m, dtype=float)
            world = World("map", walls, (0.0, 0.0, 0.0, 0.0), np.zeros((0, 4)))
        return cls(
            np.asarray(sensor.beacon_xy_m, dtype=float),
            sensor.p0_dbm,
            sensor.path_loss_exponent,
            sensor.wall_attenuation_db,
            sensor.shadowing_sigma_db,
            sensor.floor_dbm,
            world,
        )

    def walls(self, xy: np.ndarray) -> np.ndarray:
        """Walls between xy and each beacon, (K,), from the known map."""
        if self.world is None:
            return np.zeros(len(self.beacons_xy_m), dtype=int)
        a = np.broadcast_to(xy, self.beacons_xy_m.shape)
        return walls_crossed(self.world, a, self.beacons_xy_m)

    def predict(self, xy: np.ndarray, walls: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Predicted RSSI (K,) and its Jacobian w.r.t. xy (K, 2)."""
        diff = xy - self.beacons_xy_m
        d = np.maximum(np.linalg.norm(diff, axis=1), _MIN_RANGE_M)
        rssi = self.p0_dbm - 10.0 * self.exponent * np.log10(d) - self.wall_db * walls
        jac = -10.0 * self.exponent / _LN10 * diff / (d**2)[:, None]
        return rssi, jac

    def ranges_m(self, rssi_dbm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Path-loss inversion (walls ignored): ranges (K,) and their 1-sigma (K,)."""
        d = 10.0 ** ((self.p0_dbm - rssi_dbm) / (10.0 * self.exponent))
        return d, d * _LN10 * self.sigma_db / (10.0 * self.exponent)


# --- multilateration ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Fix:
    xy_m: np.ndarray
    cov_xy: np.ndarray
    cost: float


def multilaterate(anchors_xy: np.ndarray, ranges_m: np.ndarray, sigmas_m: np.ndarray) -> Fix | None:
    """Analytical then iterative multilateration: linear least squares (range equations minus
    the first one), refined by Gauss-Newton / Levenberg-Marquardt (`scipy` least_squares).

    None when fewer than three anchors or a degenerate (collinear) geometry.
    """
    if len(anchors_xy) < 3:
        return None
    a0, r0 = anchors_xy[0], ranges_m[0]
    lin_a = 2.0 * (anchors_xy[1:] - a0)
    lin_b = r0**2 - ranges_m[1:] ** 2 + np.sum(anchors_xy[1:] ** 2 - a0**2, axis=1)
    if np.linalg.matrix_rank(lin_a, tol=1e-3) < 2:
        return None
    guess = np.linalg.lstsq(lin_a, lin_b, rcond=None)[0]

    def residual(xy: np.ndarray) -> np.ndarray:
        return (np.linalg.norm(anchors_xy - xy, axis=1) - ranges_m) / sigmas_m

    sol = least_squares(residual, guess, method="lm")
    jac = sol.jac
    info = jac.T @ jac
    if np.linalg.cond(info) > 1e8:
        return None
    dof = max(len(anchors_xy) - 2, 1)
    scale = max(1.0, 2.0 * float(sol.cost) / dof)  # inflate by the residual when it is large
    return Fix(sol.x, np.linalg.inv(info) * scale, float(sol.cost))
