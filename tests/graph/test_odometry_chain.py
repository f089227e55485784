"""The scalar SE(2) composition of graph.odometry_chain equals gtsam's, on seeded random inputs."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from graph import odometry_chain as oc


def _random_spd(rng: np.random.Generator) -> np.ndarray:
    a = rng.normal(size=(3, 3)) * rng.uniform(0.01, 1.0, size=3)
    return a @ a.T + 1e-6 * np.eye(3)


def _random_xyt(rng: np.random.Generator, angle: float = np.pi) -> np.ndarray:
    return np.array([*rng.normal(scale=2.0, size=2), rng.uniform(-angle, angle)])


def _gtsam_compose(
    xyt_a: np.ndarray, cov_a: np.ndarray, xyt_b: np.ndarray, cov_b: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """T_a * T_b with P = H1 P_a H1^T + H2 P_b H2^T, Jacobians from Pose2.compose itself."""
    T_a, T_b = gtsam.Pose2(*xyt_a), gtsam.Pose2(*xyt_b)
    H1, H2 = np.zeros((3, 3), order="F"), np.zeros((3, 3), order="F")
    T = T_a.compose(T_b, H1, H2)
    return np.array([T.x(), T.y(), T.theta()]), H1 @ cov_a @ H1.T + H2 @ cov_b @ H2.T


@pytest.mark.parametrize("seed", range(20))
def test_compose_equals_gtsam_compose_with_jacobians(seed: int) -> None:
    rng = np.random.default_rng(seed)
    xyt_a, cov_a = _random_xyt(rng), _random_spd(rng)
    xyt_b, cov_b = _random_xyt(rng), _random_spd(rng)
    T = oc.compose_arrays(oc.from_arrays(xyt_a, cov_a), xyt_b, cov_b)
    want_xyt, want_cov = _gtsam_compose(xyt_a, cov_a, xyt_b, cov_b)
    np.testing.assert_allclose(oc.xyt_of(T), want_xyt, atol=1e-12)
    np.testing.assert_allclose(oc.cov_of(T), want_cov, rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("seed", range(5))
def test_a_chain_of_increments_equals_gtsam_step_by_step(seed: int) -> None:
    """Fifty small odometry steps composed from the identity, as between two keyframes."""
    rng = np.random.default_rng(100 + seed)
    T, want_xyt, want_cov = oc.IDENTITY, np.zeros(3), np.zeros((3, 3))
    for _ in range(50):
        delta = np.array([*rng.normal(scale=0.05, size=2), rng.normal(scale=0.3)])
        q = _random_spd(rng) * 1e-3
        T = oc.compose_arrays(T, delta, q)
        want_xyt, want_cov = _gtsam_compose(want_xyt, want_cov, delta, q)
    np.testing.assert_allclose(oc.xyt_of(T), want_xyt, atol=1e-12)
    np.testing.assert_allclose(oc.cov_of(T), want_cov, rtol=1e-9, atol=1e-15)


def test_heading_is_wrapped_like_gtsam_across_pi() -> None:
    T = oc.from_arrays(np.array([0.0, 0.0, 3.0]), np.zeros((3, 3)))
    T = oc.compose_arrays(T, np.array([0.1, 0.0, 0.5]), np.zeros((3, 3)))
    want = gtsam.Pose2(0, 0, 3.0).compose(gtsam.Pose2(0.1, 0, 0.5))
    assert -np.pi < T[2] <= np.pi
    assert T[2] == pytest.approx(want.theta(), abs=1e-12)


def test_asymmetric_q_counts_as_its_symmetric_part() -> None:
    rng = np.random.default_rng(7)
    q = _random_spd(rng)
    skew = np.array([[0.0, 1e-3, -2e-3], [-1e-3, 0.0, 5e-4], [2e-3, -5e-4, 0.0]])
    delta = _random_xyt(rng)
    a = oc.compose_arrays(oc.IDENTITY, delta, q + skew)
    b = oc.compose_arrays(oc.IDENTITY, delta, q)
    np.testing.assert_allclose(a, b, atol=1e-15)


def test_array_round_trip_and_list_inputs() -> None:
    rng = np.random.default_rng(3)
    xyt, cov = _random_xyt(rng), _random_spd(rng)
    T = oc.from_arrays(xyt, cov)
    np.testing.assert_allclose(oc.xyt_of(T), xyt, atol=1e-15)
    np.testing.assert_allclose(oc.cov_of(T), cov, atol=1e-15)
    assert oc.from_arrays(xyt.tolist(), cov.tolist()) == T  # type: ignore[arg-type]
    assert oc.compose_increments(oc.IDENTITY, T) == T


def test_any_array_layout_gives_the_compiled_kernels_floats() -> None:
    """Inputs the compiled signature does not take are converted, to the same result."""
    rng = np.random.default_rng(11)
    T = oc.from_arrays(_random_xyt(rng), _random_spd(rng))
    delta, q = _random_xyt(rng), _random_spd(rng)
    want = oc.compose_f64(T, delta, q)
    readonly_delta, readonly_q = delta.copy(), q.copy()
    readonly_delta.flags.writeable = readonly_q.flags.writeable = False
    strided = np.zeros(6)
    strided[::2] = delta
    variants = [
        (T, np.asfortranarray(q), None),  # Fortran-ordered Q
        (T, readonly_q, readonly_delta),  # read-only
        (T, q.ravel(), strided[::2]),  # flat Q, strided delta
        (T, q.tolist(), delta.tolist()),
        (tuple(T), q, delta),
    ]
    for T_in, q_in, d_in in variants:
        got = oc.compose_arrays(T_in, delta if d_in is None else d_in, q_in)  # type: ignore[arg-type]
        assert got == want
    assert oc.compose_arrays((0, 0, 0, 0, 0, 0, 0, 0, 0), delta, q) == oc.compose_f64(  # type: ignore[arg-type]
        oc.IDENTITY, delta, q
    )


def test_wrong_sizes_are_a_clear_error() -> None:
    with pytest.raises(ValueError, match="delta of 3 and a covariance of 3x3"):
        oc.compose_arrays(oc.IDENTITY, np.zeros(2), np.eye(3))
    with pytest.raises(ValueError, match="delta of 3 and a covariance of 3x3"):
        oc.compose_arrays(oc.IDENTITY, np.zeros(3), np.eye(2))
    with pytest.raises(ValueError, match="delta of 3 and a covariance of 3x3"):
        oc.compose_f64(oc.IDENTITY, np.zeros(4), np.eye(3))


def test_fleet_graph_takes_any_array_layout_and_refuses_wrong_sizes_unchanged() -> None:
    from graph.fleet_graph import FleetGraph

    rng = np.random.default_rng(5)
    steps = [
        (_random_xyt(rng, 0.2) * 0.3, (_random_spd(rng) + 0.1 * np.eye(3)) * 1e-3)
        for _ in range(30)
    ]
    graphs = [FleetGraph() for _ in range(3)]
    for g in graphs:
        g.add_agent("a", np.zeros(3))
    for k, (delta, q) in enumerate(steps, start=1):
        graphs[0].add_odometry("a", 0.1 * k, delta, q)
        graphs[1].add_odometry("a", 0.1 * k, delta.tolist(), np.asfortranarray(q))  # type: ignore[arg-type]
        graphs[2].add_odometry("a", 0.1 * k, delta, q)
        with pytest.raises(ValueError, match="3x3"):
            graphs[2].add_odometry("a", 0.1 * k + 0.05, delta, q[:2])
    want, got, after_errors = (g.latest_estimates()["a"] for g in graphs)
    np.testing.assert_array_equal(got.xyt, want.xyt)
    np.testing.assert_array_equal(got.cov_xyt, want.cov_xyt)
    np.testing.assert_array_equal(after_errors.xyt, want.xyt)
    assert graphs[2].counts() == graphs[0].counts()


def test_compiled_kernel_gives_cpythons_floats_bit_for_bit() -> None:
    """numba without fast-math: the same IEEE operations and libm calls as the interpreted
    source of the same kernel (`py_func`), so compiled odometry equals the old Python one."""
    rng = np.random.default_rng(21)
    pose = oc.from_arrays(_random_xyt(rng), _random_spd(rng))
    for _ in range(2000):
        delta, q = _random_xyt(rng) * 0.3, _random_spd(rng) * 1e-2
        want = tuple(float(v) for v in oc._compose.py_func(pose, delta, q))  # noqa: SLF001
        pose = oc.compose_f64(pose, delta, q)
        assert pose == want
