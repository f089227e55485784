import gtsam
import numpy as np
import pytest

from graph.config import ScanMatchConfig
from graph.scan_matching import match_scans, normals_2d, prepare_target, ranges_to_points

ROOM_CORNERS_M = np.array([[0, 0], [6, 0], [6, 4], [3.5, 4], [3.5, 6], [0, 6]], dtype=float)


def wall_points(corners: np.ndarray, spacing_m: float, rng: np.random.Generator) -> np.ndarray:
    """Points on the closed polygon's walls, jittered along each wall (no two scans alike)."""
    points = []
    for start, end in zip(corners, np.roll(corners, -1, axis=0), strict=True):
        n = int(np.linalg.norm(end - start) / spacing_m)
        t = rng.uniform(0, 1, n)[:, None]
        points.append(start + (end - start) * t)
    return np.vstack(points)


def in_frame(points_world: np.ndarray, T_world_body: gtsam.Pose2) -> np.ndarray:
    return np.array([T_world_body.transformTo(gtsam.Point2(*p)) for p in points_world])


@pytest.mark.parametrize("seed", range(4))
def test_icp_recovers_a_known_se2_offset(seed: int) -> None:
    rng = np.random.default_rng(seed)
    T_world_target = gtsam.Pose2(2.0, 2.0, 0.2)
    T_target_source = gtsam.Pose2(*rng.uniform(-0.3, 0.3, 2), rng.uniform(-0.15, 0.15))
    T_world_source = T_world_target.compose(T_target_source)
    target = in_frame(wall_points(ROOM_CORNERS_M, 0.02, rng), T_world_target)
    source = in_frame(wall_points(ROOM_CORNERS_M, 0.02, rng), T_world_source)
    source += rng.normal(0, 0.005, source.shape)
    match = match_scans(source, target)
    error = gtsam.Pose2(*match.T_target_source_xyt).localCoordinates(T_target_source)
    assert match.accepted and match.fitness > 0.9
    assert np.all(np.abs(error) < [0.01, 0.01, 0.003]), error
    assert np.all(np.linalg.eigvalsh(match.cov_xyt) > 0)
    # no timing here (until session 13: < 0.5 s, a timed unit test on a shared machine); the
    # ICP's cost is measured per packet by `gpc bench service --method odom-range-icp --json`


def test_icp_covariance_is_large_along_a_corridor() -> None:
    rng = np.random.default_rng(0)
    walls = np.vstack([wall_points(np.array([[0, y], [20, y]]), 0.02, rng) for y in (-1.0, 1.0)])
    source = walls + np.array([0.0, 0.05]) + rng.normal(0, 0.005, walls.shape)
    match = match_scans(source, walls + rng.normal(0, 0.005, walls.shape))
    sigma_along, sigma_across = np.sqrt(np.diag(match.cov_xyt)[:2])
    assert sigma_along > 10 * sigma_across


def test_normals_of_a_wall_are_perpendicular_to_it() -> None:
    wall = np.c_[np.linspace(0, 2, 50), 0.5 * np.linspace(0, 2, 50)]
    normals = normals_2d(wall, 6)
    np.testing.assert_allclose(np.abs(normals @ np.array([2.0, 1.0]) / np.sqrt(5)), 0, atol=1e-9)


def test_ranges_to_points_drops_beams_without_return() -> None:
    points = ranges_to_points(
        np.array([1.0, 0.0, 2.0, 50.0]),
        np.array([0, np.pi / 2, np.pi, 0]),
        range_min_m=0.1,
        range_max_m=30.0,
    )
    np.testing.assert_allclose(points, [[1.0, 0.0], [-2.0, 0.0]], atol=1e-12)


def test_degenerate_geometry_gives_no_pose_instead_of_an_error() -> None:
    """Points on one straight wall fix no pose along it: refused, not a LinAlgError."""
    from graph.scan_matching import match_scans

    wall = np.stack([np.linspace(-3, 3, 200), np.full(200, 2.0)], axis=1)
    res = match_scans(wall, wall + [0.0, 0.0])
    assert not res.accepted


def test_the_same_pair_matched_again_gives_the_same_fit_bit_for_bit() -> None:
    """Open3D's multi-threaded ICP summed in scheduling order: on two threads this pair gave
    several distinct fits in 60 calls, which broke restored-equals-never-stopped estimators
    (graph.scan_matching runs it on one thread)."""
    rng = np.random.default_rng(3)
    target = wall_points(ROOM_CORNERS_M, 0.02, rng)
    source = in_frame(wall_points(ROOM_CORNERS_M, 0.02, rng), gtsam.Pose2(0.2, -0.1, 0.05))
    source += rng.normal(0, 0.005, source.shape)
    fits = {
        (m.T_target_source_xyt.tobytes(), m.cov_xyt.tobytes(), m.num_correspondences)
        for m in (match_scans(source, target) for _ in range(60))
    }
    assert len(fits) == 1


def test_a_prepared_target_gives_the_same_fits_as_the_raw_points_bit_for_bit() -> None:
    """`prepare_target` does a target's downsampling and normals once (the scan odometry's
    local map, between keyframes); every fit against it is the raw target's, bit for bit."""
    rng = np.random.default_rng(5)
    target = wall_points(ROOM_CORNERS_M, 0.02, rng)
    config = ScanMatchConfig(voxel_sizes_m=(0.1, 0.05))
    prepared = prepare_target(target, config)
    for k in range(4):
        T = gtsam.Pose2(*rng.uniform(-0.2, 0.2, 2), rng.uniform(-0.1, 0.1))
        source = in_frame(wall_points(ROOM_CORNERS_M, 0.02, rng), T)
        raw = match_scans(source, target, config=config)
        once = match_scans(source, prepared)
        assert raw.accepted, k
        assert raw.T_target_source_xyt.tobytes() == once.T_target_source_xyt.tobytes()
        assert raw.cov_xyt.tobytes() == once.cov_xyt.tobytes()
        assert (raw.fitness, raw.num_correspondences) == (once.fitness, once.num_correspondences)
    with pytest.raises(ValueError, match="prepare it anew"):
        match_scans(target, prepared, config=ScanMatchConfig())
