"""Procedural 2D worlds made of wall segments: `indoor`, `outdoor`, `mixed`.

A world is a set of wall segments `(x0, y0, x1, y1)` in metres in the world frame; the ray caster
extrudes them to `WALL_HEIGHT_M`. Every generator is a pure function of a numpy Generator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

WALL_HEIGHT_M = 3.0
DOOR_WIDTH_M = 1.4


@dataclass(frozen=True)
class World:
    kind: str
    walls_xy_m: np.ndarray  # (W, 4): x0, y0, x1, y1
    bounds_xy_m: tuple[float, float, float, float]  # xmin, ymin, xmax, ymax
    solids_xy_m: np.ndarray  # (R, 4): xmin, ymin, xmax, ymax of solid obstacles

    def clearance_m(self, xy_m: np.ndarray) -> np.ndarray:
        """Distance from each point (..., 2) to the nearest wall; 0 inside a solid obstacle."""
        xy = np.asarray(xy_m, dtype=float)
        dist = point_segment_distance(xy, self.walls_xy_m).min(axis=-1)
        r = self.solids_xy_m
        inside = (
            (xy[..., None, 0] > r[:, 0])
            & (xy[..., None, 0] < r[:, 2])
            & (xy[..., None, 1] > r[:, 1])
            & (xy[..., None, 1] < r[:, 3])
        ).any(axis=-1)
        return np.where(inside, 0.0, dist)


def point_segment_distance(xy_m: np.ndarray, walls_xy_m: np.ndarray) -> np.ndarray:
    """Distances (..., W) from points (..., 2) to segments (W, 4)."""
    p = np.asarray(xy_m, dtype=float)[..., None, :]  # (..., 1, 2)
    a, b = walls_xy_m[:, :2], walls_xy_m[:, 2:]  # (W, 2)
    ab = b - a
    t = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    closest = a + t[..., None] * ab  # (..., W, 2)
    return np.linalg.norm(p - closest, axis=-1)


def _wall(p0: tuple[float, float], p1: tuple[float, float], gaps: list[float]) -> list[list[float]]:
    """A straight wall from p0 to p1 with doorways of DOOR_WIDTH_M centred at fractions `gaps`."""
    x0, y0 = p0
    x1, y1 = p1
    length = float(np.hypot(x1 - x0, y1 - y0))
    half = DOOR_WIDTH_M / 2 / length
    cuts = [0.0]
    for g in sorted(gaps):
        cuts += [g - half, g + half]
    cuts.append(1.0)
    pieces = []
    for s, e in zip(cuts[::2], cuts[1::2], strict=True):
        if e - s > 1e-6:
            pieces.append(
                [x0 + s * (x1 - x0), y0 + s * (y1 - y0), x0 + e * (x1 - x0), y0 + e * (y1 - y0)]
            )
    return pieces


def _box(cx: float, cy: float, w: float, h: float) -> list[list[float]]:
    x0, x1, y0, y1 = cx - w / 2, cx + w / 2, cy - h / 2, cy + h / 2
    return [[x0, y0, x1, y0], [x1, y0, x1, y1], [x1, y1, x0, y1], [x0, y1, x0, y0]]


def _rects(walls: list[list[float]]) -> np.ndarray:
    """Bounding rectangles of the boxes made by `_box` (four walls each)."""
    w = np.asarray(walls, dtype=float).reshape(-1, 4, 4)
    xs, ys = w[:, :, [0, 2]].reshape(len(w), -1), w[:, :, [1, 3]].reshape(len(w), -1)
    return np.stack([xs.min(1), ys.min(1), xs.max(1), ys.max(1)], axis=1)


def _building(
    rng: np.random.Generator, x0: float, y0: float, entrance: bool
) -> tuple[list[list[float]], tuple[float, float, float, float]]:
    """Rooms along a central corridor: 5 rooms on each side, doorways into the corridor."""
    rooms, room_w, room_d, corr_w = 5, 8.0, 10.0, 4.0
    width, depth = rooms * room_w, 2 * room_d + corr_w
    walls: list[list[float]] = []
    lo, hi = y0 + room_d, y0 + room_d + corr_w  # corridor between y=lo and y=hi
    # outer shell; an entrance at the corridor's east end in a mixed world
    walls += _wall((x0, y0), (x0 + width, y0), [])
    walls += _wall((x0, y0 + depth), (x0 + width, y0 + depth), [])
    walls += _wall((x0, y0), (x0, y0 + depth), [])
    east_gaps = [(room_d + corr_w / 2) / depth] if entrance else []
    walls += _wall((x0 + width, y0), (x0 + width, y0 + depth), east_gaps)
    # corridor walls with one doorway per room
    for y in (lo, hi):
        gaps = [(k + rng.uniform(0.25, 0.75)) / rooms for k in range(rooms)]
        walls += _wall((x0, y), (x0 + width, y), gaps)
    # partitions between rooms, some with a doorway to the neighbour
    for k in range(1, rooms):
        x = x0 + k * room_w
        for ya, yb in ((y0, lo), (hi, y0 + depth)):
            gaps = [rng.uniform(0.3, 0.7)] if rng.random() < 0.5 else []
            walls += _wall((x, ya), (x, yb), gaps)
    return walls, (x0, y0, x0 + width, y0 + depth)


def _obstacles(
    rng: np.random.Generator,
    area: tuple[float, float, float, float],
    count: int,
    keep_out: tuple[float, float, float, float] | None = None,
) -> list[list[float]]:
    """Sparse boxes (buildings, containers) and thin pillars (trees, posts)."""
    xmin, ymin, xmax, ymax = area
    walls: list[list[float]] = []
    placed: list[tuple[float, float, float]] = []
    while len(placed) < count:
        big = rng.random() < 0.6
        w, h = rng.uniform(1.5, 6.0, 2) if big else np.full(2, rng.uniform(0.3, 0.6))
        cx, cy = rng.uniform(xmin + 5, xmax - 5), rng.uniform(ymin + 5, ymax - 5)
        r = float(np.hypot(w, h)) / 2
        if keep_out is not None:
            kx0, ky0, kx1, ky1 = keep_out
            if kx0 - r - 3 < cx < kx1 + r + 3 and ky0 - r - 3 < cy < ky1 + r + 3:
                continue
        if any(np.hypot(cx - px, cy - py) < r + pr + 3.0 for px, py, pr in placed):
            continue
        placed.append((cx, cy, r))
        walls += _box(cx, cy, float(w), float(h))
    return walls


def make_world(kind: str, rng: np.random.Generator) -> World:
    """Build a world of the given kind; `rng` fixes the doorways and obstacles."""
    obstacles: list[list[float]] = []
    if kind == "indoor":
        walls, bounds = _building(rng, 0.0, 0.0, entrance=False)
    elif kind == "outdoor":
        bounds = (0.0, 0.0, 100.0, 100.0)
        obstacles = _obstacles(rng, bounds, 30)
        walls = _box(50.0, 50.0, 100.0, 100.0) + obstacles
    elif kind == "mixed":
        bounds = (0.0, 0.0, 80.0, 50.0)
        building, inner = _building(rng, 2.0, 13.0, entrance=True)
        obstacles = _obstacles(rng, bounds, 12, inner)
        walls = _box(40.0, 25.0, 80.0, 50.0) + building + obstacles
    else:
        raise ValueError(f"unknown world {kind!r}: choose indoor, outdoor or mixed")
    solids = _rects(obstacles) if obstacles else np.zeros((0, 4))
    return World(kind, np.asarray(walls, dtype=float), bounds, solids)


def sample_free_poses(
    world: World,
    rng: np.random.Generator,
    n: int,
    clearance_m: float = 1.0,
    separation_m: float = 1.5,
) -> np.ndarray:
    """n collision-free start poses (x, y, theta), at least `separation_m` apart."""
    xmin, ymin, xmax, ymax = world.bounds_xy_m
    poses: list[np.ndarray] = []
    for _ in range(200 * n + 1000):
        if len(poses) == n:
            break
        cand = rng.uniform([xmin, ymin], [xmax, ymax], size=(64, 2))
        cand = cand[world.clearance_m(cand) > clearance_m]
        for xy in cand:
            if len(poses) == n:
                break
            if all(np.hypot(*(xy - p[:2])) > separation_m for p in poses):
                poses.append(np.array([xy[0], xy[1], rng.uniform(-np.pi, np.pi)]))
    if len(poses) < n:
        raise ValueError(
            f"could not place {n} agents {separation_m} m apart in the {world.kind} world: "
            "use fewer agents"
        )
    return np.stack(poses)
