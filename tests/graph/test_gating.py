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


def _ranging_pair(rng: np.random.Generator, n: int, heading_rad: float):
    """A circles the origin at 8 m; B walks a line in its own frame, which T_A_B = (3, -2,
    heading) places; n ranges between them with sigma 0.05 m. Returns p_a, B's true p_b, the
    ranges, their sigmas, T_A_B and the range numbers 1..n."""
    import gtsam

    T = gtsam.Pose2(3.0, -2.0, heading_rad)
    k = np.arange(1, n + 1)
    angle = k * 2 * np.pi / n
    p_a = np.column_stack([8 * np.cos(angle), 8 * np.sin(angle)])
    p_b = np.column_stack([0.3 * k, 0.1 * k])
    world_b = np.array([T.transformFrom(gtsam.Point2(*p)) for p in p_b])
    sigmas = np.full(n, 0.05)
    ranges = np.linalg.norm(p_a - world_b, axis=1) + rng.normal(0, sigmas)
    return p_a, p_b, ranges, sigmas, T, k


def _drifting_pair(seed: int, n: int = 40, step_sigma_m: float = 0.03):
    """A circles the origin (its positions exact); B walks a line in its own frame, its
    positions off by a random walk of `step_sigma_m` per range (dead reckoning), whose
    covariance is q^2 min(k, l) I; ranges with sigma 0.05 m. Returns the fit's inputs, the
    true T_A_B and B's covariance."""
    rng = np.random.default_rng(seed)
    p_a, p_b_true, ranges, sigmas, T, k = _ranging_pair(rng, n, 0.7)
    p_b = p_b_true + np.cumsum(rng.normal(0, step_sigma_m, (n, 2)), axis=0)
    cov_b = np.kron(step_sigma_m**2 * np.minimum.outer(k, k), np.eye(2))
    return p_a, p_b, ranges, sigmas, T, cov_b


def test_the_drift_aware_fit_without_position_covariance_is_the_rigid_fit() -> None:
    p_a, p_b, ranges, sigmas, _, _ = _drifting_pair(0)
    rigid = gating.align_frames_from_ranges(p_a, p_b, ranges, sigmas)
    zero = np.zeros((2 * len(ranges), 2 * len(ranges)))
    gls = gating.align_frames_from_ranges_gls(p_a, zero, p_b, zero, ranges, sigmas, rigid.T_A_B)
    np.testing.assert_allclose(
        [gls.T_A_B.x(), gls.T_A_B.y(), gls.T_A_B.theta()],
        [rigid.T_A_B.x(), rigid.T_A_B.y(), rigid.T_A_B.theta()],
        atol=1e-7,
    )
    np.testing.assert_allclose(gls.cov_xyt, rigid.cov_xyt, rtol=1e-5, atol=1e-12)
    assert gls.chi2 == pytest.approx(rigid.rms_whitened**2 * len(ranges), rel=1e-6)


def test_the_drift_aware_fit_is_consistent_where_the_rigid_fit_is_overconfident() -> None:
    """Over seeded drifting pairs the GLS fit's NEES of T_A_B averages 3 and its chi-square
    n - 3; the rigid fit of the same ranges, which takes B's drifted path as exact, reads a
    NEES many times 3 (the overconfidence that made dense rigid fits merge falsely, session 13)."""
    import gtsam

    nees_gls, nees_rigid, chi2s = [], [], []
    for seed in range(200):
        p_a, p_b, ranges, sigmas, T, cov_b = _drifting_pair(seed)
        rigid = gating.align_frames_from_ranges(p_a, p_b, ranges, sigmas, starts=4)
        zero = np.zeros_like(cov_b)
        gls = gating.align_frames_from_ranges_gls(
            p_a, zero, p_b, cov_b, ranges, sigmas, rigid.T_A_B
        )
        for fit, out in ((gls, nees_gls), (rigid, nees_rigid)):
            e = gtsam.Pose2.Logmap(T.between(fit.T_A_B))
            out.append(float(e @ np.linalg.solve(fit.cov_xyt, e)))
        chi2s.append(gls.chi2)
    assert 2.5 < np.mean(nees_gls) < 3.5, np.mean(nees_gls)
    assert np.mean(chi2s) == pytest.approx(40 - 3, rel=0.1)
    assert np.mean(nees_rigid) > 3 * 3.0, np.mean(nees_rigid)


