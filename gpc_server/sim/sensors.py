"""Sensor models, eq. (2) z = h(x, M) + v and eq. (3) d_ij = |x_ij| + n_ij, vectorised over agents.

No-return beams (nothing within range, or a dropout) are reported as 0.0, the wire convention of
`api.schemas.Scan`.
"""

from __future__ import annotations

import numpy as np

from api.schemas import Lidar2DParams, Lidar3DParams, OdometryNoise, RadioParams
from gpc_server.sim.raycast import RayCaster
from gpc_server.sim.worlds import World

LIDAR2D_HEIGHT_M = 0.3


def lidar2d(
    caster: RayCaster,
    xyt: np.ndarray,
    p: Lidar2DParams,
    rng: np.random.Generator,
    dropout_prob: float,
) -> np.ndarray:
    """Ranges (n, K) of a planar scanner at each pose, with Gaussian range noise and dropouts."""
    ang = xyt[:, 2:3] + p.beam_angles_rad()  # (n, K) world-frame beam angles
    origins = np.zeros((len(xyt), 1, 3))
    origins[:, 0, :2], origins[:, 0, 2] = xyt[:, :2], LIDAR2D_HEIGHT_M
    dirs = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], -1)
    return _noisy_ranges(
        caster.cast(origins, dirs), p.range_min_m, p.range_max_m, p.range_sigma_m, dropout_prob, rng
    )


def lidar3d(
    caster: RayCaster,
    xyt: np.ndarray,
    p: Lidar3DParams,
    rng: np.random.Generator,
    dropout_prob: float,
) -> np.ndarray:
    """Range images (n, rows * cols), row-major, of a spinning lidar at each pose."""
    d_body = p.directions_body()  # (B, 3)
    c, s = np.cos(xyt[:, 2])[:, None], np.sin(xyt[:, 2])[:, None]
    dirs = np.stack(
        [
            c * d_body[:, 0] - s * d_body[:, 1],
            s * d_body[:, 0] + c * d_body[:, 1],
            np.broadcast_to(d_body[:, 2], c.shape[:1] + d_body[:, 2].shape),
        ],
        -1,
    )  # (n, B, 3)
    origins = np.zeros((len(xyt), 1, 3))
    origins[:, 0, :2], origins[:, 0, 2] = xyt[:, :2], p.mount_height_m
    return _noisy_ranges(
        caster.cast(origins, dirs), p.range_min_m, p.range_max_m, p.range_sigma_m, dropout_prob, rng
    )


def _noisy_ranges(
    t_hit: np.ndarray,
    r_min: float,
    r_max: float,
    sigma: float,
    dropout: float,
    rng: np.random.Generator,
) -> np.ndarray:
    r = t_hit + rng.normal(0.0, sigma, t_hit.shape)
    valid = np.isfinite(t_hit) & (t_hit <= r_max) & (t_hit >= r_min)
    valid &= rng.random(t_hit.shape) >= dropout
    return np.where(valid, np.clip(r, r_min, r_max), 0.0).astype(np.float32)


def walls_crossed(world: World, a_xy: np.ndarray, b_xy: np.ndarray) -> np.ndarray:
    """Number of walls the straight segments a -> b (..., 2) cross."""
    w = world.walls_xy_m
    p, r = a_xy[..., None, :], (b_xy - a_xy)[..., None, :]  # (..., 1, 2)
    q, s = w[:, :2], w[:, 2:] - w[:, :2]  # (W, 2)
    denom = r[..., 0] * s[:, 1] - r[..., 1] * s[:, 0]
    qp = q - p
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (qp[..., 0] * s[:, 1] - qp[..., 1] * s[:, 0]) / denom
        u = (qp[..., 0] * r[..., 1] - qp[..., 1] * r[..., 0]) / denom
    hit = (np.abs(denom) > 1e-12) & (t > 0) & (t < 1) & (u >= 0) & (u <= 1)
    return hit.sum(axis=-1)


def radio(world: World, xyt: np.ndarray, p: RadioParams, rng: np.random.Generator) -> np.ndarray:
    """RSSI (n, K) in dBm: log-distance path loss, per-wall attenuation, log-normal shadowing."""
    beacons = np.asarray(p.beacon_xy_m, dtype=float)  # (K, 2)
    a = np.broadcast_to(xyt[:, None, :2], (len(xyt), len(beacons), 2))
    b = np.broadcast_to(beacons[None], a.shape)
    d = np.maximum(np.linalg.norm(b - a, axis=-1), 0.1)
    rssi = p.p0_dbm - 10.0 * p.path_loss_exponent * np.log10(d)
    rssi -= p.wall_attenuation_db * walls_crossed(world, a, b)
    rssi += rng.normal(0.0, p.shadowing_sigma_db, rssi.shape)
    return np.maximum(rssi, p.floor_dbm).astype(np.float32)


def inter_agent_ranges(
    xyt: np.ndarray, comm_range_m: float, sigma_m: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (3): noisy ranges (n, n) between every ordered pair and the in-range mask (n, n).

    Each agent ranges its neighbours itself (two-way ranging), so d_ij and d_ji carry
    independent noise.
    """
    diff = xyt[None, :, :2] - xyt[:, None, :2]
    d = np.linalg.norm(diff, axis=-1)
    mask = (d < comm_range_m) & ~np.eye(len(xyt), dtype=bool)
    noisy = np.abs(d + rng.normal(0.0, sigma_m, d.shape))
    return noisy, mask


def noisy_controls(
    v: np.ndarray, w: np.ndarray, noise: OdometryNoise, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Odometry as measured: the true control u plus zero-mean noise, the w_i of eq. (1)."""
    sv = noise.v_frac * np.abs(v) + noise.v_floor_mps
    sw = noise.omega_frac * np.abs(w) + noise.omega_floor_radps
    return v + rng.normal(0.0, 1.0, v.shape) * sv, w + rng.normal(0.0, 1.0, w.shape) * sw
