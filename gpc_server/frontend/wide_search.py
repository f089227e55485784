"""The pose search beyond the learned calibrator's reach: a range ring, scored by scan overlap.

The learned search (eq. 14) looks at translations within +-`search_radius_m` (3 m) of scan b,
the distances it was trained on (positives at most 3 m apart); its reach is about 5 m. Where the
sensor sees far (outdoors, a 30 m lidar in an open world), two scans taken 10-20 m apart still
share most of what they see, and UWB ranges say how far apart the two agents were. For such a
pair the front-end knows the distance of the two keyframes within a band [lo, hi] (a range near
the stamps plus the paths walked since, `verification.FleetEvidence`), so the unknown relative
pose T_a_b = (r cos phi, r sin phi, theta) has two free angles: the bearing phi on the ring and
the yaw theta. `ring_search` scores every (r, phi, theta) on a grid by the fraction of b's points
that land on a cell that a's points occupy (a correlative scan match on an occupancy grid of a,
dilated by one cell), keeps the best few distinct hypotheses and lets ICP decide: the answer is
the ICP-accepted hypothesis with the highest overlap after ICP. It returns `None` when none is
accepted. The caller still verifies it (`verification.verify`) before anything merges.

Cost: radii x bearings x yaws x points look-ups, numpy-vectorised; a 17 m ring with 1 m arcs,
3 radii, 90 yaws and 120 points is about 3 million look-ups, tens of ms.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import binary_dilation, generate_binary_structure

from gpc_server import se2
from gpc_server.frontend.settings import RingSearchSettings
from graph.config import ScanMatchConfig
from graph.scan_matching import match_scans


@dataclass(frozen=True)
class RingMatch:
    T_a_b: np.ndarray  # (3,)
    cov_xyt: np.ndarray  # ICP's (3, 3)
    overlap: float  # fraction of b's points within one cell of a's after ICP
    coarse_overlap: float  # the same for the grid hypothesis ICP started from
    hypotheses: int


def _occupancy(points: np.ndarray, cell_m: float, margin_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Boolean grid of the cells holding a point of `points` or a neighbour cell, with an empty
    border; its origin."""
    lo = points.min(axis=0) - margin_m - cell_m
    idx = np.floor((points - lo) / cell_m).astype(int)
    grid = np.zeros(idx.max(axis=0) + 1 + int(math.ceil(margin_m / cell_m)) + 2, bool)
    grid[idx[:, 0], idx[:, 1]] = True
    grid = binary_dilation(grid, structure=generate_binary_structure(2, 2))  # 8 neighbours
    grid[0, :] = grid[-1, :] = grid[:, 0] = grid[:, -1] = False
    return grid, lo


def _overlap(grid: np.ndarray, origin: np.ndarray, cell_m: float, pts: np.ndarray) -> np.ndarray:
    """Fraction of points (..., P, 2) that fall on an occupied cell, per leading index (the grid's
    border cells are empty, so points outside it are clipped onto them)."""
    h, w = grid.shape
    ix = np.clip(((pts[..., 0] - origin[0]) / cell_m).astype(np.int32), 0, h - 1)
    iy = np.clip(((pts[..., 1] - origin[1]) / cell_m).astype(np.int32), 0, w - 1)
    return np.asarray(grid.ravel()[ix * w + iy].mean(axis=-1))


def _subsample(points: np.ndarray, n: int) -> np.ndarray:
    if len(points) <= n:
        return points
    return points[np.linspace(0, len(points) - 1, n).round().astype(int)]


def ring_hypotheses(lo_m: float, hi_m: float, s: RingSearchSettings) -> np.ndarray:
    """(N, 2) translations on the rings of radius lo..hi, bearings every `arc_step_m`."""
    n_r = max(1, math.ceil((hi_m - lo_m) / s.radial_step_m) + 1)
    out = []
    for r in np.linspace(lo_m, hi_m, n_r):
        n_phi = max(8, math.ceil(2 * math.pi * max(r, 0.1) / s.arc_step_m))
        phi = 2 * math.pi * np.arange(n_phi) / n_phi
        out.append(np.stack([r * np.cos(phi), r * np.sin(phi)], axis=1))
    return np.concatenate(out)


