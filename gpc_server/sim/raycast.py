"""Ray casting against a world's walls, extruded to 3 m, with open3d's RaycastingScene."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from gpc_server.sim.worlds import WALL_HEIGHT_M, World


def wall_mesh(world: World, floor: bool) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) and triangles (F, 3): two triangles per wall, plus an optional floor."""
    w = world.walls_xy_m
    n = len(w)
    z0, z1 = np.zeros(n), np.full(n, WALL_HEIGHT_M)
    quads = np.stack(
        [
            np.stack([w[:, 0], w[:, 1], z0], 1),
            np.stack([w[:, 2], w[:, 3], z0], 1),
            np.stack([w[:, 2], w[:, 3], z1], 1),
            np.stack([w[:, 0], w[:, 1], z1], 1),
        ],
        axis=1,
    )  # (n, 4, 3)
    verts = quads.reshape(-1, 3)
    base = 4 * np.arange(n)[:, None]
    tris = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]])
    if floor:
        xmin, ymin, xmax, ymax = world.bounds_xy_m
        m = 10.0
        fv = np.array(
            [
                [xmin - m, ymin - m, 0],
                [xmax + m, ymin - m, 0],
                [xmax + m, ymax + m, 0],
                [xmin - m, ymax + m, 0],
            ],
            dtype=float,
        )
        k = len(verts)
        verts = np.concatenate([verts, fv])
        tris = np.concatenate([tris, [[k, k + 1, k + 2], [k, k + 2, k + 3]]])
    return verts, tris


class RayCaster:
    """First-hit distances along rays; `inf` where a ray hits nothing."""

    def __init__(self, world: World, *, floor: bool = False, nthreads: int = 0) -> None:
        verts, tris = wall_mesh(world, floor)
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor.from_numpy(verts.astype(np.float32)),
            o3d.core.Tensor.from_numpy(tris.astype(np.uint32)),
        )
        self._nthreads = nthreads

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Distances (...,) along unit `directions` (..., 3) from `origins` (..., 3)."""
        rays = np.concatenate(np.broadcast_arrays(origins, directions), axis=-1)
        out = self._scene.cast_rays(
            o3d.core.Tensor.from_numpy(np.ascontiguousarray(rays, dtype=np.float32)),
            nthreads=self._nthreads,
        )
        return out["t_hit"].numpy()
