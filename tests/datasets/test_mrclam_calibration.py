"""MRCLAM camera self-calibration (`gpc_server.datasets.mrclam_calibration`) on seeded synthetic
sightings, and the AR(1) sigma inflation of correlated sightings in Monte Carlo."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from api.schemas import Odometry
from gpc_server import se2
from gpc_server.datasets.mrclam import ODOMETRY_NOISE, ar1_inflation
from gpc_server.datasets.mrclam_calibration import (
    CameraModel,
    Sightings,
    ar1_tau_s,
    autocorrelation,
    calibrate,
    fit_odometry_noise,
    fit_range_scale,
    odometry_windows,
)
from gpc_server.odometry import odometry_increment
from gpc_server.trajectory import Trajectory


def _ar1(rng: np.random.Generator, n: int, rho: float, sigma: float) -> np.ndarray:
    """n samples of a stationary AR(1) with lag-one correlation rho and std sigma."""
    x = np.empty(n)
    x[0] = rng.normal(0.0, sigma)
    step = sigma * np.sqrt(1.0 - rho**2)
    for k in range(1, n):
        x[k] = rho * x[k - 1] + rng.normal(0.0, step)
    return x


def _sightings(seed: int, c0: tuple[float, ...], c2: float, tau_s: float) -> Sightings:
    """Five robots, 3 landmarks each, a sighting every 0.3 s for 600 s; range errors are the
    image-position scale plus AR(1) noise of correlation time tau_s (bearings white)."""
    rng = np.random.default_rng(seed)
    cols: list[list[np.ndarray]] = [[] for _ in range(7)]
    dt = 0.3
    n = 2000
    for robot in range(1, 6):
        for landmark in (6, 7, 8):
            t = np.arange(n) * dt
            r_true = rng.uniform(1.0, 5.0, n)
            b = rng.uniform(-0.55, 0.55, n)
            noise = _ar1(rng, n, float(np.exp(-dt / tau_s)), 0.03)
            r_meas = r_true * (1.0 + c0[robot - 1] + c2 * b**2) + noise
            b_pred = b + rng.normal(0.0, 0.008, n)
            for col, v in zip(
                cols,
                (np.full(n, robot), np.full(n, landmark), t, r_meas, b, r_true, b_pred),
                strict=True,
            ):
                col.append(v)
    return Sightings(*(np.concatenate(c) for c in cols))


@pytest.mark.parametrize("seed", [0, 1])
def test_range_scale_is_recovered(seed: int) -> None:
    c0 = (0.02, 0.05, 0.015, 0.045, 0.025)
    s = _sightings(seed, c0, -0.47, tau_s=5.0)
    fit_c0, fit_c2 = fit_range_scale(s)
    np.testing.assert_allclose(fit_c0, c0, atol=0.004)
    assert fit_c2 == pytest.approx(-0.47, abs=0.02)


def test_calibrate_finds_sigmas_and_the_correlation_time() -> None:
    s = _sightings(2, (0.03,) * 5, -0.45, tau_s=4.0)
    model = calibrate(s, CameraModel())
    assert model.range_c2 == pytest.approx(-0.45, abs=0.02)
    # noise 0.03 m at every range: floor ~0.03, fraction ~0
    sigma_at_3m = model.sigma_range_floor_m + 3.0 * model.sigma_range_frac
    assert sigma_at_3m == pytest.approx(0.03, abs=0.005)
    assert model.sigma_bearing_rad == pytest.approx(0.008, rel=0.1)
    assert model.tau_range_s == pytest.approx(4.0, rel=0.15)
    assert model.tau_bearing_s < 0.5  # white bearings: no correlation left after 0.3 s


def test_calibration_composes_with_the_model_in_use() -> None:
    """A replay that already removed part of the scale leaves the rest to the next step."""
    c0, c2 = (0.03, 0.05, 0.02, 0.04, 0.03), -0.45
    s = _sightings(3, c0, c2, tau_s=3.0)
    used = CameraModel(range_c0=(0.01,) * 5, range_c2=-0.2)
    c0_used = np.asarray(used.range_c0)[s.robot.astype(int) - 1]
    scale = 1.0 + c0_used + used.range_c2 * s.bearing_rad**2
    corrected = replace(s, range_m=s.range_m / scale)
    model = calibrate(corrected, used)
    np.testing.assert_allclose(model.range_c0, c0, atol=0.006)
    assert model.range_c2 == pytest.approx(c2, abs=0.03)


def test_autocorrelation_of_ar1_follows_exp_and_tau_fits_it() -> None:
    s = _sightings(4, (0.0,) * 5, 0.0, tau_s=2.0)
    lags, rho = autocorrelation(s, s.range_error_m)
    assert rho[0] > rho[2] > rho[3]  # decays with the lag
    np.testing.assert_allclose(rho[:4], np.exp(-lags[:4] / 2.0), atol=0.05)
    assert ar1_tau_s(lags, rho) == pytest.approx(2.0, rel=0.15)
    assert ar1_tau_s(lags, np.zeros(5)) == 0.0


@pytest.mark.parametrize("tau_s", [1.0, 5.0])
def test_ar1_inflation_makes_the_mean_of_correlated_sightings_consistent(tau_s: float) -> None:
    """Monte Carlo: a constant estimated from n AR(1) sightings, each weighted as independent
    with its inflated sigma, has a variance that the inflated weights predict (NEES ~ 1), while
    the plain weights are over-confident by about the inflation squared."""
    rng = np.random.default_rng(7)
    dt, n, sigma = 0.3, 200, 0.05
    rho = float(np.exp(-dt / tau_s))
    inflated = sigma * np.array([1.0] + [ar1_inflation(dt, tau_s)] * (n - 1))
    w = 1.0 / inflated**2
    predicted_var = 1.0 / w.sum()
    means = np.array([np.sum(w * _ar1(rng, n, rho, sigma)) / w.sum() for _ in range(600)])
    nees = np.mean(means**2) / predicted_var
    assert 0.7 < nees < 1.4
    plain_nees = np.mean(means**2) / (sigma**2 / n)
    assert plain_nees > 5.0
    assert ar1_inflation(dt, 0.0) == 1.0


def _odometry_case(
    seed: int, factor: float, ref_sigma: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, Trajectory]:
    """One robot for 600 s at 10 Hz: the model's increments and covariances, a truth whose
    per-tick error is white with `factor` times the model's sigmas, and a reference = truth
    perturbed by independent noise of std `ref_sigma` (m; rad / 2), with that covariance."""

    rng = np.random.default_rng(seed)
    n = 6000
    v = np.clip(np.convolve(rng.normal(0.1, 0.15, n), np.ones(30) / 30, "same"), 0.0, 0.25)
    w = np.convolve(rng.normal(0.0, 1.0, n), np.ones(30) / 30, "same")
    incs, covs = [], []
    for vk, wk in zip(v, w, strict=True):
        d, q = odometry_increment(Odometry(v_mps=vk, omega_radps=wk, dt_s=0.1), ODOMETRY_NOISE)
        incs.append(d)
        covs.append(q)
    truth = [np.zeros(3)]
    for d, q in zip(incs, covs, strict=True):
        xi = rng.multivariate_normal(np.zeros(3), factor**2 * q)
        truth.append(se2.compose(truth[-1], se2.compose(d, se2.exp(xi))))
    p = np.diag([ref_sigma**2, ref_sigma**2, (ref_sigma / 2) ** 2])
    ref = np.array(
        [se2.compose(t, se2.exp(rng.multivariate_normal(np.zeros(3), p))) for t in truth]
    )
    stamps = np.arange(n + 1) * 0.1
    reference = Trajectory(stamps, ref, np.repeat(p[None], n + 1, axis=0))
    return stamps, np.array(incs), np.array(covs), reference


def test_odometry_noise_factor_is_recovered_with_the_reference_noise_accounted() -> None:

    stamps, incs, covs, reference = _odometry_case(5, factor=2.0, ref_sigma=0.02)
    sets = {s: [odometry_windows(stamps, incs, covs, reference, s)] for s in (1.0, 3.0, 10.0)}
    fit = fit_odometry_noise(sets, chosen_window_s=10.0)
    np.testing.assert_allclose(fit.factor, 2.0, rtol=0.12)
    assert fit.chosen_factor == fit.factor[2]
    assert all(n > 500 for n in fit.n_windows)
    # the model as it is (factor 1) is over-confident (the reference noise dilutes it at 1 s)
    assert all(nees > 5.0 for nees in fit.nees_at_1)
    # taking the reference as exact over-states the factor, most over the shortest window
    assert fit.factor_reference_exact[0] > 1.3 * fit.factor[0]


def test_odometry_windows_skip_a_poor_reference() -> None:

    stamps, incs, covs, reference = _odometry_case(6, factor=1.0, ref_sigma=0.08)
    assert len(odometry_windows(stamps, incs, covs, reference, 3.0).error) == 0


def test_a_reference_smoothed_with_the_same_odometry_biases_the_factor_low() -> None:
    """1-D: odometry with twice the model's sigma and a position fix every 1 s, smoothed by
    least squares with the model (factor 1). Against that smoothed reference (its marginal
    covariance accounted) the factor comes out lower than against the truth: the
    smoother follows the odometry between the fixes, so the residual hides its error."""
    rng = np.random.default_rng(8)
    n, sigma_u, sigma_z, every = 2000, 0.01, 0.05, 10
    truth = np.concatenate([[0.0], np.cumsum(rng.uniform(0.0, 0.02, n))])
    u = np.diff(truth) + rng.normal(0.0, 2.0 * sigma_u, n)
    fixes = np.arange(0, n + 1, every)
    z = truth[fixes] + rng.normal(0.0, sigma_z, len(fixes))
    a = np.zeros((n + len(fixes), n + 1))
    a[np.arange(n), np.arange(n)], a[np.arange(n), np.arange(1, n + 1)] = -1.0, 1.0
    a[:n] /= sigma_u
    a[n + np.arange(len(fixes)), fixes] = 1.0 / sigma_z
    b = np.concatenate([u / sigma_u, z / sigma_z])
    x_hat = np.linalg.lstsq(a, b, rcond=None)[0]
    p = np.diag(np.linalg.inv(a.T @ a))
    tiny = 1e-10
    stamps = np.arange(n + 1) * 0.1
    incs = np.column_stack([u, np.zeros(n), np.zeros(n)])
    covs = np.repeat(np.diag([sigma_u**2, tiny, tiny])[None], n, axis=0)

    def reference(x: np.ndarray, var: np.ndarray) -> Trajectory:
        cov = np.zeros((n + 1, 3, 3))
        cov[:, 0, 0], cov[:, 1, 1], cov[:, 2, 2] = var, tiny, tiny
        return Trajectory(stamps, np.column_stack([x, np.zeros(n + 1), np.zeros(n + 1)]), cov)

    smoothed, exact = reference(x_hat, p), reference(truth, np.full(n + 1, tiny))
    sets = {10.0: [odometry_windows(stamps, incs, covs, smoothed, 10.0, step_s=0.5)]}
    biased = fit_odometry_noise(sets, chosen_window_s=10.0).chosen_factor
    sets = {10.0: [odometry_windows(stamps, incs, covs, exact, 10.0, step_s=0.5)]}
    true = fit_odometry_noise(sets, chosen_window_s=10.0).chosen_factor
    # only x carries an error, so NEES 3 asks for sqrt(3) times the x sigma: 2 / sqrt(3)
    assert true == pytest.approx(2.0 / np.sqrt(3.0), rel=0.15)
    # seed 8: 0.86 against 1.10 (white odometry error; a correlated one is absorbed more)
    assert biased < 0.85 * true
