"""The ICP refine hook of `Calibrator.calibrate`: graph.scan_matching on the pair's points.

The calibrator hands over sensor-frame points (P, 3); 2D ICP uses their x, y. For a 3D lidar
only the returns within `PLANE_ELEVATION_RAD` of the horizontal plane are kept (walls, not floor),
the slice a planar scan would see.
"""

from __future__ import annotations

import numpy as np

from graph.config import ScanMatchConfig
from graph.scan_matching import match_scans

PLANE_ELEVATION_RAD = np.radians(2.5)
MIN_POINTS = 20


def planar(points: np.ndarray) -> np.ndarray:
    """(P, 3) -> (Q, 2) points near the sensor's horizontal plane."""
    rho = np.hypot(points[:, 0], points[:, 1])
    keep = np.abs(np.arctan2(points[:, 2], rho)) <= PLANE_ELEVATION_RAD
    return np.asarray(points[keep, :2], dtype=float)


def icp_refine(
    points_a: np.ndarray,
    points_b: np.ndarray,
    T_init: np.ndarray,
    config: ScanMatchConfig | None = None,
) -> tuple[np.ndarray, np.ndarray] | None:
    """T_a_b and its ICP covariance, seeded with T_init; None when ICP rejects the match."""
    return icp_refine_planar(planar(points_a), planar(points_b), T_init, config)


def icp_refine_planar(
    a: np.ndarray,
    b: np.ndarray,
    T_init: np.ndarray,
    config: ScanMatchConfig | None = None,
) -> tuple[np.ndarray, np.ndarray] | None:
    """`icp_refine` on points already cut to the plane, (P, 2) and (Q, 2) (cached keyframes)."""
    if len(a) < MIN_POINTS or len(b) < MIN_POINTS:
        return None
    match = match_scans(b, a, initial_xyt=np.asarray(T_init, float), config=config)
    if not match.accepted:
        return None
    return match.T_target_source_xyt, match.cov_xyt
