"""Odometry between keyframes: closed-form SE(2) composition with first-order covariance.

eq. (1)/(16): between two keyframes an agent's body increments D_t (from f_i(x, u) with
covariance Q_t) are composed into the one relative pose of the keyframes' between factor,

    T_k_t = T_k_{t-1} * D_t,    P_t = Ad(D_t^-1) P_{t-1} Ad(D_t^-1)^T + Q_t,

first order, increments independent, covariances in the tangent space at the pose (right
perturbation, GTSAM's convention). This is `gtsam.Pose2.compose` with its Jacobians
H1 = Ad(D^-1) and H2 = I, written out in scalars (tests/graph/test_odometry_chain.py checks the
identity on seeded random inputs).

It runs once per odometry packet, so it works on Python floats: an `Increment` is the 9-tuple
(x, y, theta, c_xx, c_xy, c_xt, c_yy, c_yt, c_tt) of a pose and the upper triangle of its
covariance, immutable, so a history can keep it without a copy. That costs about 1 us per packet,
against about 9 us with gtsam.Pose2 objects and 3x3 numpy products.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

Increment = tuple[float, float, float, float, float, float, float, float, float]
IDENTITY: Increment = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
_PI, _TAU = math.pi, 2.0 * math.pi


def compose(T: Increment, d: Sequence[float], q: Sequence[Sequence[float]]) -> Increment:
    """T * D with covariance Ad(D^-1) P Ad(D^-1)^T + Q, for D = d = (dx, dy, dth) with Q = q.

    With A = Ad(D^-1) = [[R^T, u], [0, 1]], R = R(dth), u = (s dx - c dy, c dx + s dy) and
    P = [[M, p], [p^T, t]]: A P A^T = [[R^T M R + r u^T + u r^T + t u u^T, r + t u], [., t]],
    where r = R^T p. Q's off-diagonals are averaged (its symmetric part counts).
    """
    x, y, th, a, b, p0, d_, p1, t = T
    dx, dy, dth = d
    (qxx, qxy, qxt), (qyx, qyy, qyt), (qtx, qty, qtt) = q
    c, s = math.cos(th), math.sin(th)
    nth = th + dth
    if nth > _PI or nth <= -_PI:
        nth = math.atan2(math.sin(nth), math.cos(nth))
    cd, sd = math.cos(dth), math.sin(dth)
    ux, uy = sd * dx - cd * dy, cd * dx + sd * dy
    r0, r1 = cd * p0 + sd * p1, cd * p1 - sd * p0
    cc, ss, cs = cd * cd, sd * sd, cd * sd
    tux, tuy = t * ux, t * uy
    return (
        x + c * dx - s * dy,
        y + s * dx + c * dy,
        nth,
        cc * a + 2.0 * cs * b + ss * d_ + 2.0 * r0 * ux + tux * ux + qxx,
        cs * (d_ - a) + (cc - ss) * b + r0 * uy + r1 * ux + tux * uy + 0.5 * (qxy + qyx),
        r0 + tux + 0.5 * (qxt + qtx),
        ss * a - 2.0 * cs * b + cc * d_ + 2.0 * r1 * uy + tuy * uy + qyy,
        r1 + tuy + 0.5 * (qyt + qty),
        t + qtt,
    )


def compose_arrays(T: Increment, delta_xyt: np.ndarray, cov_xyt: np.ndarray) -> Increment:
    """`compose` with D and Q given as arrays (3,) and (3, 3) (or anything that reshapes so)."""
    d = (
        delta_xyt.tolist()
        if type(delta_xyt) is np.ndarray and delta_xyt.shape == (3,)
        else np.asarray(delta_xyt, dtype=float).reshape(3).tolist()
    )
    q = (
        cov_xyt.tolist()
        if type(cov_xyt) is np.ndarray and cov_xyt.shape == (3, 3)
        else np.asarray(cov_xyt, dtype=float).reshape(3, 3).tolist()
    )
    return compose(T, d, q)


def compose_increments(T: Increment, D: Increment) -> Increment:
    """T * D for two independent increments (D's covariance plays Q)."""
    _, _, _, a, b, p0, d, p1, t = D
    return compose(T, D[:3], ((a, b, p0), (b, d, p1), (p0, p1, t)))


def from_arrays(xyt: np.ndarray, cov_xyt: np.ndarray) -> Increment:
    """An Increment from a pose (3,) and its covariance (3, 3) (off-diagonals averaged)."""
    return compose_arrays(IDENTITY, xyt, cov_xyt)


def xyt_of(T: Increment) -> np.ndarray:
    return np.array(T[:3])


def cov_of(T: Increment) -> np.ndarray:
    _, _, _, a, b, p0, d, p1, t = T
    return np.array((a, b, p0, b, d, p1, p0, p1, t)).reshape(3, 3)  # flat: faster than nested
