"""Factor builders of the MAP estimator (paper section 4.3), one small named function each.

eq. (16) prior/motion term -> `odometry_factor`; eq. (17) likelihood: communication term ->
`range_factor`, measurement term h_i(x, M) -> `absolute_pose_factor` (scan-to-map),
`rssi_scan_factor` (radio beacons; `rssi_factor` one at a time) and
`landmark_range_bearing_factor` (a known landmark); between agents `range_bearing_factor`;
eq. (18)-(19) relative-pose constraints -> `relative_pose_factor`.

Paper note: eq. (18) writes the relative pose as a Dirac delta enforced with Lagrange multipliers
(19). A hard constraint would let one wrong front-end output break the whole estimate, so it is
implemented as a soft Gaussian factor with the front-end's covariance under a robust kernel: the
delta is the limit of that factor as the covariance goes to zero.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np
from scipy.special import log_ndtr

from graph import noise, range_bearing
from graph.factor_specs import plain_factor
from graph.lie import pose2

_TEN_OVER_LN10 = 10.0 / math.log(10.0)


def prior_factor(
    key: int, T_world_body_xyt: np.ndarray, *, sigma_xy_m: float, sigma_theta_rad: float
) -> gtsam.PriorFactorPose2:
    """Known start pose x_i^0 of eq. (4) (or the gauge of an unmerged agent's own frame)."""
    model = noise.pose_sigmas(sigma_xy_m=sigma_xy_m, sigma_theta_rad=sigma_theta_rad)
    return gtsam.PriorFactorPose2(key, pose2(T_world_body_xyt), model)


def odometry_factor(
    key_from: int, key_to: int, delta_xyt: np.ndarray, cov_xyt: np.ndarray
) -> gtsam.BetweenFactorPose2:
    """eq. (1)/(16) motion term N(x^t; f(x^{t-1}, u^t), Q): f is composition with the body delta."""
    return gtsam.BetweenFactorPose2(
        key_from, key_to, pose2(delta_xyt), noise.pose_covariance(cov_xyt)
    )


def keyframe_odometry_factor(
    key_from: int, key_to: int, delta: gtsam.Pose2, cov_xyt: np.ndarray
) -> gtsam.BetweenFactorPose2:
    """eq. (1)/(16) motion term between two keyframes: the odometry composed between them.

    `delta` and `cov_xyt` come from graph.odometry_chain through graph/agent_state.py (the
    caller makes the pose once: it also needs it for the initial guess); the covariance is
    symmetric by construction, so it goes to GTSAM as it is. This runs once per keyframe, on
    the per-packet path.
    """
    model = gtsam.noiseModel.Gaussian.Covariance(cov_xyt)
    return gtsam.BetweenFactorPose2(key_from, key_to, delta, model)


def range_factor(
    key_a: int, key_b: int, range_m: float, *, sigma_m: float
) -> gtsam.RangeFactorPose2:
    """eq. (3)/(17) communication term N(d_ij; ||x_j - x_i||, S_ij), S_ij = sigma_m^2."""
    return gtsam.RangeFactorPose2(key_a, key_b, float(range_m), noise.scalar_sigma(sigma=sigma_m))


def relative_pose_factor(
    key_a: int,
    key_b: int,
    T_a_b_xyt: np.ndarray,
    cov_xyt: np.ndarray,
    *,
    kernel: noise.RobustKernel = "none",
    width: float = 1.0,
) -> gtsam.BetweenFactorPose2:
    """eq. (18) relative pose x_ij^* as a soft, robust factor (see the module note)."""
    model = noise.robust(noise.pose_covariance(cov_xyt), kernel=kernel, width=width)
    return gtsam.BetweenFactorPose2(key_a, key_b, pose2(T_a_b_xyt), model)


def absolute_pose_factor(
    key: int, T_world_body_xyt: np.ndarray, cov_xyt: np.ndarray
) -> gtsam.PriorFactorPose2:
    """eq. (17) measurement term N(z; h(x, M), R) when scan-to-map alignment returns a pose."""
    return gtsam.PriorFactorPose2(key, pose2(T_world_body_xyt), noise.pose_covariance(cov_xyt))


def rssi_prediction(
    T_world_body: gtsam.Pose2,
    beacons_xy_m: np.ndarray,
    *,
    tx_power_dbm: float,
    path_loss_exponent: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Log-distance path loss h(x) = P0 - 10 n log10(d / 1 m) of K beacons (K, 2): (K,) and
    its K x 3 Jacobian.

    The Jacobian is with respect to a right perturbation (dx, dy, dtheta) of the pose: the body
    translation moves by R(theta) (dx, dy) in the world, and the antenna sits at the body origin,
    so theta does not enter. d is clamped at 0.1 m to keep h finite on top of a beacon.
    """
    offset = np.array([T_world_body.x(), T_world_body.y()]) - beacons_xy_m
    distance_m = np.maximum(np.hypot(offset[:, 0], offset[:, 1]), 0.1)
    predicted_dbm = tx_power_dbm - path_loss_exponent * _TEN_OVER_LN10 * np.log(distance_m)
    d_h_d_distance = -path_loss_exponent * _TEN_OVER_LN10 / distance_m
    jacobian = np.zeros((len(beacons_xy_m), 3))
    jacobian[:, :2] = (d_h_d_distance / distance_m)[:, None] * (
        offset @ T_world_body.rotation().matrix()
    )
    return predicted_dbm, jacobian


@plain_factor  # a CustomFactor: its spec makes it plain data (graph/factor_specs.py)
def rssi_factor(
    key: int,
    beacon_xy_m: np.ndarray,
    rssi_dbm: float,
    *,
    sigma_db: float,
    tx_power_dbm: float,
    path_loss_exponent: float,
    wall_loss_db: float = 0.0,
) -> gtsam.CustomFactor:
    """eq. (17) measurement term for a radio: RSSI of a beacon at a known position of the map M.

    h(x, M) = P0 - 10 n log10(d / 1 m) - `wall_loss_db`, the loss of the walls of M between the
    receiver and the beacon. The caller counts those walls once, at the pose estimate when it
    makes the factor, so the loss is a constant of the factor and its Jacobian that of the path
    loss alone (a wall count is piecewise constant in the pose; near a wall the count at a
    drifted estimate can be one off, which `fusion.rssi_model_sigma_db` covers). Without it
    every reading through a wall reads as a beacon farther away, always the same way: on
    `sim:world=outdoor,sensor=radio,agents=6,steps=1200,known_start=first,seed=1` the anchor
    ended 1.11 m off with the map against 0.49 m without it; with the walls counted, 0.30 m
    (docs/frontend.md, session 16).
    """
    beacon = np.asarray(beacon_xy_m, dtype=float).reshape(1, 2).copy()

    def error(
        this: gtsam.CustomFactor, values: gtsam.Values, jacobians: list[np.ndarray] | None
    ) -> np.ndarray:
        pose = values.atPose2(this.keys()[0])
        predicted, jacobian = rssi_prediction(
            pose, beacon, tx_power_dbm=tx_power_dbm, path_loss_exponent=path_loss_exponent
        )
        if jacobians is not None:
            jacobians[0] = jacobian
        return predicted - wall_loss_db - rssi_dbm

    return gtsam.CustomFactor(noise.scalar_sigma(sigma=sigma_db), [key], error)


def unheard_residuals(
    predicted_dbm: np.ndarray, *, floor_dbm: float, sigma_db: float
) -> tuple[np.ndarray, np.ndarray]:
    """Whitened residuals r = sqrt(-2 log Phi(z)), z = (floor - h) / sigma, of beacons a scan did
    not hear (their reading at or below the receiver's floor), and dr/dh.

    A receiver reports nothing (or the floor) for a beacon whose signal falls below its floor,
    so the reading is censored: its likelihood is P(h + noise <= floor) = Phi(z), and
    0.5 r^2 = -log Phi(z) is its exact negative log-likelihood (Tobit). Dropping such beacons
    instead keeps only the readings whose noise happened to lift them above the floor, which
    read as beacons nearer than they are: on the simulator's mixed world, readings predicted at
    -110 to -100 dBm that were heard read 4.2 dB high on average, -100 to -90 dBm 0.6 dB
    (docs/frontend.md, session 26). r is 0 for a beacon predicted far below the floor and grows
    like |z| as the prediction rises above it; the floor on -2 log Phi keeps r and dr/dh finite.
    """
    z = (floor_dbm - np.asarray(predicted_dbm, dtype=float)) / sigma_db
    log_cdf = log_ndtr(z)
    nll2 = -2.0 * log_cdf
    r = np.sqrt(np.maximum(nll2, 1e-12))
    # d(-log Phi(z))/dh = (phi(z) / Phi(z)) / sigma, and dr/dh = that / r; 0 where r is floored
    mills = np.exp(-0.5 * z**2 - 0.5 * math.log(2.0 * math.pi) - log_cdf)
    return r, np.where(nll2 > 1e-12, mills / (sigma_db * r), 0.0)


@plain_factor
def rssi_scan_factor(
    key: int,
    beacons_xy_m: np.ndarray,
    rssi_dbm: np.ndarray,
    *,
    sigma_db: float,
    tx_power_dbm: float,
    path_loss_exponent: float,
    wall_loss_db: np.ndarray,
    floor_dbm: float | None = None,
    unheard_xy_m: np.ndarray | None = None,
    unheard_wall_loss_db: np.ndarray | None = None,
) -> gtsam.CustomFactor:
    """One radio scan: `rssi_factor` for each of its K beacons (K, 2) in one factor of K rows,
    then, given `floor_dbm`, one row per beacon it did not hear (`unheard_xy_m` (U, 2), their
    walls `unheard_wall_loss_db`): the censored reading of `unheard_residuals`.

    The same residuals and Jacobians as K `rssi_factor`s (a test checks it on seeded scans), at
    a fraction of the cost: what a map of beacons cost was iSAM2's work per Python factor, not
    the arithmetic (docs/frontend.md, session 16, has the bench rows). The factor's noise model
    is isotropic in sigma_db, so an unheard row returns sigma_db r: whitened, it is r.
    """
    beacons = np.asarray(beacons_xy_m, dtype=float).reshape(-1, 2).copy()
    measured_dbm = np.asarray(rssi_dbm, dtype=float).copy() + np.asarray(wall_loss_db, dtype=float)
    if measured_dbm.shape != (len(beacons),):
        raise ValueError(f"{len(beacons)} beacons but {measured_dbm.shape} readings or wall losses")
    unheard = np.zeros((0, 2)) if unheard_xy_m is None else np.asarray(unheard_xy_m, dtype=float)
    unheard = unheard.reshape(-1, 2).copy()
    unheard_loss = (
        np.zeros(len(unheard))
        if unheard_wall_loss_db is None
        else np.asarray(unheard_wall_loss_db, dtype=float).copy()
    )
    if len(unheard) and floor_dbm is None:
        raise ValueError("unheard beacons need the receiver's floor_dbm")
    if unheard_loss.shape != (len(unheard),):
        raise ValueError(f"{len(unheard)} unheard beacons but {unheard_loss.shape} wall losses")
    floor = float("nan") if floor_dbm is None else float(floor_dbm)  # used only when given
    heard = len(beacons)
    everything = np.vstack([beacons, unheard])
    if len(everything) == 0:
        raise ValueError("a scan factor needs at least one beacon, heard or not")

    def error(
        this: gtsam.CustomFactor, values: gtsam.Values, jacobians: list[np.ndarray] | None
    ) -> np.ndarray:
        pose = values.atPose2(this.keys()[0])
        predicted_dbm, jacobian = rssi_prediction(
            pose, everything, tx_power_dbm=tx_power_dbm, path_loss_exponent=path_loss_exponent
        )
        out = predicted_dbm[:heard] - measured_dbm
        if len(unheard):
            r, dr_dh = unheard_residuals(
                predicted_dbm[heard:] - unheard_loss, floor_dbm=floor, sigma_db=sigma_db
            )
            out = np.concatenate([out, sigma_db * r])
            jacobian[heard:] *= (sigma_db * dr_dh)[:, None]
        if jacobians is not None:
            jacobians[0] = jacobian
        return out

    model = gtsam.noiseModel.Isotropic.Sigma(len(everything), sigma_db)
    return gtsam.CustomFactor(model, [key], error)


def landmark_range_prediction(
    T_world_body: gtsam.Pose2, landmark_xy_m: np.ndarray
) -> tuple[float, np.ndarray]:
    """Eq. (3) with one end known: |t - L| and its 1x3 Jacobian in the body-frame tangent.

    A right perturbation moves the position by R(theta) (vx, vy), so d|t - L| / dxi =
    [u^T R, 0] with u the unit vector from the landmark to the agent.
    """
    t = np.array([T_world_body.x(), T_world_body.y()])
    diff = t - np.asarray(landmark_xy_m, dtype=float)
    dist = max(float(np.linalg.norm(diff)), 1e-9)
    c, s = np.cos(T_world_body.theta()), np.sin(T_world_body.theta())
    rot = np.array([[c, -s], [s, c]])
    return dist, np.array([[*(diff / dist) @ rot, 0.0]])


@plain_factor  # a CustomFactor: its spec makes it plain data (graph/factor_specs.py)
def landmark_range_factor(
    key: int, landmark_xy_m: np.ndarray, range_m: float, *, sigma_m: float
) -> gtsam.CustomFactor:
    """Eq. (3)/(17) range to a fixed landmark of the map M (a UWB anchor): unary on the pose."""
    landmark = np.asarray(landmark_xy_m, dtype=float).reshape(2).copy()

    def error(
        this: gtsam.CustomFactor, values: gtsam.Values, jacobians: list[np.ndarray] | None
    ) -> np.ndarray:
        predicted, jacobian = landmark_range_prediction(values.atPose2(this.keys()[0]), landmark)
        if jacobians is not None:
            jacobians[0] = jacobian
        return np.array([predicted - range_m])

    return gtsam.CustomFactor(noise.scalar_sigma(sigma=sigma_m), [key], error)


@plain_factor  # a CustomFactor: its spec makes it plain data (graph/factor_specs.py)
def landmark_range_bearing_factor(
    key: int,
    landmark_xy_m: np.ndarray,
    range_m: float,
    bearing_rad: float,
    *,
    sigma_range_m: float,
    sigma_bearing_rad: float,
    kernel: noise.RobustKernel = "none",
    width: float = 1.0,
) -> gtsam.CustomFactor:
    """eq. (17) measurement term h_i(x, M): range and bearing to a landmark at a known position.

    The landmark is a constant of the map M, not a variable, so this is a unary factor on the
    pose with the analytic Jacobian of `graph.range_bearing.predict`.
    """
    landmark = np.asarray(landmark_xy_m, dtype=float).reshape(2).copy()

    def error(
        this: gtsam.CustomFactor, values: gtsam.Values, jacobians: list[np.ndarray] | None
    ) -> np.ndarray:
        z, jac, _ = range_bearing.predict(values.atPose2(this.keys()[0]), landmark)
        if jacobians is not None:
            jacobians[0] = jac
        return range_bearing.residual(z, range_m, bearing_rad)

    model = noise.robust(
        noise.range_bearing_sigmas(
            sigma_range_m=sigma_range_m, sigma_bearing_rad=sigma_bearing_rad
        ),
        kernel=kernel,
        width=width,
    )
    return gtsam.CustomFactor(model, [key], error)


@plain_factor  # gtsam's own type since session 20: the spec only rebuilds older snapshots
def range_bearing_factor(
    key_a: int,
    key_b: int,
    range_m: float,
    bearing_rad: float,
    *,
    sigma_range_m: float,
    sigma_bearing_rad: float,
    kernel: noise.RobustKernel = "none",
    width: float = 1.0,
) -> gtsam.BearingRangeFactorPose2:
    """Inter-agent range and bearing of agent b's position seen from agent a's body frame.

    Stronger than eq. (3)'s range: it fixes b's position relative to a (not b's heading).
    gtsam's `BearingRangeFactorPose2`: its error is (bearing, range), the bearing wrapped, and
    its Jacobians are `range_bearing.predict_between`'s rows swapped (a test holds them equal).
    """
    model = noise.robust(
        noise.bearing_range_sigmas(
            sigma_bearing_rad=sigma_bearing_rad, sigma_range_m=sigma_range_m
        ),
        kernel=kernel,
        width=width,
    )
    return gtsam.BearingRangeFactorPose2(key_a, key_b, gtsam.Rot2(bearing_rad), range_m, model)
