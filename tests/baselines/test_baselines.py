"""The paper's eight comparison methods on a tiny simulated fleet: they run, are deterministic,
give positive-definite covariances, never need ground truth, and the cooperative ones beat
dead reckoning when odometry is poor and ranges are good."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from api.schemas import OdometryNoise
from gpc_server.config import GPCConfig, SimConfig
from gpc_server.methods import METHODS, run_method
from gpc_server.methods.baselines import PAPER_NAMES
from gpc_server.metrics import evaluate
from gpc_server.runlog import RunLog
from gpc_server.sim import simulate

BASELINES = list(PAPER_NAMES.values())


@pytest.fixture(scope="module")
def two_sensor_runs() -> dict[str, RunLog]:
    """3 agents, 60 steps, indoors (always in range), once with lidar2d and once with radio."""
    return {
        s: simulate(SimConfig(agents=3, steps=60, seed=3, sensor=s, threads=1))
        for s in ("lidar2d", "radio")
    }


@pytest.fixture(scope="module")
def drifting_odometry_runs() -> list[RunLog]:
    """Poor odometry (20 % of speed, 0.1 rad/s floor) and exact-ish ranges: cooperation pays.

    Three seeds: on seed 5 alone 3DMA-GNSS-DCL's filter reads 0.326 m against dead reckoning's
    0.308 since the simulator's starts are declared exact (1 mm; 0.296 m with the graph's 1 cm),
    0.187 / 0.209 m against 0.377 / 0.530 on seeds 6 and 7 (session 25)."""
    noisy = OdometryNoise(v_frac=0.2, omega_frac=0.2, v_floor_mps=0.05, omega_floor_radps=0.1)
    return [
        simulate(
            SimConfig(
                agents=4, steps=150, seed=seed, odometry_noise=noisy, range_sigma_m=0.05, threads=1
            )
        )
        for seed in (5, 6, 7)
    ]


def _mean_rmse_m(method: str, runs: list[RunLog]) -> float:
    rmses = []
    for run in runs:
        m = evaluate(run_method(method, run, GPCConfig()).estimates, run.truth_trajectories())
        assert m.rmse.rmse_m is not None
        rmses.append(m.rmse.rmse_m)
    return float(np.mean(rmses))


def test_every_paper_baseline_is_registered() -> None:
    assert len(BASELINES) == 8
    assert set(BASELINES) <= set(METHODS)


@pytest.mark.parametrize("sensor", ["lidar2d", "radio"])
@pytest.mark.parametrize("method", BASELINES)
def test_runs_deterministic_with_positive_definite_covariances(
    method: str, sensor: str, two_sensor_runs: dict[str, RunLog]
) -> None:
    run = two_sensor_runs[sensor]
    blind = dataclasses.replace(run, truth=[])  # estimators never see ground truth
    first = run_method(method, blind, GPCConfig()).estimates
    second = run_method(method, run, GPCConfig()).estimates
    assert set(first) == set(run.agents)
    for agent, traj in first.items():
        assert len(traj) == 61 and traj.frame == "world"
        np.testing.assert_array_equal(traj.xyt, second[agent].xyt)
        assert traj.cov_xyt is not None
        assert np.all(np.linalg.eigvalsh(traj.cov_xyt) > 0)
    m = evaluate(first, run.truth_trajectories())
    assert m.rmse.rmse_m is not None and m.rmse.rmse_m < 2.0
    assert m.nees.nees_mean is not None and np.isfinite(m.nees.nees_mean)


@pytest.mark.parametrize(
    "method", ["uwb-cl", "vio-uwb-clsr", "mas-rdi", "si-lot", "3dma-gnss-dcl", "cdc-cl"]
)
def test_cooperative_ranging_beats_dead_reckoning(
    method: str, drifting_odometry_runs: list[RunLog]
) -> None:
    dr = _mean_rmse_m("dead-reckoning", drifting_odometry_runs)
    assert _mean_rmse_m(method, drifting_odometry_runs) <= dr * 1.02


def test_unknown_start_agents_stay_in_their_own_frame() -> None:
    run = simulate(SimConfig(agents=3, steps=20, seed=2, known_start="first", threads=1))
    for method in ("uwb-cl", "si-lot", "vio-uwb-clsr"):
        est = run_method(method, run, GPCConfig()).estimates
        assert est["a0"].frame == "world" and est["a1"].frame == "start:a1"
