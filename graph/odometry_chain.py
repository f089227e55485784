"""Odometry between keyframes: closed-form SE(2) composition with first-order covariance.

eq. (1)/(16): between two keyframes an agent's body increments D_t (from f_i(x, u) with
covariance Q_t) are composed into the one relative pose of the keyframes' between factor,

    T_k_t = T_k_{t-1} * D_t,    P_t = Ad(D_t^-1) P_{t-1} Ad(D_t^-1)^T + Q_t,

first order, increments independent, covariances in the tangent space at the pose (right
perturbation, GTSAM's convention). This is `gtsam.Pose2.compose` with its Jacobians
H1 = Ad(D^-1) and H2 = I, written out in scalars (tests/graph/test_odometry_chain.py checks the
identity on seeded random inputs).

It runs once per odometry packet, so its arithmetic is compiled (numba): `_compose` is the
kernel, called inside graph/agent_state.py's per-packet and per-stamp kernels, and
`compose_f64` / `compose_arrays` the entry points from Python. An `Increment` is the 9-tuple
(x, y, theta, c_xx, c_xy, c_xt, c_yy, c_yt, c_tt) of a pose and the upper triangle of its
covariance, immutable. Compiled, a composition costs about 0.8 us here against about 1.7-2.4 us
in CPython floats (and about 9 us with gtsam.Pose2 objects and 3x3 numpy products); in session 5
it took the 6-agent `ratio` of `gpc bench graph` from 1.348 to 1.279 (docs/graph.md). The kernel
is IEEE arithmetic and libm's cos/sin/atan2 without fast-math, so it gives the floats that the
same expressions give in CPython, bit for bit (a test checks it against the kernel's own
interpreted source).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numba import njit

Increment = tuple[float, float, float, float, float, float, float, float, float]
IDENTITY: Increment = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


@njit(cache=True, nogil=True)
def _compose(T, d, q):  # numba types it from the arguments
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


# compiled lazily, once for each argument type it meets (C- or Fortran-ordered, read-only
# arrays), and cached on disk by numba
@njit(cache=True, nogil=True)
def compose_f64(T, d, q):  # any float64 arrays (3,) and (3, 3)
    """`compose` on a 9-tuple of floats, a float64 delta (3,) and Q (3, 3) (numpy arrays, any
    layout); `compose_arrays` is the entry point for anything else. A ValueError for other
    sizes."""
    return _compose(T, d, q)


_F64 = np.dtype(np.float64)


def compose(T: Increment, d: Sequence[float], q: Sequence[Sequence[float]]) -> Increment:
    """T * D with covariance Ad(D^-1) P Ad(D^-1)^T + Q, for D = d = (dx, dy, dth) with Q = q.

    With A = Ad(D^-1) = [[R^T, u], [0, 1]], R = R(dth), u = (s dx - c dy, c dx + s dy) and
    P = [[M, p], [p^T, t]]: A P A^T = [[R^T M R + r u^T + u r^T + t u u^T, r + t u], [., t]],
    where r = R^T p. Q's off-diagonals are averaged (its symmetric part counts).
    """
    return compose_arrays(T, np.asarray(d, dtype=float), np.asarray(q, dtype=float))


def compose_arrays(T: Increment, delta_xyt: np.ndarray, cov_xyt: np.ndarray) -> Increment:
    """`compose` with D and Q given as arrays (3,) and (3, 3) (or anything that reshapes so).

    float64 numpy arrays go to `compose_f64` as they are (any layout); anything else (lists,
    other dtypes, a flat Q) is converted first.
    """
    if (
        type(delta_xyt) is np.ndarray
        and type(cov_xyt) is np.ndarray
        and delta_xyt.dtype is _F64
        and cov_xyt.dtype is _F64
        and delta_xyt.ndim == 1
        and cov_xyt.ndim == 2
    ):
        return compose_f64(T, delta_xyt, cov_xyt)
    return compose_f64(T, *odometry_arrays(delta_xyt, cov_xyt))


def odometry_arrays(delta_xyt: Any, cov_xyt: Any) -> tuple[np.ndarray, np.ndarray]:
    """A delta (3,) and covariance (3, 3) as writable float64 C-ordered arrays (what every
    compiled kernel takes), from anything that reshapes so; a ValueError says what is wrong."""
    d = np.ascontiguousarray(delta_xyt, dtype=np.float64)
    q = np.ascontiguousarray(cov_xyt, dtype=np.float64)
    if d.size != 3 or q.size != 9:
        raise ValueError(
            f"odometry needs a delta of 3 and a covariance of 3x3 values, got shapes "
            f"{d.shape} and {q.shape}"
        )
    if not (d.flags.writeable and q.flags.writeable):
        d, q = d.copy(), q.copy()
    return d.reshape(3), q.reshape(3, 3)


def compose_increments(T: Increment, D: Increment) -> Increment:
    """T * D for two independent increments (D's covariance plays Q)."""
    return compose_f64(T, np.array(D[:3]), cov_of(D))


def from_arrays(xyt: np.ndarray, cov_xyt: np.ndarray) -> Increment:
    """An Increment from a pose (3,) and its covariance (3, 3) (off-diagonals averaged)."""
    return compose_arrays(IDENTITY, xyt, cov_xyt)


def xyt_of(T: Increment) -> np.ndarray:
    return np.array(T[:3])


@njit(cache=True, nogil=True)
def cov_of(T):  # numba types it from the argument
    """The 3x3 covariance of an Increment, a new array (compiled: `np.array(...).reshape` cost
    about 4 us, cold in the cache)."""
    out = np.empty((3, 3))
    fill_cov(T, out)
    return out


@njit(cache=True, nogil=True)
def fill_cov(T, out):  # numba types it from the arguments
    """Write the covariance of an Increment (or of any 9 numbers laid out so) into `out`."""
    out[0, 0] = T[3]
    out[0, 1] = out[1, 0] = T[4]
    out[0, 2] = out[2, 0] = T[5]
    out[1, 1] = T[6]
    out[1, 2] = out[2, 1] = T[7]
    out[2, 2] = T[8]


# compile (or load from numba's cache) the types the graph meets, at import rather than on the
# first packet: C-ordered arrays from the odometry models, Fortran-ordered ones from GTSAM
_ZERO_D, _ZERO_Q = np.zeros(3), np.zeros((3, 3))
cov_of(compose_f64(IDENTITY, _ZERO_D, _ZERO_Q))
compose_f64(IDENTITY, _ZERO_D, np.asfortranarray(_ZERO_Q))
