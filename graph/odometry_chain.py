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
_cos, _sin = math.cos, math.sin


def compose(T: Increment, d: Sequence[float], q: Sequence[Sequence[float]]) -> Increment:
    """T * D with covariance Ad(D^-1) P Ad(D^-1)^T + Q, for D = d = (dx, dy, dth) with Q = q.

    With A = Ad(D^-1) = [[R^T, u], [0, 1]], R = R(dth), u = (s dx - c dy, c dx + s dy) and
    P = [[M, p], [p^T, t]]: A P A^T = [[R^T M R + r u^T + u r^T + t u u^T, r + t u], [., t]],
    where r = R^T p. Q's off-diagonals are averaged (its symmetric part counts).
    """
    (qxx, qxy, qxt), (qyx, qyy, qyt), (qtx, qty, qtt) = q
    dx, dy, dth = d
    return _compose(T, dx, dy, dth, qxx, qxy, qxt, qyx, qyy, qyt, qtx, qty, qtt)


def _compose(
    T: Increment,
    dx: float,
    dy: float,
    dth: float,
    qxx: float,
    qxy: float,
    qxt: float,
    qyx: float,
    qyy: float,
    qyt: float,
    qtx: float,
    qty: float,
    qtt: float,
) -> Increment:
    """`compose` on plain floats (D, then Q row by row): the per-packet arithmetic."""
    x, y, th, a, b, p0, d_, p1, t = T
    c, s = _cos(th), _sin(th)
    nth = th + dth
    if nth > _PI or nth <= -_PI:
        nth = math.atan2(_sin(nth), _cos(nth))
    cd, sd = _cos(dth), _sin(dth)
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
    """`compose` with D and Q given as arrays (3,) and (3, 3) (or anything that reshapes so).

    The per-packet path: numpy arrays go to floats by one flat `tolist()` each (a wrong size
    fails the unpacking, as it would fail a reshape); anything else through `np.asarray`.
    """
    if type(delta_xyt) is not np.ndarray or type(cov_xyt) is not np.ndarray:
        delta_xyt = np.asarray(delta_xyt, dtype=float)
        cov_xyt = np.asarray(cov_xyt, dtype=float)
    try:
        dx, dy, dth = delta_xyt.ravel().tolist()
        qxx, qxy, qxt, qyx, qyy, qyt, qtx, qty, qtt = cov_xyt.ravel().tolist()
    except ValueError:
        raise ValueError(
            f"odometry needs a delta of 3 and a covariance of 3x3 values, got shapes "
            f"{delta_xyt.shape} and {cov_xyt.shape}"
        ) from None
    return _compose(T, dx, dy, dth, qxx, qxy, qxt, qyx, qyy, qyt, qtx, qty, qtt)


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
