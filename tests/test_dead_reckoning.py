"""Dead reckoning: exact on noiseless odometry, consistent covariance in Monte Carlo."""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from api.schemas import OdometryNoise
from gpc_server import se2
from gpc_server.config import GPCConfig, SimConfig
from gpc_server.methods import run_method
from gpc_server.sim import simulate

EXACT_START = GPCConfig(graph={"prior_sigma_xy_m": 1e-9, "prior_sigma_theta_rad": 1e-9})


def test_noiseless_odometry_reproduces_the_truth() -> None:
    quiet = OdometryNoise(v_frac=0, omega_frac=0, v_floor_mps=0, omega_floor_radps=0)
    run = simulate(SimConfig(agents=3, steps=200, seed=1, odometry_noise=quiet, threads=1))
    est = run_method("dead-reckoning", run, EXACT_START).estimates
    for agent, gt in run.truth_trajectories().items():
        np.testing.assert_allclose(est[agent].stamps_s, gt.stamps_s)
        err = se2.between(est[agent].xyt, gt.xyt)
        assert np.abs(err).max() < 1e-9


def test_covariance_is_consistent_over_monte_carlo_runs() -> None:
    """With control-independent noise, final-pose NEES over seeds is chi-square(3)."""
    flat = OdometryNoise(v_frac=0, omega_frac=0, v_floor_mps=0.05, omega_floor_radps=0.05)
    nees = []
    for seed in range(60):
        run = simulate(
            SimConfig(
                world="outdoor", agents=3, steps=100, seed=seed, odometry_noise=flat, threads=1
            )
        )
        est = run_method("dead-reckoning", run, EXACT_START).estimates
        for agent, gt in run.truth_trajectories().items():
            e = se2.log(se2.between(est[agent].xyt[-1], gt.xyt[-1]))
            nees.append(e @ np.linalg.solve(est[agent].cov_xyt[-1], e))
    n = len(nees)
    lo, hi = chi2.ppf([0.025, 0.975], 3 * n) / n
    assert lo < np.mean(nees) < hi


def test_unknown_start_is_reported_in_the_agents_own_frame() -> None:
    run = simulate(SimConfig(agents=3, steps=10, seed=2, known_start="first", threads=1))
    est = run_method("dead-reckoning", run, GPCConfig()).estimates
    assert est["a0"].frame == "world"
    assert est["a1"].frame == "start:a1"
    np.testing.assert_allclose(est["a2"].xyt[0], 0.0)
