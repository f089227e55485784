import gtsam
import numpy as np
import pytest

from graph import factors
from graph.odometry_chain import compose_arrays, cov_of, from_arrays


def _numerical_jacobian(factor: gtsam.NonlinearFactor, key: int, pose: gtsam.Pose2) -> np.ndarray:
    """Central differences of the unwhitened error under right perturbations of the pose."""
    step, columns = 1e-6, []
    for axis in range(3):
        xi = np.zeros(3)
        xi[axis] = step
        plus, minus = gtsam.Values(), gtsam.Values()
        plus.insert(key, pose.retract(xi))
        minus.insert(key, pose.retract(-xi))
        columns.append((factor.unwhitenedError(plus) - factor.unwhitenedError(minus)) / (2 * step))
    return np.stack(columns, axis=1)


@pytest.mark.parametrize("seed", range(8))
def test_rssi_factor_jacobian_matches_finite_differences(seed: int) -> None:
    rng = np.random.default_rng(seed)
    pose = gtsam.Pose2(*rng.uniform(-5, 5, 2), rng.uniform(-np.pi, np.pi))
    beacon = rng.uniform(-5, 5, 2)
    factor = factors.rssi_factor(
        7, beacon, -60.0, sigma_db=2.0, tx_power_dbm=-40.0, path_loss_exponent=2.2
    )
    values = gtsam.Values()
    values.insert(7, pose)
    analytic = factor.linearize(values).jacobian()[0] * 2.0  # whitened by sigma_db = 2
    np.testing.assert_allclose(analytic, _numerical_jacobian(factor, 7, pose), atol=1e-6)


def test_rssi_factor_error_is_the_log_distance_model() -> None:
    factor = factors.rssi_factor(
        1, np.array([3.0, 4.0]), -60.0, sigma_db=1.0, tx_power_dbm=-40.0, path_loss_exponent=2.0
    )
    values = gtsam.Values()
    values.insert(1, gtsam.Pose2(0.0, 0.0, 1.0))
    expected_dbm = -40.0 - 20.0 * np.log10(5.0)
    np.testing.assert_allclose(factor.unwhitenedError(values), [expected_dbm + 60.0])


def test_rssi_factor_subtracts_the_wall_loss_and_keeps_the_path_loss_jacobian() -> None:
    def factor(wall_loss_db: float) -> gtsam.CustomFactor:
        return factors.rssi_factor(
            1,
            np.array([3.0, 4.0]),
            -60.0,
            sigma_db=1.0,
            tx_power_dbm=-40.0,
            path_loss_exponent=2.0,
            wall_loss_db=wall_loss_db,
        )

    values = gtsam.Values()
    values.insert(1, gtsam.Pose2(0.0, 0.0, 1.0))
    expected_dbm = -40.0 - 20.0 * np.log10(5.0) - 2 * 3.4  # two walls of 3.4 dB
    np.testing.assert_allclose(factor(6.8).unwhitenedError(values), [expected_dbm + 60.0])
    np.testing.assert_array_equal(
        factor(6.8).linearize(values).jacobian()[0], factor(0.0).linearize(values).jacobian()[0]
    )


@pytest.mark.parametrize("seed", range(6))
def test_rssi_scan_factor_is_the_rssi_factors_of_its_beacons_stacked(seed: int) -> None:
    rng = np.random.default_rng(seed)
    pose = gtsam.Pose2(*rng.uniform(-5, 5, 2), rng.uniform(-np.pi, np.pi))
    beacons = rng.uniform(-8, 8, (5, 2))
    beacons[0] = [pose.x() + 0.03, pose.y()]  # within the 0.1 m clamp
    rssi, walls = rng.uniform(-90, -45, 5), 3.4 * rng.integers(0, 4, 5)
    model = dict(sigma_db=6.0, tx_power_dbm=-40.0, path_loss_exponent=2.2)
    scan = factors.rssi_scan_factor(3, beacons, rssi, wall_loss_db=walls, **model)
    each = [
        factors.rssi_factor(3, b, float(r), wall_loss_db=float(w), **model)
        for b, r, w in zip(beacons, rssi, walls, strict=True)
    ]
    values = gtsam.Values()
    values.insert(3, pose)
    np.testing.assert_allclose(
        scan.unwhitenedError(values),
        [f.unwhitenedError(values)[0] for f in each],
        rtol=0,
        atol=1e-12,
    )
    np.testing.assert_allclose(
        scan.linearize(values).jacobian()[0],
        np.vstack([f.linearize(values).jacobian()[0] for f in each]),
        rtol=0,
        atol=1e-12,
    )
    assert scan.error(values) == pytest.approx(sum(f.error(values) for f in each), rel=1e-12)
    with pytest.raises(ValueError, match="5 beacons"):
        factors.rssi_scan_factor(3, beacons, rssi[:4], wall_loss_db=walls[:4], **model)


def test_range_factor_error_is_eq3() -> None:
    factor = factors.range_factor(1, 2, 4.0, sigma_m=0.5)
    values = gtsam.Values()
    values.insert(1, gtsam.Pose2(1.0, 1.0, 0.3))
    values.insert(2, gtsam.Pose2(4.0, 5.0, -2.0))
    np.testing.assert_allclose(factor.unwhitenedError(values), [1.0])


@pytest.mark.parametrize("seed", range(5))
def test_composed_covariance_matches_monte_carlo(seed: int) -> None:
    rng = np.random.default_rng(seed)
    T_ab, T_bc = gtsam.Pose2(1.0, 0.2, 0.4), gtsam.Pose2(0.8, -0.1, -0.3)
    cov_ab, cov_bc = np.diag([0.01, 0.004, 0.002]), np.diag([0.003, 0.006, 0.004])
    xyt_bc = np.array([T_bc.x(), T_bc.y(), T_bc.theta()])
    cov = cov_of(compose_arrays(from_arrays(np.array([1.0, 0.2, 0.4]), cov_ab), xyt_bc, cov_bc))
    T_ac = T_ab.compose(T_bc)
    samples = []
    for _ in range(4000):
        a = T_ab.retract(rng.multivariate_normal(np.zeros(3), cov_ab))
        b = T_bc.retract(rng.multivariate_normal(np.zeros(3), cov_bc))
        samples.append(T_ac.localCoordinates(a.compose(b)))
    np.testing.assert_allclose(np.cov(np.array(samples).T), cov, atol=1.5e-3)


def test_landmark_range_jacobian_matches_central_differences() -> None:
    from graph.factors import landmark_range_prediction

    rng = np.random.default_rng(5)
    for _ in range(8):
        pose = gtsam.Pose2(*rng.uniform(-5, 5, 2), rng.uniform(-np.pi, np.pi))
        landmark = rng.uniform(-5, 5, 2)
        _, jac = landmark_range_prediction(pose, landmark)
        eps, num = 1e-6, np.zeros((1, 3))
        for k in range(3):
            d = np.zeros(3)
            d[k] = eps
            hi = landmark_range_prediction(pose.retract(d), landmark)[0]
            lo = landmark_range_prediction(pose.retract(-d), landmark)[0]
            num[0, k] = (hi - lo) / (2 * eps)
        np.testing.assert_allclose(jac, num, atol=1e-6)


def test_scalar_noise_is_shared_per_sigma_and_takes_numpy_scalars() -> None:
    from graph import noise

    a, b = noise.scalar_sigma(sigma=0.25), noise.scalar_sigma(sigma=np.float64(0.25))
    assert a is b
    np.testing.assert_allclose(a.sigmas(), [0.25])
    assert noise.scalar_sigma(sigma=0.5) is not a
