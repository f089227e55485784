"""SE(2) identities on seeded random poses, and agreement with gtsam.Pose2."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gpc_server import se2

N_POSES = 200


def random_poses(seed: int, n: int = N_POSES, scale_m: float = 10.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-scale_m, scale_m, size=(n, 2))
    theta = rng.uniform(-np.pi, np.pi, size=(n, 1))
    return np.hstack([xy, theta])


def random_tangents(seed: int, n: int = N_POSES) -> np.ndarray:
    """Tangent vectors with |omega| < pi, including tiny angles for the series branch."""
    rng = np.random.default_rng(seed)
    xi = np.column_stack([rng.normal(0, 3, n), rng.normal(0, 3, n), rng.uniform(-3.1, 3.1, n)])
    xi[: n // 4, 2] *= 1e-6
    xi[n // 4 : n // 2, 2] = 0.0
    return xi


def assert_poses_close(a: np.ndarray, b: np.ndarray, atol: float = 1e-9) -> None:
    np.testing.assert_allclose(a[..., :2], b[..., :2], atol=atol)
    np.testing.assert_allclose(se2.wrap_angle(a[..., 2] - b[..., 2]), 0.0, atol=atol)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_compose_with_inverse_is_identity(seed: int) -> None:
    a = random_poses(seed)
    assert_poses_close(se2.compose(a, se2.inverse(a)), np.zeros_like(a))
    assert_poses_close(se2.compose(se2.inverse(a), a), np.zeros_like(a))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_between_undoes_compose(seed: int) -> None:
    a, b = random_poses(seed), random_poses(seed + 100)
    assert_poses_close(se2.between(a, se2.compose(a, b)), b)


@pytest.mark.parametrize("seed", [0, 1])
def test_compose_is_associative(seed: int) -> None:
    a, b, c = random_poses(seed), random_poses(seed + 10), random_poses(seed + 20)
    left = se2.compose(se2.compose(a, b), c)
    right = se2.compose(a, se2.compose(b, c))
    assert_poses_close(left, right)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_exp_of_log_is_identity(seed: int) -> None:
    a = random_poses(seed)
    assert_poses_close(se2.exp(se2.log(a)), a)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_log_of_exp_is_identity(seed: int) -> None:
    xi = random_tangents(seed)
    np.testing.assert_allclose(se2.log(se2.exp(xi)), xi, atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_log_agrees_with_gtsam_logmap(seed: int) -> None:
    poses = np.vstack([random_poses(seed, n=50), se2.exp(random_tangents(seed, n=50))])
    expected = np.array([gtsam.Pose2.Logmap(gtsam.Pose2(x, y, t)) for x, y, t in poses])
    np.testing.assert_allclose(se2.log(poses), expected, atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1])
def test_exp_agrees_with_gtsam_expmap(seed: int) -> None:
    xi = random_tangents(seed, n=50)
    expected = []
    for v in xi:
        p = gtsam.Pose2.Expmap(v)
        expected.append([p.x(), p.y(), p.theta()])
    assert_poses_close(se2.exp(xi), np.array(expected))


@pytest.mark.parametrize("seed", [0, 1])
def test_compose_and_between_agree_with_gtsam(seed: int) -> None:
    a, b = random_poses(seed, n=30), random_poses(seed + 1, n=30)
    composed, betweens = [], []
    for pa, pb in zip(a, b, strict=True):
        ga, gb = gtsam.Pose2(*pa), gtsam.Pose2(*pb)
        composed.append([(c := ga.compose(gb)).x(), c.y(), c.theta()])
        betweens.append([(d := ga.between(gb)).x(), d.y(), d.theta()])
    assert_poses_close(se2.compose(a, b), np.array(composed))
    assert_poses_close(se2.between(a, b), np.array(betweens))


@pytest.mark.parametrize("seed", [0, 1])
def test_adjoint_moves_a_right_perturbation_to_the_left(seed: int) -> None:
    a, xi = random_poses(seed), random_tangents(seed + 5)
    left_xi = np.einsum("nij,nj->ni", se2.adjoint(a), xi)
    assert_poses_close(se2.compose(a, se2.exp(xi)), se2.compose(se2.exp(left_xi), a))
    np.testing.assert_allclose(se2.adjoint(a[0]), gtsam.Pose2(*a[0]).AdjointMap(), atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(st.floats(min_value=-1e6, max_value=1e6, allow_nan=False))
def test_wrap_angle_lands_in_half_open_interval(theta_rad: float) -> None:
    wrapped = float(se2.wrap_angle(theta_rad))
    assert -np.pi < wrapped <= np.pi
    turns = (theta_rad - wrapped) / (2.0 * np.pi)
    assert abs(turns - round(turns)) < 1e-6


def test_wrap_angle_edges() -> None:
    edges = np.array([np.pi, -np.pi, 3 * np.pi, -3 * np.pi, -1e-9, -1e-20, 0.0, 2 * np.pi])
    expected = [np.pi, np.pi, np.pi, np.pi, -1e-9, 0.0, 0.0, 0.0]
    np.testing.assert_allclose(se2.wrap_angle(edges), expected, rtol=0, atol=1e-15)


def test_functions_broadcast_over_leading_axes() -> None:
    a = random_poses(3, n=12).reshape(3, 4, 3)
    assert se2.compose(a, a[0]).shape == (3, 4, 3)
    assert se2.adjoint(a).shape == (3, 4, 3, 3)


def test_wrong_last_axis_is_rejected() -> None:
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        se2.log(np.zeros((4, 2)))
