"""MRCLAM's odometry noise from the innovations of a forward filter, without ground truth.

The graph smooths: its estimate between two sightings follows the same odometry, so the
odometry error hides in it (a window NEES against the smoothed estimate came out 0.46, biased
low; docs/real-data.md). A *forward* filter does not: each landmark sighting is predicted from
the past alone (the last fused sightings, then dead reckoning up to now), and its innovation
nu = z - h(x_pred), with covariance S = H P_pred H^T + R, tests the odometry covariance that
grew since. For a consistent model the normalised innovation squared nu^T S^-1 nu of a
range-bearing is chi-square with 2 dof.

Which sightings test the odometry: the camera's errors are correlated over seconds (a target
held near one image position; `mrclam.ar1_inflation`), so a sighting that follows one of the
same target by a short gap has an innovation the filter has already half-absorbed (NIS biased
low). Only *fresh* sightings count: the first of their target by that robot for `fresh_gap_s`
(default 10 s, beyond the range error's correlation time of 7.9 s). Their error is independent
of the state's, which came from other targets and the odometry.

`fit_odometry_factor` finds the factor k on the odometry sigmas (`OdometryNoise` scaled, as
`mrclam:N,odo_sigma=k`) at which the fresh sightings' median NIS is chi2_2's median (1.386); the
median leaves the camera's barcode misreads (2 % of sightings over 0.5 m off) out. The filter
gates at chi2_2(0.999) = 13.8 and does not fuse what it gates.

The filter is the EKF on SE(2) with the body-frame (right) error xi, x = x_hat (+) Exp(xi):
propagation P <- Ad(d^-1) P Ad(d^-1)^T + Q_d with the graph's own odometry increments d and
covariances Q_d (`gpc_server.odometry.odometry_increment`); the update uses the loader's range
and bearing sigmas as written (camera model, AR(1) inflation). Its start pose is found from the
first seconds' sightings (`initial_pose`), not from truth, and the first `burn_in_s` are not
scored.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from api.schemas import OdometryNoise
from gpc_server import se2
from gpc_server.datasets.mrclam_calibration import CameraModel
from gpc_server.odometry import (
    _FLOOR_SIGMA_THETA_RAD,
    _FLOOR_SIGMA_XY_M,
    unicycle_delta,
    unicycle_jacobian,
)
from gpc_server.runlog import RunLog

CHI2_2_MEDIAN = 1.3862943611198906  # 2 ln 2
CHI2_2_GATE = 13.815510557964274  # 0.999 quantile
_INCREMENT_FLOOR = np.diag([_FLOOR_SIGMA_XY_M**2, _FLOOR_SIGMA_XY_M**2, _FLOOR_SIGMA_THETA_RAD**2])


@dataclass(frozen=True)
class RobotSeries:
    """One robot's odometry and landmark sightings on the fleet clock (n ticks, m sightings)."""

    agent_id: str
    stamps_s: np.ndarray  # (n,)
    increments: np.ndarray  # (n - 1, 3) from tick k to k + 1
    twists: np.ndarray  # (n - 1, 3) v, omega, dt: the covariance is recomputed per noise
    tick: np.ndarray  # (m,) the sighting's tick
    landmark_xy: np.ndarray  # (m, 2)
    z: np.ndarray  # (m, 2) range, bearing
    sigma: np.ndarray  # (m, 2) range, bearing sigma as the loader wrote them
    gap_s: np.ndarray  # (m,) since this robot's previous sighting of the same target (inf: none)


