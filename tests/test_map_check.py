"""`gpc bench map-check`: is the estimate its graph's minimum, and the model true at the truth?"""

from __future__ import annotations

import subprocess
import sys

import pytest

from gpc_server.bench.map_check import map_check
from gpc_server.config import GPCConfig
from gpc_server.datasets import load_dataset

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
