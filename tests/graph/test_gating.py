"""`graph.gating`'s range-fit covariances as identities on seeded inputs."""

from __future__ import annotations

import gtsam
import numpy as np

from graph import gating


def _geometry(rng: np.random.Generator) -> tuple[gtsam.Pose2, np.ndarray, np.ndarray, np.ndarray]:
    """Two agents of frame A and one of frame B walking 30 s, ranges every 0.5 s: T_A_B, the
    positions (p_a, p_b, each side in its own frame), and which A agent ranged (0 or 1)."""
    T = gtsam.Pose2(12.0, -5.0, 0.7)
    t = np.arange(0.0, 30.0, 0.5)
    b_in_b = np.column_stack([0.3 * t, 4.0 * np.sin(t / 6.0)])
    a0 = np.column_stack([-6.0 + 0.2 * t, 2.0 + 0.1 * t])
    a1 = np.column_stack([20.0 - 0.25 * t, -8.0 + 3.0 * np.cos(t / 5.0)])
    groups = rng.integers(0, 2, len(t))
    p_a = np.where(groups[:, None] == 0, a0, a1)
    return T, p_a, b_in_b, groups


def _exact_ranges(T: gtsam.Pose2, p_a: np.ndarray, p_b: np.ndarray) -> np.ndarray:
    b_in_a = np.array([T.transformFrom(gtsam.Point2(*p)) for p in p_b])
    return np.linalg.norm(p_a - b_in_a, axis=1)


def test_the_position_error_covariance_is_the_spread_of_fits_on_offset_positions() -> None:
    """Exact ranges; A's two agents each shifted by one offset drawn from its covariance, the
    fit redone: the spread of T_A_B (right perturbation) is `range_fit_position_cov_xyt`."""
    rng = np.random.default_rng(7)
    T, p_a, p_b, groups = _geometry(rng)
    ranges = _exact_ranges(T, p_a, p_b)
    sigmas = np.full(len(ranges), 0.1)
    covs = [np.array([[0.09, 0.03], [0.03, 0.04]]), np.array([[0.01, 0.0], [0.0, 0.16]])]
    want = gating.range_fit_position_cov_xyt(T, p_a, p_b, sigmas, "a", groups, covs)
    xis = []
    for _ in range(400):
        offsets = [rng.multivariate_normal(np.zeros(2), c) for c in covs]
        shifted = p_a + np.array([offsets[g] for g in groups])
        fit = gating.align_frames_from_ranges(shifted, p_b, ranges, sigmas, starts=1, seeds=(T,))
        xis.append(gtsam.Pose2.Logmap(T.between(fit.T_A_B)))
    got = np.cov(np.array(xis).T)
    # 400 draws: a standard deviation is good to about 1/sqrt(800) = 3.5 %, a variance to 7 %
    np.testing.assert_allclose(np.sqrt(np.diag(got)), np.sqrt(np.diag(want)), rtol=0.12)
    # and the offsets matter: the fit's own covariance is far below
    own = gating.align_frames_from_ranges(p_a, p_b, ranges, sigmas, seeds=(T,)).cov_xyt
    assert np.all(np.diag(want) > 4 * np.diag(own))


def test_one_offset_per_agent_does_not_average_out_over_its_ranges() -> None:
    """Twice the ranges at the same places: the part from the agents' offsets stays the same
    (the fit's own covariance would halve); and an offset of the moved side is the fit's."""
    rng = np.random.default_rng(8)
    T, p_a, p_b, groups = _geometry(rng)
    sigmas = np.full(len(p_a), 0.1)
    covs = [0.04 * np.eye(2), 0.09 * np.eye(2)]
    once = gating.range_fit_position_cov_xyt(T, p_a, p_b, sigmas, "a", groups, covs)
    twice = gating.range_fit_position_cov_xyt(
        T,
        np.vstack([p_a, p_a]),
        np.vstack([p_b, p_b]),
        np.concatenate([sigmas, sigmas]),
        "a",
        np.concatenate([groups, groups]),
        covs,
    )
    np.testing.assert_allclose(twice, once, rtol=1e-9, atol=1e-12)
    # B's one agent shifted by d in B's frame: T_A_B (p_b + d) = T_A_B Exp((d, 0)) p_b, so the
    # fit moves by -d in its right tangent, exactly, whatever the geometry
    cov_d = np.array([[0.04, 0.01], [0.01, 0.02]])
    b = gating.range_fit_position_cov_xyt(
        T, p_a, p_b, sigmas, "b", np.zeros(len(p_a), dtype=int), [cov_d]
    )
    np.testing.assert_allclose(b[:2, :2], cov_d, atol=1e-9)
    np.testing.assert_allclose(b[2], 0.0, atol=1e-9)
