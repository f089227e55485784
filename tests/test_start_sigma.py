"""An agent says how well it knows its start pose (`AgentSpec.start_sigma_*`), and every
method's first pose carries that covariance; the simulator declares its exact starts."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from api.schemas import AgentSpec, Pose2D
from gpc_server.config import GPCConfig, SimConfig
from gpc_server.methods import run_method
from gpc_server.metrics import evaluate
from gpc_server.runlog import RunLog
from gpc_server.sim import simulate

# the graph's own prior, far from what the agents below declare
CFG = GPCConfig(graph={"prior_sigma_xy_m": 0.2, "prior_sigma_theta_rad": 0.05})


def test_start_sigmas_without_a_start_pose_are_refused() -> None:
    base = simulate(SimConfig(agents=1, steps=1, seed=1, threads=1)).header.agents[0]
    spec = base.model_dump()
    spec.update(start_pose=None, start_sigma_xy_m=0.01, start_sigma_theta_rad=None)
    with pytest.raises(ValidationError, match="give start_pose too"):
        AgentSpec.model_validate(spec)
    with pytest.raises(ValidationError, match="greater than 0"):
        AgentSpec.model_validate(
            {**spec, "start_pose": Pose2D(x=0, y=0, theta=0), "start_sigma_xy_m": 0}
        )


def test_the_simulator_declares_its_known_starts_only() -> None:
    cfg = SimConfig(agents=3, steps=1, seed=1, known_start="first", threads=1)
    a0, a1, a2 = simulate(cfg).header.agents
    assert (a0.start_sigma_xy_m, a0.start_sigma_theta_rad) == (
        cfg.start_sigma_xy_m,
        cfg.start_sigma_theta_rad,
    )
    assert a1.start_sigma_xy_m is a2.start_sigma_theta_rad is None


def test_a_sim_option_of_none_declares_nothing() -> None:
    """`sim:...,start_sigma_xy_m=none`: a start measured by hand, the same packets."""
    from gpc_server.datasets import load_dataset

    spec = "sim:agents=2,steps=3,known_start=all,threads=1"
    plain = load_dataset(spec, GPCConfig())
    hand = load_dataset(f"{spec},start_sigma_xy_m=none,start_sigma_theta_rad=None", GPCConfig())
    assert all(a.start_pose is not None for a in hand.header.agents)
    assert {(a.start_sigma_xy_m, a.start_sigma_theta_rad) for a in plain.header.agents} == {
        (0.001, 0.001)
    }
    assert {(a.start_sigma_xy_m, a.start_sigma_theta_rad) for a in hand.header.agents} == {
        (None, None)
    }
    assert [p.model_dump_json() for p in hand.packets] == [
        p.model_dump_json() for p in plain.packets
    ]


def _declaring(cfg: SimConfig, sigma_xy_m: float | None, sigma_theta_rad: float | None) -> RunLog:
    """The same run with its known starts declared at these sigmas (None: declared nothing)."""
    return simulate(
        cfg.model_copy(
            update={"start_sigma_xy_m": sigma_xy_m, "start_sigma_theta_rad": sigma_theta_rad}
        )
    )


@pytest.mark.parametrize("method", ["odom-range", "dead-reckoning", "ccm-slam"])
def test_every_method_starts_from_the_declared_start_covariance(method: str) -> None:
    sim = SimConfig(agents=2, steps=5, seed=4, known_start="all", threads=1)
    declared = run_method(method, _declaring(sim, 0.003, 0.002), CFG).estimates
    one_sigma = run_method(method, _declaring(sim, 0.003, None), CFG).estimates
    default = run_method(method, _declaring(sim, None, None), CFG).estimates
    for agent in ("a0", "a1"):
        np.testing.assert_allclose(
            np.diag(declared[agent].cov_xyt[0]), [0.003**2, 0.003**2, 0.002**2], rtol=1e-3
        )
        # a sigma left out is the server's
        np.testing.assert_allclose(
            np.diag(one_sigma[agent].cov_xyt[0]), [0.003**2, 0.003**2, 0.05**2], rtol=1e-3
        )
        np.testing.assert_allclose(
            np.diag(default[agent].cov_xyt[0]), [0.2**2, 0.2**2, 0.05**2], rtol=1e-3
        )


def test_exact_starts_keep_the_ranges_from_turning_a_known_start_fleet() -> None:
    """Session 25's finding: at the graph's 1 cm / 10 mrad each agent can turn about its exact
    start, and the UWB ranges turn it, out of their noise. Declared exact, they cannot: seeds
    0-2 (4 agents, 200 steps, known starts, scan odometry) read 0.0085 / 0.0107 / 0.0084 m
    against 0.0198 / 0.0115 / 0.0144 m."""
    exact, hand = [], []
    for seed in (0, 1, 2):
        sim = SimConfig(
            world="indoor", agents=4, steps=200, seed=seed, known_start="all", threads=1
        )
        run = simulate(sim)
        truth = run.truth_trajectories()
        for out, r in ((exact, run), (hand, _declaring(sim, None, None))):
            m = evaluate(run_method("odom-range-icp", r, GPCConfig()).estimates, truth)
            assert m.rmse.rmse_m is not None
            out.append(m.rmse.rmse_m)
    assert np.mean(exact) < 0.8 * np.mean(hand)
