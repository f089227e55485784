"""Self-calibration of MRCLAM's camera from a run's own estimate, without ground truth.

MRCLAM's range-bearings come from one monocular camera per robot reading barcoded tubes. Against
Vicon (Dataset 6, diagnosis only), their range error is not white noise: it is a function of
where the target sits in the image, +3 to +5 % of the range at the image centre and -7 to -9 %
at the edge (bearing +-0.5 rad), for all five robots and for landmarks and robots alike (the
barcode's apparent size is distorted by the lens). The robots hold a target near one image
position for seconds, so consecutive sightings share that error (correlation 0.9 within 0.5 s),
which a graph that takes each sighting as independent counts many times over.

This module measures the camera model from sightings and an *estimate* of the trajectory (a
replay of odometry + landmarks), never from the truth, so it can calibrate on Datasets 1 and 2
(which have no truth here) and the result can be scored on Dataset 6:

- the range model r_measured = r_true * (1 + c0 + c2 * b^2), b the bearing in the camera;
- the range and bearing residual spread (robust std), as sigma_range = floor + frac * r;
- the residuals' correlation time tau (`ar1_tau_s`), for `mrclam.ar1_inflation`.

The estimate absorbs part of every systematic error (it is fitted to the same sightings), so a
fit against it under-states the model; `calibrate` is therefore applied to a replay that already
used the previous model, and the models compose (`CameraModel.then`), a fixed-point iteration.

The odometry noise (`odometry_windows`, `fit_odometry_noise`): the NEES of the odometry over
windows of 1-10 s against a reference trajectory with its own covariance accounted, and the
sigma factor that makes it 3. Against a replay's own landmark-based estimate this factor is
biased low: the estimate is fitted to the same odometry, so between sightings it follows it
(docs/real-data.md has what it gave on Datasets 1-2 and why it is not applied).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares
from scipy.stats import median_abs_deviation

from gpc_server import se2
from gpc_server.datasets.common import TwistTrack, interpolate_poses, load_table
from gpc_server.trajectory import Trajectory

# sightings this far off the estimate are outliers (misread barcodes), kept out of every fit
_OUTLIER_RANGE_M = 0.5
_OUTLIER_BEARING_RAD = 0.1
# lag bins (s) of the residual autocorrelation
_LAG_BINS_S = ((0.0, 0.5), (0.5, 1.0), (1.0, 2.0), (2.0, 5.0), (5.0, 10.0))


@dataclass(frozen=True)
class CameraModel:
    """Range model and noise of the MRCLAM camera (see the module docstring)."""

    range_c0: tuple[float, ...] = (0.0,) * 5  # per robot, robot1 first
    range_c2: float = 0.0
    sigma_range_floor_m: float = 0.02
    sigma_range_frac: float = 0.035
    sigma_bearing_rad: float = 0.015
    tau_range_s: float = 0.0
    tau_bearing_s: float = 0.0

    def true_range(self, robot: int, range_m: np.ndarray, bearing_rad: np.ndarray) -> np.ndarray:
        """The range of robot`robot` (1..5) with the image-position scale removed:
        r / (1 + c0 + c2 b^2)."""
        return range_m / (1.0 + self.range_c0[robot - 1] + self.range_c2 * np.square(bearing_rad))

    def then(self, c0: tuple[float, ...], c2: float) -> CameraModel:
        """This model followed by a further scale (1 + c0 + c2 b^2), to first order."""
        return replace(
            self,
            range_c0=tuple(a + b for a, b in zip(self.range_c0, c0, strict=True)),
            range_c2=self.range_c2 + c2,
        )


@dataclass(frozen=True)
class Sightings:
    """Landmark sightings of one data set with the estimate's prediction at each (n,)."""

    robot: np.ndarray  # 1..5
    landmark: np.ndarray  # subject number
    stamp_s: np.ndarray  # since the run's t0
    range_m: np.ndarray  # measured, corrected by the model in use
    bearing_rad: np.ndarray
    predicted_range_m: np.ndarray
    predicted_bearing_rad: np.ndarray

    @property
    def range_error_m(self) -> np.ndarray:
        return self.range_m - self.predicted_range_m

    @property
    def bearing_error_rad(self) -> np.ndarray:
        return np.arctan2(
            np.sin(self.bearing_rad - self.predicted_bearing_rad),
            np.cos(self.bearing_rad - self.predicted_bearing_rad),
        )

    def inliers(self) -> np.ndarray:
        return (np.abs(self.range_error_m) < _OUTLIER_RANGE_M) & (
            np.abs(self.bearing_error_rad) < _OUTLIER_BEARING_RAD
        )


