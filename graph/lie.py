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


def position_cov(poses_xyt: np.ndarray, joint_cov: np.ndarray) -> np.ndarray:
    """Joint covariance (2n, 2n) of n poses' positions in their frame's axes, from the poses
    (n, 3) and their joint marginal (3n, 3n) in GTSAM's convention: each pose's block is in
    its body frame, T Exp(xi), so its position moves by R xi_xy, and the (i, j) block of the
    positions is R_i C_ij R_j^T."""
    n = len(poses_xyt)
    c, s = np.cos(poses_xyt[:, 2]), np.sin(poses_xyt[:, 2])
    big = np.zeros((2 * n, 3 * n))
    for i in range(n):
        big[2 * i : 2 * i + 2, 3 * i : 3 * i + 2] = [[c[i], -s[i]], [s[i], c[i]]]
    return big @ joint_cov @ big.T


def positions_in_frame_of(
    poses_xyt: np.ndarray, joint_cov: np.ndarray, ref: int
) -> tuple[np.ndarray, np.ndarray]:
    """n poses' positions (n, 2) in the body frame of pose `ref`, q_i = T_ref^-1 t_i, and their
    joint covariance (2n, 2n), from the poses (n, 3) and their joint marginal (3n, 3n) in
    GTSAM's convention (T Exp(xi)). Linearised: a pose's own xi moves q_i by R_ref^T R_i xi_xy;
    the reference's xi_xy moves every q_i by -xi_xy and its xi_theta by (q_y, -q_x). What the
    poses share (the whole group moved or turned together) drops out; q_ref is 0, exactly."""
    n = len(poses_xyt)
    T_ref = gtsam.Pose2(*poses_xyt[ref])
    R_ref_T = T_ref.rotation().matrix().T
    q = np.array([T_ref.transformTo(gtsam.Point2(x, y)) for x, y, _ in poses_xyt])
    jac = np.zeros((2 * n, 3 * n))
    for i, (_, _, theta) in enumerate(poses_xyt):
        c, s = np.cos(theta), np.sin(theta)
        rows = slice(2 * i, 2 * i + 2)
        jac[rows, 3 * i : 3 * i + 2] += R_ref_T @ np.array([[c, -s], [s, c]])
        jac[rows, 3 * ref : 3 * ref + 2] -= np.eye(2)
        jac[rows, 3 * ref + 2] += [q[i, 1], -q[i, 0]]
    return q, jac @ joint_cov @ jac.T
