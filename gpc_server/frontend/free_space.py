"""Free-space (negative information) consistency of two sets of scans under a frame hypothesis.

A range-only fit of the transform between two agents' frames can be badly wrong at a small
sigma (the mirror solution, a flat direction; docs/frontend.md, session 5: 15 of 1624 kept
fits on the dev seeds were more than 2 m / 20 degrees off). Where the two agents never share a
view, no scan match can confirm or refute such a fit, but their scans still say where there is
*nothing*: a lidar beam from the sensor to its endpoint crosses free space. Under a wrong
hypothesis one side's walls tend to fall where the other side saw through, and one side's path
runs through the other side's walls.

`free_space_consistency` rasterises both sides on one grid of `cell_m` cells in side A's frame
(side B's scans moved there by the hypothesis beforehand): the cells each side's endpoints occupy
(dilated by one cell, for noise and grazing beams) and the cells its beams cross (sampled every
half cell, stopping `endpoint_clear_m` short of the endpoint) minus its occupied ones. Then

- `violations`: endpoints of one side in cells the other saw free, both ways, plus `pose_in_wall`,
  the poses of one side (its keyframes' sensor positions) in cells the other's endpoints occupy
  (undilated);
- `support`: endpoints of one side in cells the other observed at all (free or occupied), both
  ways: how much the check can say (two views of disjoint places say nothing);
- `agree`: endpoints of one side on the other's occupied cells.

`violation_frac` = violations / support. Beams without a return (reported as 0) are dropped by
the point conversion, so free space comes from returned beams only (conservative).

Cost: every beam is sampled every half cell; 76 scans of 90 beams reaching up to 25 m (mixed
test seed 3003: the world group's 60 keyframes and a1's 16) take about 0.2 s (numpy, load
average 2.7), which is why the front-end runs it only on fits that passed the cheaper gates.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import binary_dilation, generate_binary_structure

from gpc_server import se2
from gpc_server.frontend.settings import FreeSpaceSettings

_NEIGHBOURS = generate_binary_structure(2, 2)  # a cell and its 8 neighbours


@dataclass(frozen=True)
class FreeSpaceCheck:
    violations: int  # endpoints in the other side's free cells, both ways, plus pose_in_wall
    support: int  # endpoints in cells the other side observed (free or occupied), both ways
    agree: int  # endpoints on the other side's occupied cells, both ways
    pose_in_wall: int  # poses of one side on the other side's occupied cells (undilated)
    endpoints: int  # endpoints of both sides, after subsampling

    @property
    def violation_frac(self) -> float:
        return self.violations / max(self.support, 1)


# one scan placed in side A's frame: (sensor pose (3,) x, y, theta; (P, 2) sensor-frame points)
PlacedScan = tuple[np.ndarray, np.ndarray]


def _subsample(points: np.ndarray, n: int) -> np.ndarray:
    if len(points) <= n:
        return points
    return points[np.linspace(0, len(points) - 1, n).round().astype(int)]


def _rays(
    scans: Sequence[PlacedScan], s: FreeSpaceSettings
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(origins (S, 2), endpoints (E, 2), free samples (F, 2)) of placed scans in A's frame."""
    origins, ends, free = [], [], []
    step = 0.5 * s.cell_m
    for pose, pts in scans:
        pose = np.asarray(pose, float)
        pts = _subsample(np.asarray(pts, float)[:, :2], s.max_beams)
        origins.append(pose[:2])
        if not len(pts):
            continue
        world = se2.compose(pose, np.column_stack([pts, np.zeros(len(pts))]))[:, :2]
        ends.append(world)
        length = np.hypot(pts[:, 0], pts[:, 1])
        usable = np.maximum(length - s.endpoint_clear_m, 0.0)
        n = int(math.ceil(usable.max() / step)) if len(usable) else 0
        if n == 0:
            continue
        f = np.arange(n) * step  # (n,) distances along each beam
        frac = f[None, :] / np.maximum(length[:, None], 1e-9)  # (P, n)
        ok = f[None, :] < usable[:, None]
        samples = pose[None, None, :2] + frac[..., None] * (world - pose[:2])[:, None, :]
        free.append(samples[ok])
    cat = lambda xs: np.concatenate(xs) if xs else np.zeros((0, 2))  # noqa: E731
    return np.asarray(origins, float).reshape(-1, 2), cat(ends), cat(free)


def free_space_consistency(
    scans_a: Sequence[PlacedScan],
    scans_b: Sequence[PlacedScan],
    settings: FreeSpaceSettings = FreeSpaceSettings(),
) -> FreeSpaceCheck:
    """How far two sets of scans, both placed in A's frame, contradict each other's free space
    (module docstring)."""
    s = settings
    sides = [_rays(scans_a, s), _rays(scans_b, s)]
    every = np.concatenate([np.concatenate(side) for side in sides])
    if not len(every):
        return FreeSpaceCheck(0, 0, 0, 0, 0)
    lo = every.min(axis=0) - 2 * s.cell_m
    shape = tuple(np.floor((every.max(axis=0) - lo) / s.cell_m).astype(int) + 3)

    def cells(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ij = np.floor((xy - lo) / s.cell_m).astype(int)
        return ij[:, 0], ij[:, 1]

    grids = []
    for _, ends, free in sides:
        hit = np.zeros(shape, bool)
        hit[cells(ends)] = True
        dilated = binary_dilation(hit, structure=_NEIGHBOURS)
        seen_free = np.zeros(shape, bool)
        seen_free[cells(free)] = True
        grids.append((hit, dilated, seen_free & ~dilated))
    violations = support = agree = in_wall = 0
    for me, other in ((0, 1), (1, 0)):
        origins, ends, _ = sides[me]
        hit, dilated, free = grids[other]
        at = cells(ends)
        violations += int(free[at].sum())
        support += int((free[at] | dilated[at]).sum())
        agree += int(dilated[at].sum())
        in_wall += int(hit[cells(origins)].sum())
    return FreeSpaceCheck(
        violations=violations + in_wall,
        support=support,
        agree=agree,
        pose_in_wall=in_wall,
        endpoints=sum(len(side[1]) for side in sides),
    )
