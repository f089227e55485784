"""Radio scans as translation-only relative poses (`FrontEndSettings.radio_factors`, off by
default: see "measured" below).

A radio scan has no bearing, so eq. (14) for radio (`Calibrator.locate_radio`) places the
receiver in the *beacon* (world) frame: a fix p with a 2x2 covariance, and no heading. Two agents
a, b with fixes at the same stamp give the displacement d = p_b - p_a in the world frame. The
graph's relative-pose interface wants T_a_b in a's body frame, so d is rotated by a's current
heading estimate theta_a (known only once a is in the world frame, i.e. merged):

    T_a_b = (R(-theta_a) d, wrap(theta_b - theta_a)),
    cov   = [[R(-theta_a) (P_a + P_b) R(-theta_a)^T, 0], [0, yaw_sigma^2]]

with `yaw_sigma_rad` = pi: the factor's yaw says nothing, it is a BetweenFactorPose2 that
carries translation only (the graph's Gaussian on the yaw residual is flat to within its
wrap-around). Its translation direction leans on theta_a, linearised at the estimate; that is
the price of expressing world-frame information in the body frame.

Measured (`docs/frontend.md`): with the shipped weights the radio fixes are metres off (median
displacement error 8.5 m, `gpc bench frontend`), far weaker than the UWB ranges between the same
agents, so the factors are not emitted by default.
"""

from __future__ import annotations

import math

import numpy as np

from gpc_server import se2
from graph.types import RelativePoseMeasurement

RADIO_YAW_SIGMA_RAD = math.pi


def radio_relative_pose(
    agent_a: str,
    agent_b: str,
    stamp_s: float,
    fix_a: tuple[np.ndarray, np.ndarray],
    fix_b: tuple[np.ndarray, np.ndarray],
    xyt_a: np.ndarray,
    xyt_b: np.ndarray,
    *,
    confidence: float,
    yaw_sigma_rad: float = RADIO_YAW_SIGMA_RAD,
) -> RelativePoseMeasurement:
    """T_a_b from two world-frame receiver fixes (position (2,), covariance (2, 2)) at one stamp
    and the agents' current world-frame estimates (module docstring)."""
    (p_a, cov_a), (p_b, cov_b) = fix_a, fix_b
    c, s = math.cos(xyt_a[2]), math.sin(xyt_a[2])
    R_a_w = np.array([[c, s], [-s, c]])  # world -> a's body frame
    cov = np.zeros((3, 3))
    cov[:2, :2] = R_a_w @ (np.asarray(cov_a) + np.asarray(cov_b)) @ R_a_w.T
    cov[2, 2] = yaw_sigma_rad**2
    T = np.array([*(R_a_w @ (np.asarray(p_b) - np.asarray(p_a))), 0.0])
    T[2] = float(se2.wrap_angle(xyt_b[2] - xyt_a[2]))
    return RelativePoseMeasurement(
        agent_a=agent_a,
        agent_b=agent_b,
        stamp_a_s=stamp_s,
        stamp_b_s=stamp_s,
        T_a_b_xyt=T,
        cov_xyt=cov,
        confidence=confidence,
        provenance="gpc:radio:translation-only",
    )
