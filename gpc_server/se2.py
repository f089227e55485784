"""Vectorised SE(2) maths on numpy arrays of poses.

Conventions (the same as GTSAM's `Pose2`, so values pass between the two unchanged):

- A pose is an array of shape (..., 3) = (x, y, theta): `T_a_b` maps points from frame b to
  frame a, with translation (x, y) in metres and heading theta in radians. Every function
  broadcasts over the leading axes.
- Angles are wrapped to (-pi, pi].
- A tangent vector is (vx, vy, omega) in the *body* frame, ordered translation first as in
  `gtsam.Pose2.Logmap`; perturbations act on the right: `T = compose(T_hat, exp(xi))`.
- `adjoint(T)` is the 3x3 matrix `Ad_T` with `compose(T, exp(xi)) == compose(exp(Ad_T xi), T)`,
  equal to `gtsam.Pose2.AdjointMap`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

# Below this |theta| the series of V(theta) are used (exact to double precision there), which
# also keeps theta = 0 away from a division by zero. 1 - cos is computed as 2 sin^2(t/2).
_SMALL_ANGLE_RAD = 1e-4


def wrap_angle(theta_rad: ArrayLike) -> np.ndarray:
    """Wrap angles to (-pi, pi]."""
    wrapped = np.pi - np.mod(np.pi - np.asarray(theta_rad, dtype=float), 2.0 * np.pi)
    # np.mod can round up to exactly 2 pi for tiny negative inputs, giving -pi: move it to +pi.
    return np.where(wrapped <= -np.pi, wrapped + 2.0 * np.pi, wrapped)


def _split(pose: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    pose = np.asarray(pose, dtype=float)
    if pose.shape[-1:] != (3,):
        raise ValueError(f"SE(2) arrays must have shape (..., 3) = (x, y, theta), got {pose.shape}")
    return pose[..., 0], pose[..., 1], pose[..., 2]


def compose(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """Return `a o b` (GTSAM `a.compose(b)`, `aTc = aTb * bTc`)."""
    ax, ay, at = _split(a)
    bx, by, bt = _split(b)
    c, s = np.cos(at), np.sin(at)
    return np.stack([ax + c * bx - s * by, ay + s * bx + c * by, wrap_angle(at + bt)], axis=-1)


def inverse(a: ArrayLike) -> np.ndarray:
    """Return `a^-1` (`bTa` from `aTb`)."""
    ax, ay, at = _split(a)
    c, s = np.cos(at), np.sin(at)
    return np.stack([-c * ax - s * ay, s * ax - c * ay, wrap_angle(-at)], axis=-1)


def between(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """Return `a^-1 o b` (GTSAM `a.between(b)`), so `between(a, compose(a, d)) == d`."""
    return compose(inverse(a), b)


def _v_coefficients(theta_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (sin(t)/t, (1-cos(t))/t), the entries of V = [[A, -B], [B, A]] of exp."""
    small = np.abs(theta_rad) < _SMALL_ANGLE_RAD
    safe = np.where(small, 1.0, theta_rad)
    t2 = theta_rad * theta_rad
    a_coef = np.where(small, 1.0 - t2 / 6.0, np.sin(safe) / safe)
    b_coef = np.where(
        small, theta_rad / 2.0 - theta_rad * t2 / 24.0, 2.0 * np.sin(safe / 2.0) ** 2 / safe
    )
    return a_coef, b_coef


def exp(xi: ArrayLike) -> np.ndarray:
    """Map a body-frame tangent vector (vx, vy, omega) to a pose (GTSAM `Pose2.Expmap`).

    The heading of the result is `omega` wrapped to (-pi, pi]; translation is V(omega) (vx, vy).
    """
    vx, vy, w = _split(xi)
    a_coef, b_coef = _v_coefficients(w)
    return np.stack([a_coef * vx - b_coef * vy, b_coef * vx + a_coef * vy, wrap_angle(w)], axis=-1)


def log(pose: ArrayLike) -> np.ndarray:
    """Map a pose to its tangent vector (vx, vy, omega), omega in (-pi, pi] (`Pose2.Logmap`).

    `log(exp(xi)) == xi` for |omega| < pi; (vx, vy) = V(omega)^-1 (x, y).
    """
    x, y, t = _split(pose)
    w = wrap_angle(t)
    a_coef, b_coef = _v_coefficients(w)
    det = a_coef * a_coef + b_coef * b_coef  # det V > 0 for |omega| <= pi
    return np.stack([(a_coef * x + b_coef * y) / det, (-b_coef * x + a_coef * y) / det, w], axis=-1)


def adjoint(pose: ArrayLike) -> np.ndarray:
    """Return Ad_T of shape (..., 3, 3): `[[c, -s, y], [s, c, -x], [0, 0, 1]]` (`AdjointMap`).

    It moves a body-frame tangent vector (or covariance, `Ad P Ad^T`) from the frame of T to
    the frame T is expressed in.
    """
    x, y, t = _split(pose)
    c, s = np.cos(t), np.sin(t)
    zero, one = np.zeros_like(t), np.ones_like(t)
    rows = [np.stack([c, -s, y], -1), np.stack([s, c, -x], -1), np.stack([zero, zero, one], -1)]
    return np.stack(rows, axis=-2)