def barcode_subjects(folder: Path) -> dict[int, int]:
    """Barcode -> subject number (robots 1-5, landmarks 6-20) of `folder`'s `Barcodes.dat`."""
    barcodes = load_table(folder / "Barcodes.dat", 2).astype(int)
    return {int(b): int(s) for s, b in barcodes}


def landmark_sightings(
    folder: Path, estimates: Mapping[str, Trajectory], t0_s: float, model: CameraModel
) -> Sightings:
    """Every landmark sighting of `folder` (MRCLAM_DatasetN) that falls inside an estimated
    trajectory (`robotN` -> poses at stamps since t0_s), with the pose interpolated to it."""
    subject_of = barcode_subjects(folder)
    marks = {int(r[0]): r[1:3] for r in load_table(folder / "Landmark_Groundtruth.dat", 5)}
    cols: list[list[np.ndarray]] = [[] for _ in range(7)]
    for i in range(1, 6):
        est = estimates.get(f"robot{i}")
        if est is None:
            continue
        meas = load_table(folder / f"Robot{i}_Measurement.dat.gz", 4)
        subject = np.array([subject_of.get(int(b), -1) for b in meas[:, 1]])
        keep = subject > 5
        meas, subject = meas[keep], subject[keep]
        stamps = meas[:, 0] - t0_s
        pose, valid = interpolate_poses(est.stamps_s, est.xyt, stamps, max_gap_s=0.15)
        target = np.array([marks[s] for s in subject]).reshape(-1, 2)
        d = target - pose[:, :2]
        predicted_b = np.arctan2(d[:, 1], d[:, 0]) - pose[:, 2]
        for col, values in zip(
            cols,
            (
                np.full(len(meas), i),
                subject,
                stamps,
                model.true_range(i, meas[:, 2], meas[:, 3]),
                meas[:, 3],
                np.hypot(d[:, 0], d[:, 1]),
                predicted_b,
            ),
            strict=True,
        ):
            col.append(values[valid])
    return Sightings(*(np.concatenate(c) for c in cols))


def fit_range_scale(s: Sightings) -> tuple[tuple[float, ...], float]:
    """(c0 per robot, c2) of r = r_pred (1 + c0 + c2 b^2), Cauchy-robust over the inliers."""
    ok = s.inliers()
    r, b, e = s.predicted_range_m[ok], s.bearing_rad[ok], s.range_error_m[ok]
    robot = s.robot[ok].astype(int) - 1

    def whitened(c: np.ndarray) -> np.ndarray:
        return (e - r * (c[robot] + c[5] * b**2)) / 0.1

    fit = least_squares(whitened, np.zeros(6), loss="cauchy", f_scale=2.0)
    return tuple(float(x) for x in fit.x[:5]), float(fit.x[5])


def robust_std(x: np.ndarray) -> float:
    """The median absolute deviation scaled to a normal's std (x 1.4826): the std of the
    Gaussian core, blind to the tails (`scipy.stats.median_abs_deviation`)."""
    return float(median_abs_deviation(x, scale="normal"))


def fit_sigmas(s: Sightings) -> tuple[float, float, float]:
    """(floor_m, frac, bearing_rad): robust std of the range error in 1 m range bins fitted by
    floor + frac * r (least squares), and the robust std of the bearing error."""
    ok = s.inliers()
    r, e = s.predicted_range_m[ok], s.range_error_m[ok]
    mids, stds = [], []
    for lo in np.arange(0.0, 7.0, 1.0):
        q = (r >= lo) & (r < lo + 1.0)
        if q.sum() >= 50:
            mids.append(float(np.median(r[q])))
            stds.append(robust_std(e[q]))
    frac, floor = np.polyfit(mids, stds, 1)
    return max(float(floor), 0.0), float(frac), robust_std(s.bearing_error_rad[ok])


