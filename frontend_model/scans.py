"""Scans as polar grids, and the exact scan-side half of the eq. (14) operator (numpy only).

Every lidar scan, 2D or 3D, becomes a polar grid `(rows, A)` of ranges in metres: bin `a` looks
at azimuth `-pi + a * 2 pi / A` (the 2D default of 360 beams from -pi lands one beam per bin), row
`r` at the r-th elevation (one row for 2D). A bin with no return holds 0.0. A bin keeps the
nearest return that falls in it, which is what a real scanner at that azimuth would see.

Moving a scan by an SE(2) hypothesis is exact on the points: turn the grid into points, apply
the pose, and bin again (`transform_polar`). A rotation by whole bins is a cyclic roll of the
grid (`rotate_polar_bins`), bit-exact, which is what lets the encoder turn rotations into shifts.
"""

from __future__ import annotations

import numpy as np

from api.errors import InputError
from api.schemas import Lidar2DParams, Lidar3DParams, RadioParams


def bin_angles_rad(bins: int) -> np.ndarray:
    """Azimuth of each polar bin, (A,)."""
    return -np.pi + 2.0 * np.pi * np.arange(bins) / bins


def _azimuth_bin(azimuth_rad: np.ndarray, bins: int) -> np.ndarray:
    return np.rint((azimuth_rad + np.pi) * bins / (2.0 * np.pi)).astype(np.int64) % bins


def _valid(ranges: np.ndarray, range_min_m: float, range_max_m: float) -> np.ndarray:
    return (ranges >= range_min_m) & (ranges <= range_max_m) & (ranges > 0)


def _bin_min(flat_index: np.ndarray, ranges: np.ndarray, size: int) -> np.ndarray:
    """Nearest return per cell; cells without one hold 0.0."""
    out = np.full(size, np.inf)
    np.minimum.at(out, flat_index, ranges)
    out[np.isinf(out)] = 0.0
    return out


def polar_from_lidar2d(ranges_m: np.ndarray, params: Lidar2DParams, bins: int) -> np.ndarray:
    """(K,) ranges of a planar scan -> (1, A) polar grid."""
    ranges = np.asarray(ranges_m, dtype=np.float64)
    if ranges.shape != (params.num_beams,):
        raise InputError(f"lidar2d scan has shape {ranges.shape}, expected ({params.num_beams},)")
    ok = _valid(ranges, params.range_min_m, params.range_max_m)
    idx = _azimuth_bin(params.beam_angles_rad()[ok], bins)
    return _bin_min(idx, ranges[ok], bins).reshape(1, bins).astype(np.float32)  # (1, A)


def lidar3d_elevations_rad(params: Lidar3DParams) -> np.ndarray:
    return np.linspace(params.elevation_min_rad, params.elevation_max_rad, params.rows)


def polar_from_lidar3d(ranges_m: np.ndarray, params: Lidar3DParams, bins: int) -> np.ndarray:
    """(rows * cols,) row-major range image -> (rows, A) polar grid (columns binned by azimuth)."""
    ranges = np.asarray(ranges_m, dtype=np.float64).reshape(-1)
    if ranges.size != params.num_beams:
        raise InputError(f"lidar3d scan has {ranges.size} values, expected {params.num_beams}")
    image = ranges.reshape(params.rows, params.cols)  # (rows, cols)
    ok = _valid(image, params.range_min_m, params.range_max_m)
    azim = -np.pi + 2.0 * np.pi * np.arange(params.cols) / params.cols
    rows, cols = np.nonzero(ok)
    flat = rows * bins + _azimuth_bin(azim[cols], bins)
    return (
        _bin_min(flat, image[ok], params.rows * bins).reshape(params.rows, bins).astype(np.float32)
    )  # (rows, A)


def points_from_polar(polar: np.ndarray, elevations_rad: np.ndarray) -> np.ndarray:
    """(rows, A) polar grid -> (P, 3) points of its returns in the sensor frame."""
    rows, cols = np.nonzero(polar > 0)
    r = polar[rows, cols].astype(np.float64)
    az = bin_angles_rad(polar.shape[1])[cols]
    el = elevations_rad[rows]
    return np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], 1)