def ring_search(
    points_a: np.ndarray,
    points_b: np.ndarray,
    lo_m: float,
    hi_m: float,
    settings: RingSearchSettings = RingSearchSettings(),
    icp: ScanMatchConfig | None = None,
    *,
    around: tuple[np.ndarray, float, float] | None = None,
) -> RingMatch | None:
    """T_a_b of scan b in scan a's frame with |t| in [lo_m, hi_m] (module docstring).

    `around` = (T_prior, half_width_m, half_yaw_rad) replaces the ring by a box around a prior
    pose (the graph's current estimate of an agent pair aligned on ranges alone): translations
    every `cell_m` within +-half_width_m of the prior's, yaws within +-half_yaw_rad of its."""
    s = settings
    if len(points_a) < 20 or len(points_b) < 20:
        return None
    grid, origin = _occupancy(points_a, s.cell_m, 2 * s.cell_m)
    pb = _subsample(points_b, s.max_points)
    yaws = 2 * math.pi * np.arange(s.yaw_bins) / s.yaw_bins
    c, sn = np.cos(yaws), np.sin(yaws)
    rotated = np.stack(
        [
            c[:, None] * pb[None, :, 0] - sn[:, None] * pb[None, :, 1],
            sn[:, None] * pb[None, :, 0] + c[:, None] * pb[None, :, 1],
        ],
        axis=-1,
    )  # (Y, P, 2)
    if around is None:
        moves = ring_hypotheses(max(lo_m, 0.0), max(hi_m, lo_m), s)  # (N, 2)
    else:
        prior, half_m, _ = around
        axis = np.arange(-half_m, half_m + 1e-9, s.cell_m)
        gx, gy = np.meshgrid(axis, axis, indexing="ij")
        moves = np.stack([gx.ravel(), gy.ravel()], axis=1) + np.asarray(prior[:2])
    score = np.empty((len(moves), s.yaw_bins))
    for k in range(0, len(moves), 64):  # bounded memory: 64 x Y x P look-ups at a time
        block = moves[k : k + 64]
        score[k : k + 64] = _overlap(grid, origin, s.cell_m, rotated[None] + block[:, None, None])
    if around is not None:
        off = np.abs(se2.wrap_angle(yaws - float(around[0][2])))
        score[:, off > around[2]] = -1.0
    flat_score = score.ravel()
    n_best = min(len(flat_score), 50 * s.top_k)
    best_idx = np.argpartition(-flat_score, n_best - 1)[:n_best]
    order = best_idx[np.argsort(-flat_score[best_idx])]
    picked: list[np.ndarray] = []
    coarse: list[float] = []
    for flat in order:
        i, j = divmod(int(flat), s.yaw_bins)
        if score[i, j] < s.min_overlap or len(picked) >= s.top_k:
            break
        T = np.array([moves[i, 0], moves[i, 1], yaws[j]])
        if any(
            np.hypot(*(T[:2] - P[:2])) < s.distinct_m
            and abs(float(se2.wrap_angle(T[2] - P[2]))) < s.distinct_rad
            for P in picked
        ):
            continue
        picked.append(T)
        coarse.append(float(score[i, j]))
    cfg = icp or ScanMatchConfig(min_fitness=s.icp_min_fitness)
    best: RingMatch | None = None
    fine_grid, fine_origin = _occupancy(points_a, s.cell_m / 2, s.cell_m)
    for T0, g0 in zip(picked, coarse, strict=True):
        m = match_scans(points_b, points_a, initial_xyt=T0, config=cfg)
        if not m.accepted:
            continue
        T = m.T_target_source_xyt
        moved = se2.compose(T, np.c_[pb, np.zeros(len(pb))])[:, :2]
        ov = float(_overlap(fine_grid, fine_origin, s.cell_m / 2, moved[None])[0])
        if best is None or ov > best.overlap:
            best = RingMatch(np.asarray(T, float), np.asarray(m.cov_xyt, float), ov, g0, len(moves))
    return best