def autocorrelation(s: Sightings, error: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mean lag s, correlation) of `error` between sightings of the same landmark by the same
    robot, per lag bin of `_LAG_BINS_S` (each sighting paired with the first one in the bin)."""
    ok = s.inliers()
    keys = s.robot * 100 + s.landmark
    series = [np.flatnonzero(ok & (keys == key)) for key in np.unique(keys[ok])]
    lags, rhos = [], []
    for lo, hi in _LAG_BINS_S:
        first, second, lag = [], [], []
        for q in series:
            t = s.stamp_s[q]
            j, k = np.searchsorted(t, t + lo, side="right"), np.searchsorted(t, t + hi)
            has = j < k
            first.append(error[q[has]])
            second.append(error[q[j[has]]])
            lag.append(t[j[has]] - t[has])
        a, b = np.concatenate(first), np.concatenate(second)
        lags.append(float(np.mean(np.concatenate(lag))))
        rhos.append(float(np.corrcoef(a, b)[0, 1]))
    return np.array(lags), np.array(rhos)


def ar1_tau_s(lags_s: np.ndarray, correlations: np.ndarray) -> float:
    """Correlation time of an AR(1) error, rho = exp(-lag / tau): least squares of log rho
    through the origin (bins with correlation <= 0.05 carry no information; 0: none left)."""
    use = correlations > 0.05
    if not use.any():
        return 0.0
    return float(-np.sum(lags_s[use] ** 2) / np.sum(lags_s[use] * np.log(correlations[use])))


def calibrate(s: Sightings, model: CameraModel) -> CameraModel:
    """The next fixed-point step: `model` with the range scale left in `s` added, and the
    sigmas and correlation times of the corrected residuals."""
    c0, c2 = fit_range_scale(s)
    step = model.then(c0, c2)
    scale = 1.0 + np.asarray(c0)[s.robot.astype(int) - 1] + c2 * np.square(s.bearing_rad)
    corrected = replace(s, range_m=s.range_m / scale)
    floor, frac, sigma_b = fit_sigmas(corrected)
    tau_r = ar1_tau_s(*autocorrelation(corrected, corrected.range_error_m))
    tau_b = ar1_tau_s(*autocorrelation(corrected, corrected.bearing_error_rad))
    return replace(
        step,
        sigma_range_floor_m=floor,
        sigma_range_frac=frac,
        sigma_bearing_rad=sigma_b,
        tau_range_s=tau_r,
        tau_bearing_s=tau_b,
    )


def turn_pairs(folder: Path, robot: int) -> tuple[np.ndarray, np.ndarray]:
    """(t1, t2, bearing change) of sighting pairs of the same target 0.05-0.6 s apart while the
    robot turns in place (|v| < 3 cm/s, |omega| > 0.1 rad/s), and the robot's odometry table."""
    subject_of = barcode_subjects(folder)
    odo = load_table(folder / f"Robot{robot}_Odometry.dat.gz", 3)
    meas = load_table(folder / f"Robot{robot}_Measurement.dat.gz", 4)
    subject = np.array([subject_of.get(int(b), -1) for b in meas[:, 1]])
    rows = []
    for target in np.unique(subject[subject > 0]):
        q = np.flatnonzero(subject == target)
        gap = meas[q[1:], 0] - meas[q[:-1], 0]
        ok = (gap > 0.05) & (gap < 0.6)
        first, second = meas[q[:-1][ok]], meas[q[1:][ok]]
        rows.append(np.c_[first[:, 0], second[:, 0], second[:, 3] - first[:, 3]])
    pairs = np.concatenate(rows)
    # steady turns: the logged twist stays so from 0.7 s before the pair to 0.7 s after it, so
    # that the selection does not pick the onsets of turns (where a lag would bias the fit)
    keep = np.abs(pairs[:, 2]) < 0.3
    for offset in np.linspace(-0.7, 0.7, 15):
        for t in (pairs[:, 0] + offset, pairs[:, 1] + offset):
            keep &= np.abs(np.interp(t, odo[:, 0], odo[:, 1])) < 0.03
            keep &= np.abs(np.interp(t, odo[:, 0], odo[:, 2])) > 0.1
    return pairs[keep], odo


@dataclass(frozen=True)
class OdometryTiming:
    """The logged (v, omega) describe the motion `lag_s` later than their stamps."""

    lag_s: float
    rms_rad: float  # of the bearing-change residual at the fitted lag
    rms_unfitted_rad: float  # at lag 0
    pairs: int