def robot_series(run: RunLog, agent_id: str) -> RobotSeries:
    """The landmark sightings and odometry of one agent of an MRCLAM run log."""
    packets = [p for p in run.packets if p.agent_id == agent_id]
    marks = run.header.meta.landmarks_xy_m or {}
    twists: list[tuple[float, float, float]] = []
    rows: list[tuple[float, ...]] = []
    last: dict[str, float] = {}
    for k, p in enumerate(packets):
        if k > 0:
            o = p.odometry
            if o is None or not o.is_twist:
                raise ValueError(f"{agent_id}: packet {k} has no twist odometry")
            twists.append((float(o.v_mps), float(o.omega_radps), float(o.dt_s)))  # type: ignore[arg-type]
        for rb in p.range_bearings:
            if rb.landmark_id is None:
                continue
            prev = last.get(rb.landmark_id)
            last[rb.landmark_id] = p.stamp_s
            gap = p.stamp_s - prev if prev is not None else np.inf
            x, y = marks[rb.landmark_id]
            rows.append((k, x, y, rb.range_m, rb.bearing_rad, float(rb.sigma_range_m or 0.0),
                         float(rb.sigma_bearing_rad or 0.0), gap))  # fmt: skip
    tw = np.array(twists, dtype=float).reshape(-1, 3)
    inc = unicycle_delta(tw[:, 0], tw[:, 1], tw[:, 2]).reshape(-1, 3)
    r = np.array(rows, dtype=float).reshape(-1, 8)
    return RobotSeries(
        agent_id=agent_id,
        stamps_s=np.array([p.stamp_s for p in packets]),
        increments=inc,
        twists=tw,
        tick=r[:, 0].astype(int),
        landmark_xy=r[:, 1:3],
        z=r[:, 3:5],
        sigma=r[:, 5:7],
        gap_s=r[:, 7],
    )


def increment_covariances(series: RobotSeries, noise: OdometryNoise) -> np.ndarray:
    """(n - 1, 3, 3) the graph's covariance of each tick's increment under `noise`: the
    twist form of `gpc_server.odometry.odometry_increment`, over all ticks at once."""
    v, w = series.twists[:, 0], series.twists[:, 1]
    jac = np.array([unicycle_jacobian(*t) for t in series.twists]).reshape(-1, 3, 2)
    sv = noise.v_frac * np.abs(v) + noise.v_floor_mps
    sw = noise.omega_frac * np.abs(w) + noise.omega_floor_radps
    cov = np.einsum("nij,nj,nkj->nik", jac, np.column_stack([sv**2, sw**2]), jac)
    return cov + _INCREMENT_FLOOR


