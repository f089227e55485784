"""Odometry between keyframes: closed-form SE(2) composition with first-order covariance.

eq. (1)/(16): between two keyframes an agent's body increments D_t (from f_i(x, u) with
covariance Q_t) are composed into the one relative pose of the keyframes' between factor,

    T_k_t = T_k_{t-1} * D_t,    P_t = Ad(D_t^-1) P_{t-1} Ad(D_t^-1)^T + Q_t,

first order, increments independent, covariances in the tangent space at the pose (right
perturbation, GTSAM's convention). This is `gtsam.Pose2.compose` with its Jacobians
H1 = Ad(D^-1) and H2 = I, written out in scalars (tests/graph/test_odometry_chain.py checks the
identity on seeded random inputs).

It runs once per odometry packet, so its arithmetic is compiled (numba, `compose_f64`): an
`Increment` is the 9-tuple (x, y, theta, c_xx, c_xy, c_xt, c_yy, c_yt, c_tt) of a pose and the
upper triangle of its covariance, immutable, so a history can keep it without a copy. Compiled,
a packet costs about 0.75 us here against about 1.7-2.4 us in CPython floats (and about 9 us with
gtsam.Pose2 objects and 3x3 numpy products); in `gpc bench graph` at 6 agents that moved `ratio`
from about 1.40 to 1.31 (docs/graph.md), because interpreted code suffers most from the caches
that each iSAM2 update evicts. The kernel is IEEE arithmetic and libm's cos/sin/atan2 without
fast-math, so it gives the floats that the same expressions give in CPython.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numba import njit

Increment = tuple[float, float, float, float, float, float, float, float, float]
IDENTITY: Increment = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


# One eager signature (compiled at import, cached on disk by numba): a C-contiguous float
# delta (3,) and covariance (3, 3). Anything else is converted by `compose_arrays` first.
@njit(
    "UniTuple(float64, 9)(UniTuple(float64, 9), float64[::1], float64[:, ::1])",
    cache=True,
    nogil=True,
)
def compose_f64(T, d, q):  # numba types it from the signature above
    """`compose` on a 9-tuple of floats, a float64 delta (3,) and Q (3, 3), both C-contiguous.

    The per-packet arithmetic, called as it is where the caller holds such arrays (a TypeError
    for any other types, ValueError for other shapes: then `compose_arrays` converts).
    """
    if d.shape[0] != 3 or q.shape[0] != 3 or q.shape[1] != 3:
        raise ValueError("odometry needs a delta of 3 and a covariance of 3x3 values")
    x, y, th, a, b, p0, d_, p1, t = T
    dx, dy, dth = d[0], d[1], d[2]
    c, s = math.cos(th), math.sin(th)
    nth = th + dth
    if nth > math.pi or nth <= -math.pi:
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
        cc * a + 2.0 * cs * b + ss * d_ + 2.0 * r0 * ux + tux * ux + q[0, 0],
        cs * (d_ - a) + (cc - ss) * b + r0 * uy + r1 * ux + tux * uy + 0.5 * (q[0, 1] + q[1, 0]),
        r0 + tux + 0.5 * (q[0, 2] + q[2, 0]),
        ss * a - 2.0 * cs * b + cc * d_ + 2.0 * r1 * uy + tuy * uy + q[1, 1],
        r1 + tuy + 0.5 * (q[1, 2] + q[2, 1]),
        t + q[2, 2],
    )


def compose(T: Increment, d: Sequence[float], q: Sequence[Sequence[float]]) -> Increment:
    """T * D with covariance Ad(D^-1) P Ad(D^-1)^T + Q, for D = d = (dx, dy, dth) with Q = q.

    With A = Ad(D^-1) = [[R^T, u], [0, 1]], R = R(dth), u = (s dx - c dy, c dx + s dy) and
    P = [[M, p], [p^T, t]]: A P A^T = [[R^T M R + r u^T + u r^T + t u u^T, r + t u], [., t]],
    where r = R^T p. Q's off-diagonals are averaged (its symmetric part counts).
    """
    return compose_arrays(T, np.asarray(d, dtype=float), np.asarray(q, dtype=float))


def compose_arrays(T: Increment, delta_xyt: np.ndarray, cov_xyt: np.ndarray) -> Increment:
    """`compose` with D and Q given as arrays (3,) and (3, 3) (or anything that reshapes so).

    The per-packet path: float64 C-contiguous arrays go to the kernel as they are; anything
    else (lists, other dtypes or layouts, a flat Q, ints in T) is converted once and retried.
    """
    try:
        return compose_f64(T, delta_xyt, cov_xyt)
    except (TypeError, ValueError):
        pass
    d = np.array(delta_xyt, dtype=float, order="C")  # a copy: also writable, as typed
    q = np.array(cov_xyt, dtype=float, order="C")
    if d.size != 3 or q.size != 9 or len(T) != 9:
        raise ValueError(
            f"odometry needs a delta of 3 and a covariance of 3x3 values, got shapes "
            f"{d.shape} and {q.shape}"
        ) from None
    return compose_f64(tuple(float(v) for v in T), d.reshape(3), q.reshape(3, 3))


def compose_increments(T: Increment, D: Increment) -> Increment:
    """T * D for two independent increments (D's covariance plays Q)."""
    _, _, _, a, b, p0, d, p1, t = D
    return compose(T, D[:3], ((a, b, p0), (b, d, p1), (p0, p1, t)))


def from_arrays(xyt: np.ndarray, cov_xyt: np.ndarray) -> Increment:
    """An Increment from a pose (3,) and its covariance (3, 3) (off-diagonals averaged)."""
    return compose_arrays(IDENTITY, xyt, cov_xyt)


def xyt_of(T: Increment) -> np.ndarray:
    return np.array(T[:3])


@njit("float64[:, ::1](UniTuple(float64, 9))", cache=True, nogil=True)
def cov_of(T):  # numba types it from the signature above
    """The 3x3 covariance of an Increment, a new array (compiled: once per keyframe, on the
    per-packet path; `np.array(...).reshape` cost about 4 us there, cold in the cache)."""
    out = np.empty((3, 3))
    out[0, 0] = T[3]
    out[0, 1] = out[1, 0] = T[4]
    out[0, 2] = out[2, 0] = T[5]
    out[1, 1] = T[6]
    out[1, 2] = out[2, 1] = T[7]
    out[2, 2] = T[8]
    return out
