"""Scan Context (Kim & Kim, IROS 2018), the place-recognition baseline of Swarm-SLAM and
DiSCo-SLAM, in numpy: the ring x sector descriptor, the ring key for retrieval, and the
column-shift distance that also gives the relative yaw.

- Descriptor: the plane around the sensor is cut into `rings` annuli up to `max_range_m` and
  `sectors` equal azimuth slices; a cell holds the maximum height of its points above the ground
  (`mount_height_m` under the sensor), as in the paper. A 2D scan has no height, so a cell holds
  its number of returns instead (the usual adaptation for planar lasers); the distance below is
  a cosine one, so the scale of either does not matter.
- Ring key: the mean of each ring, a rotation-invariant vector; retrieval takes the nearest
  ring keys first (`ScanContextIndex.query`), then the full distance.
- Distance (paper eq. 5-6): d(A, B) = min_n (1 / N_s') sum_j (1 - cos(a_j, b_j shifted by n)) over
  the columns j where both are non-empty; the best shift n gives the yaw n * 2 pi / sectors of b
  in a's frame. Scan Context gives no translation: its pose is (0, 0, yaw), which ICP refines.

The azimuth convention is the one of `scans`: sector s looks at -pi + (s + 1/2) 2 pi / sectors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from api.schemas import Lidar2DParams, Lidar3DParams
from frontend_model import scans


@dataclass(frozen=True)
class ScanContextConfig:
    rings: int = 20
    sectors: int = 60
    max_range_m: float = 20.0
    ring_key_candidates: int = 10  # nearest ring keys whose full distance is computed


def points_of(scan: np.ndarray, sensor: Lidar2DParams | Lidar3DParams) -> np.ndarray:
    """Wire scan -> (P, 3) sensor-frame points (every valid beam)."""
    if isinstance(sensor, Lidar2DParams):
        return scans.lidar2d_points(scan, sensor)
    image = np.asarray(scan, dtype=np.float64).reshape(sensor.rows, sensor.cols)
    ok = (image >= sensor.range_min_m) & (image <= sensor.range_max_m) & (image > 0)
    d = sensor.directions_body().reshape(sensor.rows, sensor.cols, 3)
    return (image[..., None] * d)[ok]


def describe(
    points: np.ndarray, config: ScanContextConfig, *, mount_height_m: float | None
) -> np.ndarray:
    """(P, 3) points -> (rings, sectors) Scan Context; `mount_height_m` None = a 2D scan
    (cells count returns), else cells hold the max height above the ground."""
    cfg = config
    rho = np.hypot(points[:, 0], points[:, 1])
    keep = (rho < cfg.max_range_m) & (rho > 1e-6)
    rho, pts = rho[keep], points[keep]
    ring = np.minimum((rho / cfg.max_range_m * cfg.rings).astype(np.int64), cfg.rings - 1)
    az = np.arctan2(pts[:, 1], pts[:, 0])
    sector = np.floor((az + np.pi) / (2 * np.pi) * cfg.sectors).astype(np.int64) % cfg.sectors
    out = np.zeros((cfg.rings, cfg.sectors))
    if mount_height_m is None:
        np.add.at(out, (ring, sector), 1.0)
    else:
        np.maximum.at(out, (ring, sector), np.maximum(pts[:, 2] + mount_height_m, 0.0))
    return out


def describe_scan(
    scan: np.ndarray, sensor: Lidar2DParams | Lidar3DParams, config: ScanContextConfig
) -> np.ndarray:
    height = sensor.mount_height_m if isinstance(sensor, Lidar3DParams) else None
    return describe(points_of(scan, sensor), config, mount_height_m=height)


def ring_key(desc: np.ndarray) -> np.ndarray:
    """(rings, sectors) -> (rings,): the rotation-invariant mean of each ring."""
    return desc.mean(axis=-1)


def distance(desc_a: np.ndarray, desc_b: np.ndarray) -> tuple[float, int]:
    """Paper eq. (5)-(6): (min over column shifts of the mean column cosine distance, shift n)
    with `roll(desc_b, n)` the best match of desc_a; d in [0, 2], 1.0 when nothing overlaps."""
    sectors = desc_a.shape[1]
    na = np.linalg.norm(desc_a, axis=0)  # (S,)
    nb = np.linalg.norm(desc_b, axis=0)
    ua = desc_a / np.where(na > 0, na, 1.0)
    ub = desc_b / np.where(nb > 0, nb, 1.0)
    shifts = np.arange(sectors)
    idx = (np.arange(sectors)[None, :] - shifts[:, None]) % sectors  # (n, j): column j - n of b
    cos = np.einsum("rj,rnj->nj", ua, ub[:, idx])  # (n, S)
    valid = (na[None, :] > 0) & (nb[idx] > 0)  # (n, S)
    count = valid.sum(axis=1)
    d = np.where(count > 0, (valid * (1 - cos)).sum(axis=1) / np.maximum(count, 1), 1.0)
    best = int(np.argmin(d))
    return float(d[best]), best


def yaw_of_shift(shift: int, sectors: int) -> float:
    """Yaw of b in a's frame, in (-pi, pi], of the best column shift."""
    yaw = shift * 2 * np.pi / sectors
    return float((yaw + np.pi) % (2 * np.pi) - np.pi)


def relative_pose(desc_a: np.ndarray, desc_b: np.ndarray) -> tuple[np.ndarray, float]:
    """(T_a_b = (0, 0, yaw) (3,), distance): Scan Context's pose guess of a pair."""
    d, shift = distance(desc_a, desc_b)
    return np.array([0.0, 0.0, yaw_of_shift(shift, desc_a.shape[1])]), d


class ScanContextIndex:
    """Retrieval over a database of descriptors: ring-key nearest neighbours, then the full
    column-shift distance among them (the two-phase search of the paper, brute force)."""

    def __init__(self, descriptors: list[np.ndarray], config: ScanContextConfig) -> None:
        self.config = config
        self.descriptors = list(descriptors)
        self.keys = np.stack([ring_key(d) for d in descriptors]) if descriptors else None

    def query(self, desc: np.ndarray) -> tuple[int, float, float]:
        """(index of the best match, its distance, yaw of b = match in a = query's frame)."""
        if self.keys is None:
            raise ValueError("the Scan Context index is empty")
        near = np.argsort(np.linalg.norm(self.keys - ring_key(desc), axis=1))
        best = (-1, np.inf, 0.0)
        for i in near[: self.config.ring_key_candidates]:
            d, shift = distance(desc, self.descriptors[i])
            if d < best[1]:
                best = (int(i), d, yaw_of_shift(shift, self.config.sectors))
        return best