def _anisotropic_pair(seed: int, n: int = 30):
    """`_drifting_pair`'s geometry, with B's drift along B's x axis and A's along the world's y
    (10x the other axis each), and T_A_B turning B by 1.2 rad."""
    rng = np.random.default_rng(seed)
    p_a, p_b, ranges, sigmas, T, k = _ranging_pair(rng, n, 1.2)
    walk = np.minimum.outer(k, k) * 0.03**2
    cov_a, cov_b = np.kron(walk, np.diag([0.01, 1.0])), np.kron(walk, np.diag([1.0, 0.01]))
    p_a = p_a + rng.multivariate_normal(np.zeros(2 * n), cov_a).reshape(n, 2)
    p_b = p_b + rng.multivariate_normal(np.zeros(2 * n), cov_b).reshape(n, 2)
    return p_a, cov_a, p_b, cov_b, ranges, sigmas, T


def _turned(points: np.ndarray, cov: np.ndarray, phi: float) -> tuple[np.ndarray, np.ndarray]:
    """Positions and their joint covariance seen from axes turned by -phi (R_phi applied)."""
    c, s = np.cos(phi), np.sin(phi)
    R = np.array([[c, -s], [s, c]])
    big = np.kron(np.eye(len(points)), R)
    return points @ R.T, big @ cov @ big.T


def test_the_drift_aware_fit_does_not_depend_on_either_frames_axes() -> None:
    """Identities of the fit, each side's covariance anisotropic: turning A's axes by phi
    turns the answer, T'_A_B = Rot(phi) T_A_B; turning B's by psi gives T_A_B Rot(-psi); and
    fitting B against A gives T_B_A = T_A_B^-1. Each holds with the same chi-square, and each
    fails where a side's covariance is not taken through the rotation to the ranges' axes."""
    import gtsam

    p_a, cov_a, p_b, cov_b, ranges, sigmas, T = _anisotropic_pair(3)
    start = gating.align_frames_from_ranges(p_a, p_b, ranges, sigmas).T_A_B
    base = gating.align_frames_from_ranges_gls(p_a, cov_a, p_b, cov_b, ranges, sigmas, start)
    assert base.converged

    def same(a: gtsam.Pose2, b: gtsam.Pose2) -> None:
        np.testing.assert_allclose(gtsam.Pose2.Logmap(a.between(b)), 0, atol=1e-8)

    phi, psi = 0.9, -2.1
    pa2, ca2 = _turned(p_a, cov_a, phi)
    turned_a = gating.align_frames_from_ranges_gls(
        pa2, ca2, p_b, cov_b, ranges, sigmas, gtsam.Pose2(0, 0, phi).compose(start)
    )
    same(turned_a.T_A_B, gtsam.Pose2(0, 0, phi).compose(base.T_A_B))
    pb2, cb2 = _turned(p_b, cov_b, psi)
    turned_b = gating.align_frames_from_ranges_gls(
        p_a, cov_a, pb2, cb2, ranges, sigmas, start.compose(gtsam.Pose2(0, 0, -psi))
    )
    same(turned_b.T_A_B, base.T_A_B.compose(gtsam.Pose2(0, 0, -psi)))
    swapped = gating.align_frames_from_ranges_gls(
        p_b, cov_b, p_a, cov_a, ranges, sigmas, start.inverse()
    )
    same(swapped.T_A_B, base.T_A_B.inverse())
    for other in (turned_a, turned_b, swapped):
        assert other.chi2 == pytest.approx(base.chi2, rel=1e-8)
    # and the covariance is that of the answer: 200 seeded pairs, NEES 3 on average
    nees = []
    for seed in range(200):
        p_a, cov_a, p_b, cov_b, ranges, sigmas, T = _anisotropic_pair(seed)
        start = gating.align_frames_from_ranges(p_a, p_b, ranges, sigmas, starts=4).T_A_B
        fit = gating.align_frames_from_ranges_gls(p_a, cov_a, p_b, cov_b, ranges, sigmas, start)
        e = gtsam.Pose2.Logmap(T.between(fit.T_A_B))
        nees.append(float(e @ np.linalg.solve(fit.cov_xyt, e)))
    assert 2.5 < np.mean(nees) < 3.5, np.mean(nees)
