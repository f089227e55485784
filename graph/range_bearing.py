"""Range and bearing from a pose to a point: prediction, analytic Jacobians, frame alignment.

The measurement model h(T, q) of a planar range-bearing sensor (MRCLAM's camera, a lidar
reflector): p = R^T (q - t) is the target in the body frame of T = (t, R), range |p| and bearing
atan2(p_y, p_x), counter-clockwise from the body x axis.

Jacobians are with respect to right perturbations T Exp(u, w) (GTSAM's Pose2 convention):
dp/du = -I, dp/dw = (p_y, -p_x); for a target pose T_b Exp(u_b, w_b), dp/du_b = R^T R_b and
dp/dw_b = 0; d|p|/dp = p^T / |p|, d atan2/dp = (-p_y, p_x) / |p|^2.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from scipy.optimize import least_squares

from graph.lie import right_cov_from_xyt_cov

# below this range the bearing is undefined; the Jacobian is clamped there
_MIN_RANGE_M = 1e-6


def wrap(angle_rad: float | np.ndarray) -> np.ndarray:
    return np.arctan2(np.sin(angle_rad), np.cos(angle_rad))


def predict(T_w_a: gtsam.Pose2, target_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(range_m, bearing_rad) of a world point from pose a; d/d(right perturbation of a) (2x3);
    and d/d(target point in the world) (2x2)."""
    R = T_w_a.rotation().matrix()
    p = R.T @ (np.asarray(target_xy, dtype=float) - np.array([T_w_a.x(), T_w_a.y()]))
    r = max(float(np.hypot(p[0], p[1])), _MIN_RANGE_M)
    d_h_d_p = np.array([[p[0] / r, p[1] / r], [-p[1] / r**2, p[0] / r**2]])  # (2, 2)
    d_p_d_a = np.array([[-1.0, 0.0, p[1]], [0.0, -1.0, -p[0]]])  # (2, 3)
    z = np.array([float(np.hypot(p[0], p[1])), float(np.arctan2(p[1], p[0]))])
    return z, d_h_d_p @ d_p_d_a, d_h_d_p @ R.T


def residual(z_predicted: np.ndarray, range_m: float, bearing_rad: float) -> np.ndarray:
    """h(x) - z with the bearing difference wrapped to (-pi, pi]."""
    return np.array([z_predicted[0] - range_m, float(wrap(z_predicted[1] - bearing_rad))])


def predict_between(
    T_w_a: gtsam.Pose2, T_w_b: gtsam.Pose2
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(range, bearing) of agent b seen from agent a, and the 2x3 Jacobians for a and for b."""
    z, jac_a, d_h_d_q = predict(T_w_a, np.array([T_w_b.x(), T_w_b.y()]))
    jac_b = np.zeros((2, 3))
    jac_b[:, :2] = d_h_d_q @ T_w_b.rotation().matrix()  # d q / d u_b = R_b
    return z, jac_a, jac_b


@dataclass(frozen=True)
class RangeBearingAlignment:
    """T_A_B from range-bearings between two frames, its covariance and the fit quality."""

    T_A_B: gtsam.Pose2
    cov_xyt: np.ndarray  # of T_A_B, right perturbation (at B's origin)
    rms_whitened: float  # over the inliers
    inliers: np.ndarray  # (n,) bool, |whitened residual| <= 3 in both components


def _kabsch_2d(p_b: np.ndarray, p_a: np.ndarray) -> np.ndarray:
    """(tx, ty, theta) of the rigid motion with R p_b + t ~ p_a, least squares."""
    mean_a, mean_b = p_a.mean(axis=0), p_b.mean(axis=0)
    h = (p_b - mean_b).T @ (p_a - mean_a)  # (2, 2)
    theta = float(np.arctan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1]))
    c, s = np.cos(theta), np.sin(theta)
    t = mean_a - np.array([[c, -s], [s, c]]) @ mean_b
    return np.array([t[0], t[1], theta])


def align_frames(
    observer_xyt: np.ndarray,
    observer_in_a: np.ndarray,
    target_xy: np.ndarray,
    z: np.ndarray,
    sigmas: np.ndarray,
) -> RangeBearingAlignment:
    """Least-squares T_A_B from n range-bearings whose two ends live in frames A and B.

    observer_xyt (n, 3): observer poses in their own frame; observer_in_a (n,) bool: the observer
    is in A (target in B) or in B (target in A); target_xy (n, 2): targets in their own frame;
    z (n, 2) range and bearing; sigmas (n, 2). Initial guess: Kabsch on the point pairs that
    each measurement gives (the target seen from the observer, and the target itself); then a
    Cauchy-robust fit of the range-bearing residuals.
    """
    r, b = z[:, 0], z[:, 1]
    c, s = np.cos(observer_xyt[:, 2] + b), np.sin(observer_xyt[:, 2] + b)
    seen = observer_xyt[:, :2] + r[:, None] * np.column_stack([c, s])  # target, observer's frame
    p_a = np.where(observer_in_a[:, None], seen, target_xy)
    p_b = np.where(observer_in_a[:, None], target_xy, seen)
    x0 = _kabsch_2d(p_b, p_a)

    def whitened(params: np.ndarray) -> np.ndarray:
        T = gtsam.Pose2(*params)
        out = np.zeros((len(z), 2))
        for k in range(len(z)):
            obs = gtsam.Pose2(*observer_xyt[k])
            if observer_in_a[k]:
                q = T.transformFrom(gtsam.Point2(*target_xy[k]))
            else:
                obs, q = T.compose(obs), target_xy[k]
            out[k] = residual(predict(obs, np.asarray(q))[0], r[k], b[k]) / sigmas[k]
        return out.reshape(-1)

    fit = least_squares(whitened, x0, loss="cauchy", f_scale=2.0)
    res = fit.fun.reshape(-1, 2)
    inliers = np.all(np.abs(res) <= 3.0, axis=1)
    jac = fit.jac.reshape(-1, 2, 3)[inliers].reshape(-1, 3)
    T = gtsam.Pose2(*fit.x)
    # the fit's parameters are (tx, ty, theta); until session 13 their covariance was returned
    # as T_A_B's, which rotates the lever arm of a heading error by theta: a sigma taken 300 m
    # from B's origin came out 0.67 m instead of 0.01 m
    # (`test_a_range_bearing_merge_gates_the_moved_frame_whichever_agent_observes`)
    cov = (
        right_cov_from_xyt_cov(T, np.linalg.pinv(jac.T @ jac))
        if inliers.any()
        else np.full((3, 3), np.inf)
    )
    rms = float(np.sqrt(np.mean(res[inliers] ** 2))) if inliers.any() else np.inf
    return RangeBearingAlignment(T, cov, rms, inliers)
