"""2D scan matching: open3d point-to-plane ICP, normals computed in 2D, coarse to fine.

The points live in the z = 0 plane with in-plane normals, so the 6-DoF solve of open3d never
moves z, roll or pitch. The covariance comes from the fit itself: the Gauss-Newton information
H = sum J^T J of the point-to-line residuals at the solution, scaled by the residual variance
sigma^2 = sum r^2 / (n - 3), cov = sigma^2 H^-1 (it is small where the geometry constrains the
match and large along a corridor). It ignores correlations between neighbouring residuals and
is therefore optimistic for dense scans; the caller may inflate it.

Open3D runs the ICP on one thread (`_one_open3d_thread`). Its TBB reductions sum in scheduling
order, so with two threads the same inputs gave different fits in the last bits: 7 distinct
results in 200 calls on one 500-point pair, 17 on a 3,100-point one, and a restored `gpc`
estimator drifted from the never-stopped one (a CI failure, covariances 5e-4 relative apart).
One thread gives one result and cost 13-16% more time per call on those pairs (2-core machine).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from graph.config import ScanMatchConfig

_log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ScanMatch:
    """T_target_source: pose of the source scan's frame in the target scan's frame."""

    T_target_source_xyt: np.ndarray
    cov_xyt: np.ndarray
    fitness: float
    inlier_rmse_m: float
    num_correspondences: int
    accepted: bool


def ranges_to_points(
    ranges_m: np.ndarray, angles_rad: np.ndarray, *, range_min_m: float, range_max_m: float
) -> np.ndarray:
    """(N, 2) body-frame points of the beams with a return inside [range_min_m, range_max_m]."""
    ranges = np.asarray(ranges_m, dtype=float)
    valid = (ranges >= range_min_m) & (ranges <= range_max_m)
    angles = np.asarray(angles_rad, dtype=float)[valid]
    return np.stack([ranges[valid] * np.cos(angles), ranges[valid] * np.sin(angles)], axis=1)


def normals_2d(points_xy: np.ndarray, neighbours: int) -> np.ndarray:
    """(N, 2) unit normals: smallest principal axis of each point's k nearest neighbours."""
    k = min(neighbours, len(points_xy))
    _, index = cKDTree(points_xy).query(points_xy, k)
    centred = points_xy[index] - points_xy[index].mean(axis=1, keepdims=True)  # (N, k, 2)
    scatter = np.einsum("nki,nkj->nij", centred, centred)  # (N, 2, 2)
    _, vectors = np.linalg.eigh(scatter)
    return vectors[:, :, 0]


def _cloud(points_xy: np.ndarray, normals_xy: np.ndarray | None = None) -> o3d.geometry.PointCloud:
    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(np.c_[points_xy, np.zeros(len(points_xy))])
    if normals_xy is not None:
        cloud.normals = o3d.utility.Vector3dVector(np.c_[normals_xy, np.zeros(len(normals_xy))])
    return cloud


_threads_lock = threading.Lock()
_icp_calls_running = 0


@contextmanager
def _one_open3d_thread() -> Iterator[None]:
    """Open3D limited to one thread while any ICP runs (calls in several Python threads count
    up and down, so one's exit does not lift the limit under another's solve). Open3D's limit is
    process-wide; it is lifted (0) when the last ICP returns."""
    global _icp_calls_running
    with _threads_lock:
        if _icp_calls_running == 0:
            o3d.utility.set_max_threads(1)
        _icp_calls_running += 1
    try:
        yield
    finally:
        with _threads_lock:
            _icp_calls_running -= 1
            if _icp_calls_running == 0:
                o3d.utility.set_max_threads(0)


def _se2_matrix(xyt: np.ndarray) -> np.ndarray:
    c, s = np.cos(xyt[2]), np.sin(xyt[2])
    matrix = np.eye(4)
    matrix[:2, :2] = [[c, -s], [s, c]]
    matrix[:2, 3] = xyt[:2]
    return matrix


_MAX_CONDITION = 1e10


