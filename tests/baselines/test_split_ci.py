"""Split covariance intersection (`common.split_ci_update`), the update the decentralised
baselines use for a neighbour's re-sent estimate: it stays consistent when the same correlated
information arrives again and again, where the plain EKF update grows overconfident."""

from __future__ import annotations

import numpy as np
import pytest

from gpc_server.methods.baselines.common import ekf_update, split_ci_update

H = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def test_without_a_correlated_part_it_is_the_ekf_update() -> None:
    rng = np.random.default_rng(0)
    a = rng.normal(size=(3, 3))
    p = a @ a.T + np.eye(3)
    x, res, r = rng.normal(size=3), rng.normal(size=2), np.diag([0.3, 0.2])
    x_e, p_e, _ = ekf_update(x, p, res, H, r)
    x_s, p_s, p_ind, ok = split_ci_update(x, p, p.copy(), res, H, r)
    assert ok
    np.testing.assert_allclose(x_s, x_e, atol=1e-12)
    np.testing.assert_allclose(p_s, p_e, atol=1e-12)
    np.testing.assert_allclose(p_ind, p_e, atol=1e-12)  # all of it stays independent


def _fuse_the_same_broadcast(update: str, seed: int, times: int = 10) -> float:
    """NEES (3 dof) of a pose after fusing one neighbour's position estimate `times` times, as
    a decentralised filter that hears the same broadcast at every stamp does."""
    rng = np.random.default_rng(seed)
    p0 = np.diag([1.0, 1.0, 0.1])
    r_nb = np.diag([0.5, 0.5])  # the neighbour's covariance: its error is the same each time
    nees = []
    for _ in range(250):
        x = rng.multivariate_normal(np.zeros(3), p0)  # truth 0: x is the error
        p, p_ind = p0.copy(), p0.copy()
        e_nb = rng.multivariate_normal(np.zeros(2), r_nb)
        for _ in range(times):
            res = e_nb - x[:2]
            if update == "ekf":
                x, p, _ = ekf_update(x, p, res, H, r_nb)
            else:
                x, p, p_ind, _ = split_ci_update(x, p, p_ind, res, H, np.zeros((2, 2)), r_nb)
        nees.append(float(x @ np.linalg.solve(p, x)))
    return float(np.mean(nees))


@pytest.mark.parametrize("seed", [0, 1])
def test_re_fusing_the_same_estimate_stays_consistent(seed: int) -> None:
    assert _fuse_the_same_broadcast("ekf", seed) > 6.0  # overconfident: 3 is consistent
    assert _fuse_the_same_broadcast("split-ci", seed) < 3.3
