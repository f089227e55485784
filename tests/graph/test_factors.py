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


@pytest.mark.parametrize("seed", range(4))
def test_unheard_residual_is_the_censored_negative_log_likelihood(seed: int) -> None:
    """0.5 r^2 = -log P(h + noise <= floor) and dr/dh its derivative, on seeded predictions
    from far below the floor to far above it."""
    from scipy.stats import norm

    rng = np.random.default_rng(seed)
    h = rng.uniform(-130.0, -70.0, 50)
    floor, sigma = -100.0, rng.uniform(2.0, 8.0)
    r, dr_dh = factors.unheard_residuals(h, floor_dbm=floor, sigma_db=sigma)
    np.testing.assert_allclose(0.5 * r**2, -norm.logcdf((floor - h) / sigma), rtol=1e-9, atol=1e-11)
    eps = 1e-5
    up, _ = factors.unheard_residuals(h + eps, floor_dbm=floor, sigma_db=sigma)
    down, _ = factors.unheard_residuals(h - eps, floor_dbm=floor, sigma_db=sigma)
    np.testing.assert_allclose(dr_dh, (up - down) / (2 * eps), rtol=1e-5, atol=1e-8)
    assert np.all(np.diff(r[np.argsort(h)]) >= 0)  # the louder the prediction, the worse


@pytest.mark.parametrize("seed", range(4))
def test_rssi_scan_factor_unheard_rows(seed: int) -> None:
    """Heard rows as without unheard beacons; each unheard row whitens to its censored
    residual; the Jacobian is the numerical derivative along the pose's tangent."""
    rng = np.random.default_rng(seed)
    pose = gtsam.Pose2(*rng.uniform(-5, 5, 2), rng.uniform(-np.pi, np.pi))
    beacons, far = rng.uniform(-8, 8, (4, 2)), rng.uniform(-60, 60, (3, 2))
    rssi, walls, far_walls = rng.uniform(-90, -45, 4), 3.4 * rng.integers(0, 4, 4), 3.4 * np.ones(3)
    model = dict(sigma_db=5.0, tx_power_dbm=-40.0, path_loss_exponent=2.2, wall_loss_db=walls)
    unheard = dict(floor_dbm=-80.0, unheard_xy_m=far, unheard_wall_loss_db=far_walls)
    both = factors.rssi_scan_factor(3, beacons, rssi, **model, **unheard)
    heard_only = factors.rssi_scan_factor(3, beacons, rssi, **model)
    values = gtsam.Values()
    values.insert(3, pose)
    e = both.unwhitenedError(values)
    np.testing.assert_array_equal(e[:4], heard_only.unwhitenedError(values))
    h = factors.rssi_prediction(pose, far, tx_power_dbm=-40.0, path_loss_exponent=2.2)[0]
    r, _ = factors.unheard_residuals(h - far_walls, floor_dbm=-80.0, sigma_db=5.0)
    np.testing.assert_allclose(e[4:] / 5.0, r, rtol=1e-12)
    jac = both.linearize(values).jacobian()[0] * 5.0  # linearize whitens by 1 / sigma
    numeric = np.empty((7, 3))
    for k in range(3):
        step = np.zeros(3)
        step[k] = 1e-6
        plus, minus = gtsam.Values(), gtsam.Values()
        plus.insert(3, pose.retract(step))
        minus.insert(3, pose.retract(-step))
        numeric[:, k] = (both.unwhitenedError(plus) - both.unwhitenedError(minus)) / 2e-6
    np.testing.assert_allclose(jac, numeric, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="floor_dbm"):
        factors.rssi_scan_factor(3, beacons, rssi, **model, unheard_xy_m=far)


@pytest.mark.parametrize("seed", range(3))
def test_unheard_beacons_remove_the_floor_bias(seed: int) -> None:
    """A receiver 2 dB above its floor from one beacon: about 0.3 of the readings fall below
    the floor. Fitted on the heard ones alone, the beacon reads nearer than it is (the heard
    readings are the ones noise lifted); with the unheard ones censored the fit finds it."""
    rng = np.random.default_rng(seed)
    sigma, floor, n_exp = 4.0, -100.0, 3.0
    distance_m = 10 ** ((-40.0 - (floor + 2.0)) / (10 * n_exp))  # h = floor + 2 dB
    readings = np.maximum(floor + 2.0 + rng.normal(0.0, sigma, 4000), floor)
    heard = readings > floor
    beacon = np.zeros((1, 2))
    model = dict(sigma_db=sigma, tx_power_dbm=-40.0, path_loss_exponent=n_exp)

    def fitted_distance(unheard: dict) -> float:
        g = gtsam.NonlinearFactorGraph()
        beacons = np.repeat(beacon, heard.sum(), axis=0)
        g.add(
            factors.rssi_scan_factor(
                0, beacons, readings[heard], wall_loss_db=np.zeros(heard.sum()), **model, **unheard
            )
        )
        pin = gtsam.noiseModel.Diagonal.Sigmas(np.array([1e3, 1e-6, 1e-6]))
        g.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(distance_m, 0.0, 0.0), pin))
        v = gtsam.Values()
        v.insert(0, gtsam.Pose2(0.8 * distance_m, 0.0, 0.0))
        return gtsam.LevenbergMarquardtOptimizer(g, v).optimize().atPose2(0).x()

    n_unheard = int((~heard).sum())
    censored = dict(
        floor_dbm=floor,
        unheard_xy_m=np.repeat(beacon, n_unheard, axis=0),
        unheard_wall_loss_db=np.zeros(n_unheard),
    )
    dropped, kept = fitted_distance({}), fitted_distance(censored)
    assert dropped < 0.93 * distance_m  # heard readings alone: the beacon reads nearer
    assert abs(kept - distance_m) < 0.02 * distance_m