def match_covariance(
    source_xy: np.ndarray, target_xy: np.ndarray, target_normals: np.ndarray, xyt: np.ndarray
) -> np.ndarray | None:
    """sigma^2 H^-1 of the point-to-line fit at xyt, for matched pairs (source_i, target_i);
    None when the fit's information matrix is singular (the match fixes no full pose)."""
    c, s = np.cos(xyt[2]), np.sin(xyt[2])
    rotation = np.array([[c, -s], [s, c]])
    moved = source_xy @ rotation.T + xyt[:2]
    residuals = np.einsum("ni,ni->n", target_normals, moved - target_xy)
    n_rotated = target_normals @ rotation  # n^T R, (N, 2)
    lever = np.stack([-source_xy[:, 1], source_xy[:, 0]], axis=1)  # d(R p)/d theta = R J p
    jacobian = np.c_[n_rotated, np.einsum("ni,ni->n", n_rotated, lever)]  # (N, 3), right pert.
    information = jacobian.T @ jacobian
    sigma_sq = float(residuals @ residuals) / max(len(residuals) - 3, 1)
    if np.linalg.cond(information) > _MAX_CONDITION:
        return None  # degenerate geometry (all normals parallel, too few points): no pose
    return sigma_sq * np.linalg.inv(information)


@dataclass(frozen=True, eq=False)  # arrays: no field-wise ==
class MatchTarget:
    """A target scan made ready for `match_scans` once: at each voxel level of `config`, its
    downsampled points (N, 2) and their 2D normals (N, 2). A caller that matches many scans to
    one target (a local map between keyframes) prepares it once; the fits are the same, bit for
    bit. Plain arrays, so an estimator that holds one can be snapshotted."""

    levels: tuple[tuple[np.ndarray, np.ndarray], ...]
    config: ScanMatchConfig


def prepare_target(target_xy: np.ndarray, config: ScanMatchConfig | None = None) -> MatchTarget:
    """`target_xy` (N, 2) downsampled and given normals at each of `config`'s voxel levels."""
    cfg = config or ScanMatchConfig()
    levels = []
    for voxel_m in cfg.voxel_sizes_m:
        points = np.asarray(_cloud(target_xy).voxel_down_sample(voxel_m).points)[:, :2]
        levels.append((points, normals_2d(points, cfg.normal_neighbours)))
    return MatchTarget(tuple(levels), cfg)


def match_scans(
    source_xy: np.ndarray,
    target_xy: np.ndarray | MatchTarget,
    *,
    initial_xyt: np.ndarray | None = None,
    config: ScanMatchConfig | None = None,
) -> ScanMatch:
    """Align source onto target; both (N, 2) in their own body frames. A `MatchTarget`
    (`prepare_target`) brings its own config; `config` must then be None or the same."""
    if isinstance(target_xy, MatchTarget):
        if config is not None and config != target_xy.config:
            raise ValueError("match_scans: config differs from the MatchTarget's; prepare it anew")
        prepared = target_xy
    else:
        prepared = prepare_target(target_xy, config)
    cfg = prepared.config
    T = _se2_matrix(np.zeros(3) if initial_xyt is None else np.asarray(initial_xyt, dtype=float))
    estimation = o3d.pipelines.registration.TransformationEstimationPointToPlane()
    result = None
    for voxel_m, (target_points, target_normals) in zip(
        cfg.voxel_sizes_m, prepared.levels, strict=True
    ):
        source = _cloud(source_xy).voxel_down_sample(voxel_m)
        target = _cloud(target_points, target_normals)
        criteria = o3d.pipelines.registration.ICPConvergenceCriteria(
            max_iteration=cfg.max_iterations_per_level
        )
        with _one_open3d_thread():
            result = o3d.pipelines.registration.registration_icp(
                source, target, cfg.max_correspondence_voxels * voxel_m, T, estimation, criteria
            )
        T = result.transformation
    assert result is not None, "voxel_sizes_m is empty"
    xyt = np.array([T[0, 3], T[1, 3], np.arctan2(T[1, 0], T[0, 0])])
    pairs = np.asarray(result.correspondence_set)
    if len(pairs) < 4:
        return ScanMatch(xyt, np.eye(3) * 1e6, float(result.fitness), np.inf, len(pairs), False)
    source_points = np.asarray(source.points)[pairs[:, 0], :2]
    target_points = np.asarray(target.points)[pairs[:, 1], :2]
    normals = np.asarray(target.normals)[pairs[:, 1], :2]
    cov = match_covariance(source_points, target_points, normals, xyt)
    if cov is None:
        return ScanMatch(xyt, np.eye(3) * 1e6, float(result.fitness), np.inf, len(pairs), False)
    accepted = result.fitness >= cfg.min_fitness and bool(np.all(np.linalg.eigvalsh(cov) > 0))
    _log.debug("scan match %s fitness %.2f rmse %.3f", xyt, result.fitness, result.inlier_rmse)
    return ScanMatch(
        T_target_source_xyt=xyt,
        cov_xyt=0.5 * (cov + cov.T),
        fitness=float(result.fitness),
        inlier_rmse_m=float(result.inlier_rmse),
        num_correspondences=len(pairs),
        accepted=accepted,
    )