def predict_measurement(pose: np.ndarray, landmark_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Range and bearing of a landmark from `pose`, and their 2x3 Jacobian with respect to the
    body-frame pose error (rho_x, rho_y, phi)."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    d = landmark_xy - pose[:2]
    px, py = c * d[0] + s * d[1], -s * d[0] + c * d[1]
    r2 = px * px + py * py
    r = np.sqrt(r2)
    dp = np.array([[-1.0, 0.0, py], [0.0, -1.0, -px]])  # d p_body / d xi
    dz = np.array([[px / r, py / r], [-py / r2, px / r2]])  # d (r, b) / d p_body
    return np.array([r, np.arctan2(py, px)]), dz @ dp


def initial_pose(
    series: RobotSeries,
    from_tick: int = 0,
    *,
    max_sigma_m: float = 0.3,
    max_sigma_rad: float = 0.1,
    max_window_s: float = 120.0,
) -> tuple[int, np.ndarray, np.ndarray]:
    """(tick k0, pose, covariance) to start the filter at, from sightings alone: k0 is the
    first sighting's tick at or after `from_tick`, the pose the least-squares one (8 starting
    headings, the lowest cost, Cauchy-robust) that explains the sightings of a window from k0
    moved back to k0 along the odometry; its covariance is Gauss-Newton's inflated 10x (that
    odometry is not exact).
    The window grows by 2 s until that covariance is within `max_sigma_m` / `max_sigma_rad`."""
    after = series.tick >= from_tick
    if not after.any():
        raise ValueError(f"{series.agent_id}: no sighting after tick {from_tick}")
    t = np.where(after, series.stamps_s[series.tick], np.inf)
    k0 = int(np.min(series.tick[after]))
    t_first = float(series.stamps_s[k0])
    rel = np.zeros((len(series.stamps_s) - k0, 3))
    for k in range(k0, len(series.stamps_s) - 1):
        rel[k - k0 + 1] = se2.compose(rel[k - k0], series.increments[k])
    for width in np.arange(2.0, max_window_s + 1.0, 2.0):
        use = np.flatnonzero(t <= t_first + width)
        if t_first + width > series.stamps_s[-1] + 2.0:
            break
        if len({tuple(x) for x in series.landmark_xy[use]}) < 2:
            continue
        x0, cov = _pose_fit(series, use, rel, k0)
        sig = np.sqrt(np.diag(cov))
        if np.hypot(sig[0], sig[1]) <= max_sigma_m and sig[2] <= max_sigma_rad:
            return k0, x0, cov
    raise ValueError(
        f"{series.agent_id}: the sightings of the first {max_window_s:.0f} s do not fix a start "
        "pose for the filter"
    )


def _pose_fit(
    series: RobotSeries, use: np.ndarray, rel: np.ndarray, k0: int
) -> tuple[np.ndarray, np.ndarray]:
    offsets = rel[series.tick[use] - k0]
    marks, z, sigma = series.landmark_xy[use], series.z[use], series.sigma[use]

    def residual(x0: np.ndarray) -> np.ndarray:
        pose = se2.compose(x0, offsets)
        c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
        d = marks - pose[:, :2]
        px, py = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
        e_r = z[:, 0] - np.hypot(px, py)
        e_b = se2.wrap_angle(z[:, 1] - np.arctan2(py, px))
        return np.concatenate([e_r / sigma[:, 0], e_b / sigma[:, 1]])

    centre = np.mean(marks, axis=0)
    fits = [
        least_squares(residual, np.array([centre[0], centre[1], th]), loss="cauchy")
        for th in np.linspace(-np.pi, np.pi, 8, endpoint=False)
    ]
    best = min(fits, key=lambda f: f.cost)
    cov = 10.0 * np.linalg.inv(best.jac.T @ best.jac + 1e-9 * np.eye(3))
    return best.x, cov


@dataclass(frozen=True)
class Innovations:
    """Every landmark sighting of one robot as the forward filter met it (m,)."""

    agent_id: str
    stamp_s: np.ndarray
    nis: np.ndarray  # nu^T S^-1 nu
    nu: np.ndarray  # (m, 2) range, bearing innovation
    s_diag: np.ndarray  # (m, 2) diagonal of S
    gap_s: np.ndarray  # since the previous sighting of the same target
    since_fused_s: np.ndarray  # since the filter last fused any sighting
    fused: np.ndarray  # bool: not gated out
    since_start_s: np.ndarray  # since the filter (re)started from sightings alone
    restarts: int  # how often it lost track (`lost_after` gated in a row) and restarted
    pose: np.ndarray  # (n, 3) the filter's pose at each tick (after that tick's updates)
    cov: np.ndarray  # (n, 3, 3)
    age_s: np.ndarray  # (n,) since the filter's last (re)start at each tick (NaN: not started)


def forward_filter(
    series: RobotSeries,
    q: np.ndarray,
    *,
    lost_after: int = 10,
) -> Innovations:
    """The EKF over one robot's ticks (increment covariances `q`, from `increment_covariances`)
    started by `initial_pose`, sightings fused in order, each gated at chi2_2(0.999). After
    `lost_after` sightings in a row are gated out (the filter has lost track: a barcode misread
    taken at the start, or a stretch of misreads) it restarts from the next sightings alone
    (`initial_pose` from that tick). Sightings before the first start get NaN."""
    n = len(series.stamps_s)
    ad = se2.adjoint(se2.inverse(series.increments))
    poses, covs = np.full((n, 3), np.nan), np.full((n, 3, 3), np.nan)
    age = np.full(n, np.nan)
    m = len(series.tick)
    nis, nu_all, s_all = np.full(m, np.nan), np.full((m, 2), np.nan), np.full((m, 2), np.nan)
    since, since_start = np.full(m, np.nan), np.full(m, np.nan)
    fused = np.zeros(m, dtype=bool)
    order = np.argsort(series.tick, kind="stable")
    restarts, k_start = -1, 0
    k = 0
    while k < n:
        try:
            k0, x, p = initial_pose(series, k_start)
        except ValueError:
            break
        restarts += 1
        last_fused, t_start, in_a_row = series.stamps_s[k0], series.stamps_s[k0], 0
        j = int(np.searchsorted(series.tick[order], k0))
        lost = False
        for k in range(k0, n):
            if k > k0:
                x = se2.compose(x, series.increments[k - 1])
                a = ad[k - 1]
                p = a @ p @ a.T + q[k - 1]
            while j < m and series.tick[order[j]] == k:
                i = order[j]
                j += 1
                z_hat, h = predict_measurement(x, series.landmark_xy[i])
                nu = series.z[i] - z_hat
                nu[1] = float(se2.wrap_angle(nu[1]))
                r = np.diag(np.square(series.sigma[i]))
                s = h @ p @ h.T + r
                d2 = float(nu @ np.linalg.solve(s, nu))
                nis[i], nu_all[i], s_all[i] = d2, nu, np.diag(s)
                since[i] = series.stamps_s[k] - last_fused
                since_start[i] = series.stamps_s[k] - t_start
                if d2 > CHI2_2_GATE:
                    in_a_row += 1
                    lost = in_a_row >= lost_after
                    continue
                in_a_row = 0
                fused[i] = True
                last_fused = series.stamps_s[k]
                gain = p @ h.T @ np.linalg.inv(s)
                x = se2.compose(x, se2.exp(gain @ nu))
                ikh = np.eye(3) - gain @ h
                p = ikh @ p @ ikh.T + gain @ r @ gain.T
            poses[k], covs[k], age[k] = x, p, series.stamps_s[k] - t_start
            if lost:
                break
        if not lost:
            break
        k_start = k + 1
    return Innovations(
        series.agent_id, series.stamps_s[series.tick], nis, nu_all, s_all, series.gap_s, since,
        fused, since_start, max(restarts, 0), poses, covs, age,
    )  # fmt: skip


def scale_noise(noise: OdometryNoise, factor: float) -> OdometryNoise:
    """Every sigma of `noise` times `factor` (what `mrclam:N,odo_sigma=factor` does)."""
    return noise.model_copy(
        update={
            "v_frac": factor * noise.v_frac,
            "omega_frac": factor * noise.omega_frac,
            "v_floor_mps": factor * noise.v_floor_mps,
            "omega_floor_radps": factor * noise.omega_floor_radps,
        }
    )


@dataclass(frozen=True)
class RobotSightings:
    """Robot-to-robot range-bearings of a run (m,): observer sees target at tick."""

    observer: np.ndarray  # 1..5
    target: np.ndarray
    tick: np.ndarray
    z: np.ndarray  # (m, 2)
    sigma: np.ndarray  # (m, 2) the camera's single-sighting sigmas (no AR(1) inflation)


def robot_sightings(
    run: RunLog, floor_m: float, frac: float, sigma_bearing_rad: float
) -> RobotSightings:
    """The robot-to-robot range-bearings of an MRCLAM run log, with sigma floor + frac * r and
    `sigma_bearing_rad` (a single sighting's spread, as its NIS needs)."""
    index = {a.agent_id: i for i, a in enumerate(run.header.agents, start=1)}
    rows = []
    for p in run.packets:
        for rb in p.range_bearings:
            if rb.to_agent is not None:
                rows.append((index[p.agent_id], index[rb.to_agent], p.seq, rb.range_m,
                             rb.bearing_rad))  # fmt: skip
    r = np.array(rows, dtype=float).reshape(-1, 5)
    sigma = np.column_stack([floor_m + frac * r[:, 3], np.full(len(r), sigma_bearing_rad)])
    return RobotSightings(r[:, 0].astype(int), r[:, 1].astype(int), r[:, 2].astype(int),
                          r[:, 3:5], sigma)  # fmt: skip


def cross_nis(
    sightings: RobotSightings, filters: dict[int, Innovations], *, min_age_s: float = 30.0
) -> np.ndarray:
    """NIS of each robot-to-robot sighting against two *independent* estimates (each robot's
    own odometry + landmark filter): S = H_a P_a H_a^T + H_b P_b H_b^T + R. Neither estimate
    used the sighting, and the two share no odometry and no camera, so a consistent pair of
    covariances gives chi2_2. NaN where either filter is younger than `min_age_s` at the tick."""
    out = np.full(len(sightings.tick), np.nan)
    for j, (a, b, k) in enumerate(
        zip(sightings.observer, sightings.target, sightings.tick, strict=True)
    ):
        fa, fb = filters.get(int(a)), filters.get(int(b))
        if fa is None or fb is None or not (fa.age_s[k] >= min_age_s and fb.age_s[k] >= min_age_s):
            continue
        xa, xb = fa.pose[k], fb.pose[k]
        z_hat, h_a = predict_measurement(xa, xb[:2])
        # d z / d xi_b: the target's position moves by R_b rho_b, in a's body frame R_a^T R_b rho_b
        c, s = np.cos(xb[2] - xa[2]), np.sin(xb[2] - xa[2])
        h_b = -h_a[:, :2] @ np.array([[c, -s, 0.0], [s, c, 0.0]])
        nu = sightings.z[j] - z_hat
        nu[1] = float(se2.wrap_angle(nu[1]))
        s_mat = h_a @ fa.cov[k] @ h_a.T + h_b @ fb.cov[k] @ h_b.T + np.diag(sightings.sigma[j] ** 2)
        out[j] = float(nu @ np.linalg.solve(s_mat, nu))
    return out


# --- the odometry sigma factor from the robot-to-robot cross NIS ---


@dataclass(frozen=True)
class CrossCheck:
    """One data set ready for `cross_nis`: each robot's series and the robot sightings."""

    name: str
    series: tuple[RobotSeries, ...]
    sightings: RobotSightings


def cross_check(name: str, run: RunLog, camera: CameraModel) -> CrossCheck:
    """`run` (an MRCLAM run log with landmark and robot sightings) prepared for the cross NIS,
    the robot sightings' single-sighting sigmas from `camera`."""
    series = tuple(robot_series(run, a.agent_id) for a in run.header.agents)
    rs = robot_sightings(
        run, camera.sigma_range_floor_m, camera.sigma_range_frac, camera.sigma_bearing_rad
    )
    return CrossCheck(name, series, rs)


def cross_nis_at(check: CrossCheck, noise: OdometryNoise) -> np.ndarray:
    """The cross NIS of every robot sighting of `check` (NaN: a filter too young) with each
    robot's landmark filter run under `noise`."""
    filters = {
        i: forward_filter(s, increment_covariances(s, noise))
        for i, s in enumerate(check.series, start=1)
    }
    return cross_nis(check.sightings, filters)


def median_ratio(nis: np.ndarray) -> float:
    """Median of the finite NIS over chi2_2's median: 1 for a consistent model."""
    return float(np.median(nis[np.isfinite(nis)]) / CHI2_2_MEDIAN)


@dataclass(frozen=True)
class OdometryFactorFit:
    """The factor on the odometry sigmas that makes the pooled cross NIS median chi2_2's."""

    factor: float
    grid: tuple[float, ...]
    ratio: tuple[float, ...]  # pooled median NIS / 1.386 at each grid factor
    per_dataset: dict[str, tuple[float, ...]]  # the same per data set
    sightings: int  # pooled robot sightings scored
    ratio_at_factor: float  # the check: the pooled ratio re-run at the fitted factor

    def to_json(self) -> dict[str, object]:
        return {
            "factor": self.factor,
            "grid": list(self.grid),
            "median_nis_ratio": list(self.ratio),
            "median_nis_ratio_per_dataset": {k: list(v) for k, v in self.per_dataset.items()},
            "sightings": self.sightings,
            "median_nis_ratio_at_factor": self.ratio_at_factor,
        }


def fit_odometry_factor(
    checks: list[CrossCheck],
    base: OdometryNoise,
    grid: tuple[float, ...] = (1.0, 1.5, 2.0, 3.0),
) -> OdometryFactorFit:
    """The factor k on `base` at which the cross NIS of the pooled robot sightings has chi2_2's
    median: the ratio falls with k; k is interpolated (log ratio linear in log k) between the
    two grid points that bracket 1 (the end segment extrapolated when none does), then re-run."""
    per: dict[str, list[float]] = {c.name: [] for c in checks}
    pooled, n = [], 0
    for k in grid:
        nis = [cross_nis_at(c, scale_noise(base, k)) for c in checks]
        for c, x in zip(checks, nis, strict=True):
            per[c.name].append(median_ratio(x))
        allnis = np.concatenate(nis)
        pooled.append(median_ratio(allnis))
        n = int(np.isfinite(allnis).sum())
    lr, lk = np.log(pooled), np.log(grid)
    below = np.flatnonzero(lr <= 0.0)
    i = int(np.clip((below[0] if below.size else len(grid) - 1), 1, len(grid) - 1))
    slope = (lr[i] - lr[i - 1]) / (lk[i] - lk[i - 1])
    factor = float(np.exp(lk[i - 1] - lr[i - 1] / slope)) if slope < 0 else float(grid[i])
    check = median_ratio(
        np.concatenate([cross_nis_at(c, scale_noise(base, factor)) for c in checks])
    )
    return OdometryFactorFit(
        factor=factor,
        grid=tuple(grid),
        ratio=tuple(pooled),
        per_dataset={k: tuple(v) for k, v in per.items()},
        sightings=n,
        ratio_at_factor=check,
    )
