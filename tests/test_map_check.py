"""`gpc bench map-check`: is the estimate its graph's minimum, and the model true at the truth?"""

from __future__ import annotations

import subprocess
import sys

import gtsam
import numpy as np
import pytest

from gpc_server.bench.map_check import check_graph, map_check
from gpc_server.config import GPCConfig
from gpc_server.datasets import load_dataset
from gpc_server.trajectory import Trajectory
from graph.fleet_graph import FleetGraph
from graph.types import RelativePoseMeasurement

SPEC = "sim:world=indoor,sensor=radio,agents=3,steps=200,known_start=first,seed=1"


def test_a_converged_graph_is_its_factors_one_minimum_and_its_noise_models_hold() -> None:
    """odom-range on a seeded radio run: batch LM from iSAM2's estimate and from the truth (in
    the run's world frame) land on one minimum, below the truth's chi-square; the simulator's
    range noise is the declared one (about 1 per dimension at the truth) and a one-packet wheel
    factor reads about 2, the rank of its twist covariance."""
    cfg = GPCConfig()
    out = map_check(load_dataset(SPEC, cfg), cfg, "odom-range")
    assert out["merged"] == ["a0", "a1", "a2"] and out["keyframes"] > 400
    isam, lm, lm_truth = out["isam2"], out["lm_from_isam2"], out["lm_from_truth"]
    # what LM minimises is the objective (robust kernels in; this run has none: chi2 equal)
    assert lm["objective"] <= isam["objective"] + 0.01
    assert lm_truth["objective"] == pytest.approx(lm["objective"], rel=1e-4)
    assert lm["chi2"] == pytest.approx(lm["objective"], rel=1e-9)
    assert lm_truth["aligned_keyframe_rmse_m"] == pytest.approx(
        lm["aligned_keyframe_rmse_m"], abs=1e-4
    )
    assert out["objective_at_truth"] > lm["objective"]  # the minimum is below any other point
    kinds = out["chi2_per_dim_at_truth"]
    # the truth sits in the estimate's world frame: a0's registered start prior holds there
    assert kinds["prior"]["factors"] == 1 and kinds["prior"]["per_dim"] < 1.0
    assert kinds["range"]["dims"] > 400 and 0.8 < kinds["range"]["per_dim"] < 1.3
    one_packet = out["odometry_chi2_by_packets"]["1"]
    assert one_packet["factors"] > 400 and 1.7 < one_packet["per_factor"] < 2.3


def test_the_chi_squares_read_a_robust_factor_without_its_kernel() -> None:
    """Two agents driving straight from their true starts, exact odometry, one relative pose
    0.25 m off (whitened 2.5, inside the graph's gate): at the truth its Gaussian chi-square is
    all of `chi2_at_truth` and its kind's share, while what LM minimises (Cauchy kernel, width 2
    sigmas) reads it far lower."""
    graph = FleetGraph()
    stamps_s = np.arange(31) * 0.1
    truth = {
        a: np.column_stack([stamps_s, np.full_like(stamps_s, y), np.zeros_like(stamps_s)])
        for a, y in (("a", 0.0), ("b", 1.0))
    }
    for a, xyt in truth.items():
        graph.add_agent(a, xyt[0])
    for stamp_s in stamps_s[1:]:
        for a in truth:
            graph.add_odometry(a, float(stamp_s), np.array([0.1, 0.0, 0.0]), np.eye(3) * 1e-4)
    T_a_b = gtsam.Pose2(*truth["a"][30]).between(gtsam.Pose2(*truth["b"][30]))
    off = T_a_b.compose(gtsam.Pose2(0.25, 0.0, 0.0))
    measured = RelativePoseMeasurement(
        agent_a="a",
        agent_b="b",
        stamp_a_s=3.0,
        stamp_b_s=3.0,
        T_a_b_xyt=np.array([off.x(), off.y(), off.theta()]),
        cov_xyt=np.diag([0.01, 0.01, 0.003]),
        provenance="test",
    )
    assert graph.add_relative_pose(measured) == "committed"
    fleet = {a: Trajectory(stamps_s, xyt, None, "world") for a, xyt in truth.items()}
    out = check_graph(graph, fleet, 0.1)
    kinds = out["chi2_per_dim_at_truth"]
    relative = kinds["relative_pose"]
    assert kinds["odometry"]["per_dim"] == pytest.approx(0.0, abs=1e-9)
    assert relative["per_dim"] * relative["dims"] == pytest.approx(out["chi2_at_truth"], abs=0.02)
    assert out["chi2_at_truth"] == pytest.approx(6.25, abs=0.05)
    assert out["objective_at_truth"] < 0.7 * out["chi2_at_truth"]


def test_map_check_refuses_a_method_without_a_graph() -> None:
    bad = subprocess.run(
        [
            sys.executable,
            "-m",
            "gpc_server.cli",
            "bench",
            "map-check",
            "--method",
            "dead-reckoning",
            "--dataset",
            "sim:agents=2,steps=20,seed=1",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert bad.returncode == 2 and "has no fleet graph: name a graph method" in bad.stderr