def fit_odometry_timing(
    pair_sets: list[tuple[np.ndarray, np.ndarray]], lags_s: np.ndarray | None = None
) -> OdometryTiming:
    """The lag (grid search) that makes the odometry's heading change between two sightings
    equal minus their bearing change, pooled over `turn_pairs` sets.

    No rate scale is fitted: a least-squares scale of the logged rate comes out near 0.65, but
    that is regression dilution (the logged rate is itself noisy), not a real scale: on Dataset
    6 any scale below 1 makes the 5 s heading drift against Vicon worse.
    """
    grid = np.arange(-0.6, 0.61, 0.02) if lags_s is None else lags_s

    tracks = [TwistTrack(odo[:, 0], odo[:, 1], odo[:, 2]) for _, odo in pair_sets]

    def mse(lag_s: float) -> tuple[float, int]:
        err = []
        for (pairs, _), track in zip(pair_sets, tracks, strict=True):
            # odometry stamped s applies at s + lag: the heading at t is the track's at t - lag
            heading = track.poses_at(pairs[:, :2].reshape(-1) - lag_s)[:, 2].reshape(-1, 2)
            d = heading[:, 1] - heading[:, 0]
            err.append(np.arctan2(np.sin(d + pairs[:, 2]), np.cos(d + pairs[:, 2])))
        e = np.concatenate(err)
        return float(np.mean(e**2)), len(e)

    scores = [mse(float(lag))[0] for lag in grid]
    k = int(np.argmin(scores))
    unfitted, n = mse(0.0)
    return OdometryTiming(float(grid[k]), float(np.sqrt(scores[k])), float(np.sqrt(unfitted)), n)


# --- odometry noise: a sigma factor from a landmark-based reference, without truth ---


@dataclass(frozen=True)
class OdometryWindows:
    """Odometry over windows of one robot against a reference trajectory (n windows)."""

    window_s: float
    error: np.ndarray  # (n, 3) Log(D_odo^-1 D_ref), body frame at the window's end
    q: np.ndarray  # (n, 3, 3) the odometry model's covariance of D_odo (factor 1)
    r: np.ndarray  # (n, 3, 3) the reference's covariance of D_ref, its poses taken independent


def odometry_windows(
    stamps_s: np.ndarray,
    increments: np.ndarray,
    covariances: np.ndarray,
    reference: Trajectory,
    window_s: float,
    *,
    step_s: float = 1.0,
    max_reference_sigma_m: float = 0.05,
) -> OdometryWindows:
    """Windows of `window_s` starting every `step_s` of one robot's odometry: increment k
    (`increments[k]`, covariance `covariances[k]`, from the odometry model) moves the robot from
    `stamps_s[k]` to `stamps_s[k + 1]`. Each window's odometry D_odo (covariance propagated,
    Q <- Ad(d^-1) Q Ad(d^-1)^T + Q_d) is compared with the reference's relative pose D_ref
    between the same stamps, whose covariance is taken as that of independent end poses
    (R = Ad(D_ref^-1) P_i Ad^T + P_j; a smoother's end poses are positively correlated, so
    this over-states R and under-states the factor). Windows whose reference position sigma
    exceeds `max_reference_sigma_m` at either end are skipped (a poor reference)."""
    if reference.cov_xyt is None:
        raise ValueError("the reference trajectory needs covariances")
    dt = float(np.median(np.diff(stamps_s)))
    w, step = int(round(window_s / dt)), max(int(round(step_s / dt)), 1)
    idx = np.searchsorted(reference.stamps_s, stamps_s)
    idx = np.clip(idx, 0, len(reference.stamps_s) - 1)
    found = np.abs(reference.stamps_s[idx] - stamps_s) < 1e-6
    pos_sigma = np.sqrt(reference.cov_xyt[idx, 0, 0] + reference.cov_xyt[idx, 1, 1])
    usable = found & (pos_sigma <= max_reference_sigma_m)
    starts = np.arange(0, len(stamps_s) - w, step)
    starts = starts[usable[starts] & usable[starts + w]]
    d_odo, q = np.zeros((len(starts), 3)), np.zeros((len(starts), 3, 3))
    for k in range(w):  # all windows at once, one tick at a time
        d = increments[starts + k]
        ad = se2.adjoint(se2.inverse(d))
        q = ad @ q @ np.swapaxes(ad, -1, -2) + covariances[starts + k]
        d_odo = se2.compose(d_odo, d)
    p_i, p_j = reference.cov_xyt[idx[starts]], reference.cov_xyt[idx[starts + w]]
    d_ref = se2.between(reference.xyt[idx[starts]], reference.xyt[idx[starts + w]])
    ad_ref = se2.adjoint(se2.inverse(d_ref))
    r = ad_ref @ p_i @ np.swapaxes(ad_ref, -1, -2) + p_j
    error = se2.log(se2.between(d_odo, d_ref)).reshape(-1, 3)
    return OdometryWindows(window_s, error, q.reshape(-1, 3, 3), r.reshape(-1, 3, 3))


def window_nees(windows: OdometryWindows, factor: float, *, with_reference: bool = True) -> float:
    """Mean e^T (factor^2 Q + R)^-1 e over the windows (3 for a consistent model); without the
    reference's covariance R when `with_reference` is False (the reference taken as exact)."""
    cov = factor**2 * windows.q + (windows.r if with_reference else 0.0)
    return float(np.mean(np.einsum("ni,ni->n", windows.error, _solve(cov, windows.error))))


