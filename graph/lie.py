"""SE(2) helpers on top of gtsam.Pose2: conversions and Jacobians (composition: odometry_chain).

Covariances live in the tangent space at the pose (right perturbation, GTSAM's convention).
"""

from __future__ import annotations

import gtsam
import numpy as np


def pose2(xyt: np.ndarray | tuple[float, float, float]) -> gtsam.Pose2:
    x, y, theta = (float(v) for v in np.asarray(xyt, dtype=float).reshape(3))
    return gtsam.Pose2(x, y, theta)


def as_xyt(pose: gtsam.Pose2) -> np.ndarray:
    return np.array([pose.x(), pose.y(), pose.theta()])


def between_jacobians(T_w_a: gtsam.Pose2, T_w_b: gtsam.Pose2) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians of T_a_b = T_w_a^-1 T_w_b with respect to right perturbations of a and b."""
    T_a_b = T_w_a.between(T_w_b)
    return -T_a_b.inverse().AdjointMap(), np.eye(3)


def symmetric(cov: np.ndarray) -> np.ndarray:
    return 0.5 * (cov + cov.T)


def inverse_cov_xyt(T_a_b: gtsam.Pose2, cov_xyt: np.ndarray) -> np.ndarray:
    """Covariance of T_b_a = T_a_b^-1 from that of T_a_b, both right-perturbation:
    (T Exp(xi))^-1 = T^-1 Exp(-Ad_T xi), so cov' = Ad_T cov Ad_T^T."""
    ad = T_a_b.AdjointMap()
    return symmetric(ad @ cov_xyt @ ad.T)


def right_cov_from_xyt_cov(T: gtsam.Pose2, cov_t_theta: np.ndarray) -> np.ndarray:
    """Right-perturbation covariance of T from that of its parameters (tx, ty, theta), as a
    least-squares fit over Pose2(tx, ty, theta) gives it: Pose2(p + d) = T Exp(xi) with
    xi = (R^T d_t, d_theta) to first order, so cov' = M cov M^T, M = diag(R^T, 1). The two differ
    where it matters: a translation sigma away from the origin (`gating.point_sigma_m`)."""
    m = np.eye(3)
    m[:2, :2] = T.rotation().matrix().T
    return symmetric(m @ cov_t_theta @ m.T)
