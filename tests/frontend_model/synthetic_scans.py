"""Synthetic scans of random polygon rooms, for the front-end tests (numpy only).

Plain helpers live here, not in conftest.py: test files import them by this unique module
name (several test folders have a conftest.py, and "conftest" would be ambiguous).
"""

from __future__ import annotations

import numpy as np

from api.schemas import Lidar2DParams, Lidar3DParams


def random_room(rng: np.random.Generator, *, vertices: int = 9) -> np.ndarray:
    """A star-shaped, asymmetric polygon room around the origin, (V, 2) in metres."""
    ang = np.sort(rng.uniform(0, 2 * np.pi, vertices))
    rad = rng.uniform(3.0, 8.0, vertices)
    return np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1)


def raycast(room: np.ndarray, pose_xyt: np.ndarray, angles_rad: np.ndarray) -> np.ndarray:
    """Exact range to the polygon's walls along each beam of a sensor at pose (0.0 = no hit)."""
    x, y, th = pose_xyt
    d = np.stack([np.cos(angles_rad + th), np.sin(angles_rad + th)], axis=1)  # (K, 2)
    a, b = room, np.roll(room, -1, axis=0)  # segment ends, (V, 2)
    e = b - a
    w = a - np.array([x, y])  # (V, 2)
    den = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]  # (K, V)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[None, :, 0] * e[None, :, 1] - w[None, :, 1] * e[None, :, 0]) / den
        u = (w[None, :, 0] * d[:, None, 1] - w[None, :, 1] * d[:, None, 0]) / den
    ok = (np.abs(den) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1)
    return np.where(ok, t, np.inf).min(axis=1).clip(max=0.0 + np.inf)


def lidar2d_scan(room: np.ndarray, pose_xyt: np.ndarray, params: Lidar2DParams) -> np.ndarray:
    r = raycast(room, np.asarray(pose_xyt, float), params.beam_angles_rad())
    r[~np.isfinite(r) | (r > params.range_max_m)] = 0.0
    return r.astype(np.float32)


def lidar3d_scan(room: np.ndarray, pose_xyt: np.ndarray, params: Lidar3DParams) -> np.ndarray:
    """Vertical walls 3 m high on a floor: each column's horizontal range, per elevation."""
    azim = -np.pi + 2 * np.pi * np.arange(params.cols) / params.cols
    rho = raycast(room, np.asarray(pose_xyt, float), azim)  # (cols,)
    elev = np.linspace(params.elevation_min_rad, params.elevation_max_rad, params.rows)
    r = rho[None, :] / np.cos(elev)[:, None]  # (rows, cols)
    z = params.mount_height_m + rho[None, :] * np.tan(elev)[:, None]
    floor = elev[:, None] < 0
    r_floor = params.mount_height_m / np.sin(-np.where(floor, elev[:, None], -1.0))
    r = np.where((z < 0) & floor, r_floor, r)
    r[(z > 3.0) | ~np.isfinite(r) | (r > params.range_max_m)] = 0.0
    return r.reshape(-1).astype(np.float32)


def relative_pose(pose_a: np.ndarray, pose_b: np.ndarray) -> np.ndarray:
    """T_a_b = T_w_a^-1 T_w_b as (x, y, theta)."""
    dx, dy = pose_b[0] - pose_a[0], pose_b[1] - pose_a[1]
    c, s = np.cos(pose_a[2]), np.sin(pose_a[2])
    dth = (pose_b[2] - pose_a[2] + np.pi) % (2 * np.pi) - np.pi
    return np.array([c * dx + s * dy, -s * dx + c * dy, dth])


def scan_pairs(seed: int, n: int, params: Lidar2DParams, *, max_shift_m: float = 1.5):
    """n pairs (scan_a, scan_b, T_a_b) in seeded random rooms."""
    rng = np.random.default_rng(seed)
    a_scans, b_scans, rel = [], [], []
    for _ in range(n):
        room = random_room(rng)
        pa = np.array([*rng.uniform(-1, 1, 2), rng.uniform(-np.pi, np.pi)])
        pb = pa + np.array([*rng.uniform(-max_shift_m, max_shift_m, 2), rng.uniform(-np.pi, np.pi)])
        a_scans.append(lidar2d_scan(room, pa, params))
        b_scans.append(lidar2d_scan(room, pb, params))
        rel.append(relative_pose(pa, pb))
    return np.stack(a_scans), np.stack(b_scans), np.stack(rel)
