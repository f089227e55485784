"""Odometry increments: eq. (1) integration and its Jacobian, checked as identities."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from api.schemas import Odometry, OdometryNoise
from gpc_server import se2
from gpc_server.odometry import odometry_increment, unicycle_delta, unicycle_jacobian

speeds = st.floats(-2.0, 2.0)
turns = st.floats(-3.0, 3.0)


@given(speeds, turns)
def test_jacobian_matches_central_differences(v: float, w: float) -> None:
    eps, dt = 1e-6, 0.1
    num = np.stack(
        [
            (unicycle_delta(v + eps, w, dt) - unicycle_delta(v - eps, w, dt)) / (2 * eps),
            (unicycle_delta(v, w + eps, dt) - unicycle_delta(v, w - eps, dt)) / (2 * eps),
        ],
        axis=1,
    )
    np.testing.assert_allclose(unicycle_jacobian(v, w, dt), num, atol=1e-6)


@given(speeds, turns)
def test_ten_small_steps_compose_to_one_long_step(v: float, w: float) -> None:
    """A constant (v, omega) is a one-parameter subgroup: f(dt)^10 == f(10 dt)."""
    pose = np.zeros(3)
    for _ in range(10):
        pose = se2.compose(pose, unicycle_delta(v, w, 0.01))
    np.testing.assert_allclose(pose, unicycle_delta(v, w, 0.1), atol=1e-9)


def test_increment_covariance_is_symmetric_positive_definite() -> None:
    delta, cov = odometry_increment(Odometry(v_mps=0.5, omega_radps=0.2, dt_s=0.1), OdometryNoise())
    np.testing.assert_allclose(delta, unicycle_delta(0.5, 0.2, 0.1))
    np.testing.assert_allclose(cov, cov.T)
    assert np.linalg.eigvalsh(cov).min() > 0


def test_delta_form_passes_through() -> None:
    odo = Odometry(dx_m=0.1, dy_m=0.0, dtheta_rad=0.05)
    delta, cov = odometry_increment(odo, OdometryNoise())
    np.testing.assert_array_equal(delta, [0.1, 0.0, 0.05])
    assert np.all(np.diag(cov) > 0)