def transform_polar(
    polar: np.ndarray, T_xyt: np.ndarray, elevations_rad: np.ndarray | None = None
) -> np.ndarray:
    """Re-project a polar grid through poses: (rows, A), (C, 3) -> (C, rows, A).

    A point p becomes `R(theta) p + (x, y)` (the scan as seen from a sensor at the inverse pose)
    and is binned again; in 3D it goes to the row of the nearest elevation, or is dropped when it
    falls between rows' fans further than half a row spacing.
    """
    elev = np.zeros(1) if elevations_rad is None else np.asarray(elevations_rad, dtype=float)
    pts = points_from_polar(polar, elev)  # (P, 3)
    return transform_points(pts, T_xyt, elev, polar.shape[1])


def transform_points(
    points: np.ndarray, T_xyt: np.ndarray, elevations_rad: np.ndarray, bins: int
) -> np.ndarray:
    """Sensor-frame points (P, 3) moved by poses (C, 3), binned -> (C, rows, A) polar grids.

    `transform_polar` on the points themselves: moving the raw beams, not the bin centres, keeps
    the re-projection exact however coarse the grid (`Observation.points`).
    """
    elev = np.asarray(elevations_rad, dtype=float)
    rows = len(elev)
    T = np.atleast_2d(np.asarray(T_xyt, dtype=np.float64))  # (C, 3)
    pts = np.asarray(points, dtype=np.float64)
    c, s = np.cos(T[:, 2:3]), np.sin(T[:, 2:3])  # (C, 1)
    x = c * pts[:, 0] - s * pts[:, 1] + T[:, 0:1]  # (C, P)
    y = s * pts[:, 0] + c * pts[:, 1] + T[:, 1:2]  # (C, P)
    rho = np.hypot(x, y)
    r = np.hypot(rho, pts[:, 2])
    if rows == 1:
        row = np.zeros_like(x, dtype=np.int64)
        keep = rho > 1e-6
    else:
        el = np.arctan2(pts[:, 2], rho)
        spacing = (elev[-1] - elev[0]) / (rows - 1)
        row = np.rint((el - elev[0]) / spacing).astype(np.int64)
        keep = (row >= 0) & (row < rows) & (np.abs(el - elev[0] - row * spacing) <= spacing / 2)
    cand = np.broadcast_to(np.arange(T.shape[0])[:, None], x.shape)
    flat = (cand * rows + row) * bins + _azimuth_bin(np.arctan2(y, x), bins)
    out = _bin_min(flat[keep], r[keep], T.shape[0] * rows * bins)
    return out.reshape(T.shape[0], rows, bins).astype(np.float32)  # (C, rows, A)


def lidar2d_points(ranges_m: np.ndarray, params: Lidar2DParams) -> np.ndarray:
    """(K,) ranges -> (P, 3) sensor-frame points of the valid beams (z = 0)."""
    ranges = np.asarray(ranges_m, dtype=np.float64)
    ok = _valid(ranges, params.range_min_m, params.range_max_m)
    ang = params.beam_angles_rad()[ok]
    r = ranges[ok]
    return np.stack([r * np.cos(ang), r * np.sin(ang), np.zeros_like(r)], 1)


def synth_rssi(xy_m: np.ndarray, params: RadioParams) -> np.ndarray:
    """Log-distance RSSI (C, K) in dBm of receivers at (C, 2) positions (no walls, no shadowing):
    the radio half of the eq. (14) operator, a scan re-synthesised at a moved receiver."""
    beacons = np.asarray(params.beacon_xy_m, dtype=np.float64)
    dist = np.linalg.norm(np.asarray(xy_m)[:, None] - beacons[None], axis=-1).clip(min=0.1)
    rssi = params.p0_dbm - 10 * params.path_loss_exponent * np.log10(dist)
    return np.maximum(rssi, params.floor_dbm).astype(np.float32)


def rotate_polar_bins(polar: np.ndarray, shift_bins: int) -> np.ndarray:
    """Rotate a scan by `shift_bins * 2 pi / A` exactly: a cyclic roll of the azimuth axis."""
    return np.roll(polar, shift_bins, axis=-1)


def radio_features(rssi_dbm: np.ndarray, params: RadioParams) -> tuple[np.ndarray, np.ndarray]:
    """(K,) RSSI -> ((K,) rssi, (K, 2) beacon positions in the beacon (world) frame)."""
    rssi = np.asarray(rssi_dbm, dtype=np.float32)
    if rssi.shape != (params.num_beams,):
        raise InputError(f"radio scan has shape {rssi.shape}, expected ({params.num_beams},)")
    return rssi, np.asarray(params.beacon_xy_m, dtype=np.float32)
