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