def _solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.linalg.solve(a, b[..., None])[..., 0]


@dataclass(frozen=True)
class OdometryNoiseFit:
    """Sigma factor on the odometry model per window length, from `fit_odometry_noise`."""

    windows_s: tuple[float, ...]
    n_windows: tuple[int, ...]
    nees_at_1: tuple[float, ...]  # mean window NEES of the model as it is, R accounted
    factor: tuple[float, ...]  # the factor that makes the window NEES 3, R accounted
    factor_reference_exact: tuple[float, ...]  # the same with R left out (an upper bound)
    chosen_window_s: float
    chosen_factor: float


def _factor_for(windows: OdometryWindows, with_reference: bool) -> float:
    """The sigma factor k with window NEES 3 (it falls with k): bisection on log k in
    [0.05, 50]; 0.05 when the reference's covariance alone already explains the error."""
    lo, hi = np.log(0.05), np.log(50.0)
    if window_nees(windows, float(np.exp(lo)), with_reference=with_reference) <= 3.0:
        return float(np.exp(lo))
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if window_nees(windows, float(np.exp(mid)), with_reference=with_reference) > 3.0:
            lo = mid
        else:
            hi = mid
    return float(np.exp(0.5 * (lo + hi)))


def fit_odometry_noise(
    window_sets: Mapping[float, list[OdometryWindows]], chosen_window_s: float
) -> OdometryNoiseFit:
    """The odometry sigma factor per window length, pooled over robots and data sets
    (`window_sets[window_s]` = that length's `odometry_windows` of every robot), and the factor
    at `chosen_window_s`: white per-tick noise scaled by one factor cannot be consistent at
    every length when the real error is correlated, so the length has to be chosen (for
    MRCLAM, the span over which the landmarks fix a position independently: the range errors'
    correlation time, 7.9 s, hence 10 s)."""
    lengths = tuple(sorted(window_sets))
    pooled = {
        s: OdometryWindows(
            s,
            np.concatenate([w.error for w in window_sets[s]]),
            np.concatenate([w.q for w in window_sets[s]]),
            np.concatenate([w.r for w in window_sets[s]]),
        )
        for s in lengths
    }
    factors = tuple(_factor_for(pooled[s], True) for s in lengths)
    return OdometryNoiseFit(
        windows_s=lengths,
        n_windows=tuple(len(pooled[s].error) for s in lengths),
        nees_at_1=tuple(window_nees(pooled[s], 1.0) for s in lengths),
        factor=factors,
        factor_reference_exact=tuple(_factor_for(pooled[s], False) for s in lengths),
        chosen_window_s=chosen_window_s,
        chosen_factor=factors[lengths.index(chosen_window_s)],
    )


# --- the calibration file the loader reads (written by `gpc calibrate mrclam`) ---

CALIBRATION_FILE = Path(__file__).with_name("mrclam_calibration.json")


@dataclass(frozen=True)
class MrclamCalibration:
    """What `mrclam.load_mrclam` uses by default: the camera model, the odometry lag and the
    sigma factor on the odometry noise, with the command and data that produced them."""

    camera: CameraModel
    odometry_lag_s: float
    odometry_sigma_factor: float
    command: str
    details: dict[str, object]

    def to_json(self) -> dict[str, object]:
        cam = {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.camera.__dict__.items()}
        return {
            "command": self.command,
            "camera": cam,
            "odometry_lag_s": self.odometry_lag_s,
            "odometry_sigma_factor": self.odometry_sigma_factor,
            "details": self.details,
        }


def read_calibration(path: Path = CALIBRATION_FILE) -> MrclamCalibration:
    """The calibration written by `gpc calibrate mrclam` (default: the one shipped beside
    this module)."""
    import json

    raw = json.loads(Path(path).read_text())
    cam = dict(raw["camera"])
    cam["range_c0"] = tuple(float(x) for x in cam["range_c0"])
    return MrclamCalibration(
        camera=CameraModel(**cam),
        odometry_lag_s=float(raw["odometry_lag_s"]),
        odometry_sigma_factor=float(raw["odometry_sigma_factor"]),
        command=str(raw["command"]),
        details=dict(raw.get("details", {})),
    )


def write_calibration(cal: MrclamCalibration, path: Path = CALIBRATION_FILE) -> Path:
    import json

    Path(path).write_text(json.dumps(cal.to_json(), indent=2) + "\n")
    return Path(path)
