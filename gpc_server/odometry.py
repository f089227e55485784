"""Odometry increments and their covariance: the motion model f_i(x, u) of eq. (1) and Q_i.

Both the simulator (ground truth) and every estimator (dead reckoning, the graph's between
factors of eq. (16)) integrate controls through `unicycle_delta`, so they agree exactly.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from api.schemas import Odometry, OdometryNoise

# Floors added to the increment covariance: the unicycle model has no lateral noise, so Q from
# (v, omega) alone has rank 2. 1 mm and 0.1 mrad per step keep it invertible for the graph.
_FLOOR_SIGMA_XY_M = 1e-3
_FLOOR_SIGMA_THETA_RAD = 1e-4
_SMALL_DTHETA_RAD = 1e-6


def unicycle_delta(v_mps: ArrayLike, omega_radps: ArrayLike, dt_s: ArrayLike) -> np.ndarray:
    """Eq. (1): the body-frame increment (dx, dy, dtheta) of (v, omega) held for dt_s, exactly."""
    v, w = np.asarray(v_mps, dtype=float), np.asarray(omega_radps, dtype=float)
    dt_s = np.asarray(dt_s, dtype=float)
    th = w * dt_s
    small = np.abs(th) < _SMALL_DTHETA_RAD
    safe_w = np.where(small, 1.0, w)
    dx = np.where(small, v * dt_s, v / safe_w * np.sin(th))
    # 1 - cos(th) as 2 sin^2(th / 2): the difference loses all digits for tiny turns
    dy = np.where(small, 0.5 * v * dt_s * th, v / safe_w * 2.0 * np.sin(th / 2.0) ** 2)
    return np.stack([dx, dy, th], axis=-1)


def unicycle_jacobian(v_mps: float, omega_radps: float, dt_s: float) -> np.ndarray:
    """d(dx, dy, dtheta) / d(v, omega), a 3x2 matrix (Taylor limit for tiny turns)."""
    v, w, dt = v_mps, omega_radps, dt_s
    th = w * dt
    if abs(th) < _SMALL_DTHETA_RAD:
        return np.array([[dt, -v * w * dt**3 / 3.0], [0.5 * w * dt**2, 0.5 * v * dt**2], [0.0, dt]])
    s, one_minus_c = np.sin(th), 2.0 * np.sin(th / 2.0) ** 2
    c = 1.0 - one_minus_c
    return np.array(
        [
            [s / w, v * (dt * c / w - s / w**2)],
            [one_minus_c / w, v * (dt * s / w - one_minus_c / w**2)],
            [0.0, dt],
        ]
    )


def odometry_increment(odo: Odometry, noise: OdometryNoise) -> tuple[np.ndarray, np.ndarray]:
    """The increment (dx, dy, dtheta) of one packet's odometry and its 3x3 covariance Q.

    Twist form: Q = J diag(sigma_v^2, sigma_omega^2) J^T with the sigmas of `OdometryNoise`
    evaluated at the measured (v, omega). Delta form: sigma = frac * |increment| + floor. Small
    floors keep Q invertible.
    """
    if odo.is_twist:
        v, w, dt = float(odo.v_mps), float(odo.omega_radps), float(odo.dt_s)  # type: ignore[arg-type]
        delta = unicycle_delta(v, w, dt)
        sv = noise.v_frac * abs(v) + noise.v_floor_mps
        sw = noise.omega_frac * abs(w) + noise.omega_floor_radps
        jac = unicycle_jacobian(v, w, dt)
        cov = jac @ np.diag([sv**2, sw**2]) @ jac.T
    else:
        delta = np.array([odo.dx_m, odo.dy_m, odo.dtheta_rad], dtype=float)
        dist = float(np.hypot(delta[0], delta[1]))
        s_xy = noise.v_frac * dist + noise.v_floor_mps * 0.1
        s_th = noise.omega_frac * abs(delta[2]) + noise.omega_floor_radps * 0.1
        cov = np.diag([s_xy**2, s_xy**2, s_th**2])
    cov = cov + np.diag([_FLOOR_SIGMA_XY_M**2, _FLOOR_SIGMA_XY_M**2, _FLOOR_SIGMA_THETA_RAD**2])
    return delta, cov
