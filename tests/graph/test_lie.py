"""graph.lie: identities on seeded poses and covariances."""

import gtsam
import numpy as np
import pytest

from graph.lie import inverse_cov_xyt, right_cov_from_xyt_cov


def _pose_and_cov(seed: int) -> tuple[gtsam.Pose2, np.ndarray]:
    rng = np.random.default_rng(seed)
    T = gtsam.Pose2(*rng.uniform(-50, 50, 2), rng.uniform(-np.pi, np.pi))
    L = rng.normal(size=(3, 3))
    return T, L @ L.T + 0.1 * np.eye(3)


@pytest.mark.parametrize("seed", range(5))
def test_inverse_cov_maps_a_right_perturbation_of_t_to_that_of_its_inverse(seed: int) -> None:
    """(T Exp(xi))^-1 = T^-1 Exp(eta) with eta = -Ad_T xi to first order, so cov(eta) is
    Ad_T cov Ad_T^T; and the inverse's inverse gives the covariance back."""
    T, cov = _pose_and_cov(seed)
    xi = 1e-6 * np.random.default_rng(seed + 100).normal(size=3)
    eta = gtsam.Pose2.Logmap(T.inverse().between(T.compose(gtsam.Pose2.Expmap(xi)).inverse()))
    np.testing.assert_allclose(eta, -T.AdjointMap() @ xi, rtol=0, atol=1e-10)
    back = inverse_cov_xyt(T.inverse(), inverse_cov_xyt(T, cov))
    np.testing.assert_allclose(back, cov, rtol=1e-9, atol=1e-9)
    assert inverse_cov_xyt(T, cov)[2, 2] == pytest.approx(cov[2, 2])  # heading: unchanged


@pytest.mark.parametrize("seed", range(5))
def test_a_parameter_covariance_maps_to_the_right_perturbation_of_the_pose(seed: int) -> None:
    """Pose2(p + d) = T Exp(xi) with xi = M d to first order: the map under
    `right_cov_from_xyt_cov`, checked on finite differences; the heading is unchanged."""
    T, cov = _pose_and_cov(seed)
    p, eps = np.array([T.x(), T.y(), T.theta()]), 1e-7
    M = np.column_stack(
        [gtsam.Pose2.Logmap(T.between(gtsam.Pose2(*(p + eps * e)))) / eps for e in np.eye(3)]
    )
    np.testing.assert_allclose(right_cov_from_xyt_cov(T, cov), M @ cov @ M.T, rtol=1e-5, atol=1e-6)
    assert right_cov_from_xyt_cov(T, cov)[2, 2] == pytest.approx(cov[2, 2])
