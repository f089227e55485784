"""The Kummerle relation metric: exact on a perfect estimate, and the CLI on the Intel log."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from api.errors import DatasetError
from gpc_server import se2
from gpc_server.config import GPCConfig
from gpc_server.evaluation.relations import evaluate_relations, relation_errors
from gpc_server.trajectory import Trajectory


def test_relations_name_takes_only_the_source_option(tmp_path) -> None:
    cfg = GPCConfig(data_dir=tmp_path)
    with pytest.raises(DatasetError, match="source"):
        evaluate_relations("intel,split=4", "dead-reckoning", 1, cfg)  # split is --split
    (tmp_path / "intel").mkdir()
    with pytest.raises(DatasetError, match="source=bag"):
        evaluate_relations("intel,source=bag", "dead-reckoning", 1, cfg)


def test_perfect_estimate_scores_zero_and_a_known_offset_scores_it() -> None:
    rng = np.random.default_rng(3)
    xyt = np.cumsum(rng.normal(0, 0.2, (50, 3)), axis=0)
    stamps = np.arange(50) * 0.1
    est = {"robot": Trajectory(stamps_s=stamps, xyt=xyt)}
    keys = [("robot", float(s)) for s in stamps]
    a, b = rng.integers(0, 50, 30), rng.integers(0, 50, 30)
    truth = se2.between(xyt[a], xyt[b])
    exact = relation_errors(est, keys, a, b, truth)
    assert np.abs(exact.trans_err_m).max() < 1e-12
    assert exact.to_json()["relations_used"] == 30
    shifted = truth.copy()
    shifted[:, 0] += 0.1  # every relation 10 cm off along its own x
    assert relation_errors(est, keys, a, b, shifted).trans_err_m == pytest.approx(0.1, abs=1e-9)


def test_relations_across_unmerged_frames_are_counted_not_scored() -> None:
    stamps = np.arange(3) * 0.1
    est = {
        "r0": Trajectory(stamps_s=stamps, xyt=np.zeros((3, 3))),
        "r1": Trajectory(stamps_s=stamps, xyt=np.zeros((3, 3)), frame="start:r1"),
    }
    keys = [("r0", 0.0), ("r0", 0.1), ("r1", 0.0)]
    res = relation_errors(est, keys, np.array([0, 0]), np.array([1, 2]), np.zeros((2, 3)))
    assert res.to_json()["relations_used"] == 1
    assert res.unscored == 1
    by_pair = res.to_json()["by_pair"]
    assert by_pair["r0"]["scored"] == 1 and by_pair["r0"]["trans_err_mean_m"] == 0.0
    assert by_pair["r0-r1"] == {
        "relations": 1,
        "scored": 0,
        "trans_err_mean_m": None,
        "trans_err_max_m": None,
        "rot_err_mean_deg": None,
    }


def test_by_pair_finds_the_one_bent_agent() -> None:
    """Three agents in one frame; every relation that touches r2 is 0.5 m off: by_pair puts the
    error on r2 and its pairs, and the pairs' relations add up to the whole."""
    rng = np.random.default_rng(5)
    stamps = np.arange(20) * 0.1
    est = {
        a: Trajectory(stamps_s=stamps, xyt=np.cumsum(rng.normal(0, 0.2, (20, 3)), axis=0))
        for a in ("r0", "r1", "r2")
    }
    keys = [(a, float(s)) for a in ("r0", "r1", "r2") for s in stamps]
    xyt = np.array([est[a].xyt[i] for a in ("r0", "r1", "r2") for i in range(20)])
    a, b = rng.integers(0, 60, 200), rng.integers(0, 60, 200)
    truth = se2.between(xyt[a], xyt[b])
    bent = np.array(
        [(keys[i][0] == "r2") != (keys[j][0] == "r2") for i, j in zip(a, b, strict=True)]
    )
    truth[bent, 0] += 0.5
    by_pair = relation_errors(est, keys, a, b, truth).to_json()["by_pair"]
    assert sum(p["relations"] for p in by_pair.values()) == 200
    for name, p in by_pair.items():
        off = "r2" in name and name != "r2"
        assert p["trans_err_mean_m"] == pytest.approx(0.5 if off else 0.0, abs=1e-9), name


def test_gpc_eval_relations_on_the_intel_log() -> None:
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "gpc_server.cli",
            "eval",
            "relations",
            "--dataset",
            "carmen:intel",
            "--method",
            "dead-reckoning",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    m = json.loads(out.stdout)
    assert m["relations_used"] == 2984
    for key in ("trans_err_mean_m", "trans_err_std_m", "rot_err_mean_deg", "rot_err_std_deg"):
        assert m[key] > 0
