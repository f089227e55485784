"""The range alignment of eq. (3) (`gating.align_frames_from_ranges`) as a global search."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares

from graph import gating


def _near_pair(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Two agents walking 3 m each, starting 1-3 m apart, with 30 ranges, in frames rotated and
    shifted by a random T_A_B: A's path, B's path in its own frame, the noisy ranges, their
    sigmas, T."""
    rng = np.random.default_rng(seed)
    n, sigma = 30, 0.13
    heading = np.cumsum(rng.normal(0.0, 0.2, (2, n)), axis=1) + rng.uniform(-np.pi, np.pi, (2, 1))
    steps = 0.1 * np.stack([np.cos(heading), np.sin(heading)], axis=-1)  # (2, n, 2)
    paths = np.cumsum(steps, axis=1)
    paths[1] += rng.uniform(1.0, 3.0) * np.array([1.0, 0.0])
    d = np.linalg.norm(paths[0] - paths[1], axis=1)
    T = np.array([*rng.uniform(-20.0, 20.0, 2), rng.uniform(-np.pi, np.pi)])
    c, s = np.cos(T[2]), np.sin(T[2])
    p_b = (paths[1] - T[:2]) @ np.array([[c, -s], [s, c]])  # R^T (p - t), row-wise
    ranges = np.abs(d + rng.normal(0.0, sigma, n))
    return paths[0], p_b, ranges, np.full(n, sigma), T


@pytest.mark.parametrize("seed", range(60))
def test_range_alignment_finds_a_minimum_no_worse_than_the_truths(seed: int) -> None:
    """The multi-start fit ends at a cost no higher than the local minimum next to the truth.
    With only the centroid-lineup starts, agents a few metres apart often lead every heading
    into one wrong basin (radio mixed 19001, `gating._translation_starts`): seeds 7, 10, 11, 28
    and 50 of these 60 fail without the trilateration starts (14 of the first 200)."""
    p_a, p_b, ranges, sigmas, T = _near_pair(seed)
    at_truth = least_squares(
        gating._range_residuals,
        T,
        jac=gating._range_jacobian,
        args=(p_a, p_b, ranges, sigmas),
        method="lm",
    )
    fit = gating.align_frames_from_ranges(p_a, p_b, ranges, sigmas)
    x = np.array([fit.T_A_B.x(), fit.T_A_B.y(), fit.T_A_B.theta()])
    cost = 0.5 * float(np.sum(gating._range_residuals(x, p_a, p_b, ranges, sigmas) ** 2))
    assert cost <= at_truth.cost + 1e-6


def test_translation_starts_trilaterate_exact_ranges_at_the_true_heading() -> None:
    """At the true heading, exact ranges give the true translation (a linear identity)."""
    p_a, p_b, _, _, T = _near_pair(3)
    c, s = np.cos(T[2]), np.sin(T[2])
    exact = np.linalg.norm(p_a - (p_b @ np.array([[c, -s], [s, c]]).T + T[:2]), axis=1)
    starts = gating._translation_starts(p_a, p_b, exact, T[2])
    assert np.allclose(starts[1], T[:2], atol=1e-6)


def test_lm_from_is_least_squares_lm_bit_for_bit() -> None:
    """`gating._lm_from` (leastsq) makes the MINPACK call of least_squares(method="lm")."""
    for seed in range(5):
        p_a, p_b, ranges, sigmas, _ = _near_pair(seed)
        args = (p_a, p_b, ranges, sigmas)
        for theta in np.linspace(-np.pi, np.pi, 6, endpoint=False):
            for t0 in gating._translation_starts(p_a, p_b, ranges, theta):
                x0 = np.array([t0[0], t0[1], theta])
                ref = least_squares(
                    gating._range_residuals, x0, jac=gating._range_jacobian, args=args, method="lm"
                )
                cost, x = gating._lm_from(x0, args)
                assert np.array_equal(x, ref.x)
                assert cost == ref.cost


def test_variance_factor_is_the_fits_chi_square_per_degree_of_freedom() -> None:
    """`RangeAlignment.variance_factor` is chi-square / (n - 3) at the fit, floored at 1, and
    `scaled_cov_xyt` the covariance times it (an identity on seeded pairs, on the ranges as
    drawn and with twice as much noise again)."""
    above = 0
    for seed in range(6):
        p_a, p_b, ranges, sigmas, _ = _near_pair(seed)
        extra = np.random.default_rng(seed).normal(0.0, 2.0 * sigmas) if seed % 2 else 0.0
        ranges = np.abs(ranges + extra)
        fit = gating.align_frames_from_ranges(p_a, p_b, ranges, sigmas)
        x = np.array([fit.T_A_B.x(), fit.T_A_B.y(), fit.T_A_B.theta()])
        chi2 = float(np.sum(gating._range_residuals(x, p_a, p_b, ranges, sigmas) ** 2))
        assert fit.n_ranges == len(ranges)
        assert fit.variance_factor == pytest.approx(max(1.0, chi2 / (len(ranges) - 3)), rel=1e-9)
        np.testing.assert_array_equal(fit.scaled_cov_xyt(), fit.cov_xyt * fit.variance_factor)
        above += fit.variance_factor > 1.0
    assert 0 < above < 6  # both branches taken


def test_variance_factor_reads_the_noise_the_sigmas_leave_out() -> None:
    """Ranges whose noise is the declared sigma give a factor near 1; ranges whose noise is 3x
    the declared sigma give a factor near 9 (chi-square / dof estimates the variance ratio)."""
    honest, hidden = [], []
    for seed in range(40):
        p_a, p_b, ranges, sigmas, T = _near_pair(seed)
        c, s = np.cos(T[2]), np.sin(T[2])
        exact = np.linalg.norm(p_a - (p_b @ np.array([[c, -s], [s, c]]).T + T[:2]), axis=1)
        rng = np.random.default_rng(1000 + seed)
        for factor, out in ((1.0, honest), (3.0, hidden)):
            noisy = exact + rng.normal(0.0, factor * sigmas)
            out.append(gating.align_frames_from_ranges(p_a, p_b, noisy, sigmas).variance_factor)
    assert np.median(honest) < 1.3
    assert 6.0 < np.median(hidden) < 12.0
