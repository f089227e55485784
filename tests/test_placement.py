"""`gpc bench placement`: the best an agent's ranges and odometry can place it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from api.errors import InputError
from gpc_server.bench.placement import placement_bound
from gpc_server.config import GPCConfig
from gpc_server.datasets import load_dataset

SPEC = "sim:world=indoor,sensor=radio,agents=3,steps=200,known_start=first"


@pytest.fixture(scope="module")
def run():
    return load_dataset(f"{SPEC},seed=1", GPCConfig())


def test_more_ranges_place_an_agent_more_tightly(run) -> None:
    cfg = GPCConfig(fusion={"two_way_ranges": "first"})  # a stamp's second range is thinned
    every, graph_rate, merge_rate = (
        placement_bound(run, "a1", cfg, range_interval_s=s) for s in (0.0, None, 0.5)
    )
    # every range of the pair, either direction, within the span
    raw = sum(1 for p in run.packets for r in p.ranges if {p.agent_id, r.to_agent} == {"a0", "a1"})
    assert every.ranges == raw > graph_rate.ranges > merge_rate.ranges >= 3
    assert graph_rate.ranged_to == ("a0",)  # the known start, by default
    medians = [float(np.median(b.sigma_xy_m)) for b in (every, graph_rate, merge_rate)]
    assert medians[0] < medians[1] < medians[2]
    assert len(every.stamps_s) == len(every.sigma_xy_m) == len(every.error_xy_m)
    out = graph_rate.to_json()
    assert out["poses"] == len(graph_rate.stamps_s)
    assert out["gate_sigma_m"] == cfg.graph.range_merge_max_sigma_m
    assert out["sigma_xy_m"]["median"] == pytest.approx(medians[1], abs=1e-4)
    assert out["median_sigma_within_gate"] == (medians[1] <= out["gate_sigma_m"])
    # "combine" and the default "combine_after_fit" commit a stamp's two-way pair as one range
    # (`combine_two_way_ranges`): as many ranges as one direction at the graph's rate, the
    # information of both
    for two_way in ("combine", "combine_after_fit"):
        combined = placement_bound(run, "a1", GPCConfig(fusion={"two_way_ranges": two_way}))
        assert combined.ranges == graph_rate.ranges
        assert float(np.median(combined.sigma_xy_m)) < medians[1]
    assert GPCConfig().fusion.two_way_ranges == "combine_after_fit"


def test_bad_requests_say_what_to_name(run) -> None:
    cfg = GPCConfig()
    with pytest.raises(InputError, match="the run has a0, a1, a2"):
        placement_bound(run, "a9", cfg)
    with pytest.raises(InputError, match="--to a1"):
        placement_bound(run, "a1", cfg, ranged_to=("a1",))
    with pytest.raises(InputError, match="at least 3"):
        placement_bound(run, "a1", cfg, until_s=0.05)
    unknown = load_dataset(f"{SPEC.replace('first', 'none')},seed=1", cfg)
    with pytest.raises(InputError, match="--to"):
        placement_bound(unknown, "a1", cfg)


def test_the_cli_prints_the_bound(tmp_path: Path) -> None:
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "gpc_server.cli",
            "bench",
            "placement",
            "--agent",
            "a1",
            "--seed",
            "1",
            "--spec",
            SPEC.removeprefix("sim:"),
            "--json",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["agent"] == "a1" and out["ranged_to"] == ["a0"] and out["seed"] == 1
    assert set(out["sigma_xy_m"]) == {"start", "p10", "median", "p90", "end"}
    bad = subprocess.run(
        [sys.executable, "-m", "gpc_server.cli", "bench", "placement", "--agent", "zz", "--json"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert bad.returncode != 0 and "agent 'zz'" in bad.stderr


def test_the_graph_fit_of_an_unmerged_frame_reads_the_graphs_own_ranges() -> None:
    """`graph_frame_fit` (`gpc bench placement --graph-fit`): after 10 s a2 is still in its own
    frame with 101 ranges to the world. The drift-aware fit counts its dead reckoning, so it is
    less sure than the rigid fit of the same ranges, and its residuals match their covariance."""
    from gpc_server.bench.placement import graph_frame_fit

    cfg = GPCConfig()
    run = load_dataset(
        "sim:world=indoor,sensor=radio,agents=3,steps=100,known_start=first,seed=1", cfg
    )
    fit = graph_frame_fit(run, "a2", cfg)
    assert fit["frame"] == "start:a2" and fit["ranges"] == 101
    rigid, gls = fit["rigid"], fit["drift_aware"]
    assert gls["sigma_at_centroid_m"] > rigid["sigma_at_centroid_m"]
    assert gls["sigma_theta_rad"] > rigid["sigma_theta_rad"]
    assert 0.8 < gls["chi2_per_range"] < 1.25
    assert gls["error_at_centroid_m"] < 3 * gls["sigma_at_centroid_m"]
    # relative to a0's keyframe at the ranges' median stamp (5 s): on this run T is less
    # uncertain there than in the world, whose own uncertainty a0's poses share
    relative = fit["drift_aware_relative"]
    assert relative["reference"] == "a0 at 5.000 s" and relative["converged"]
    assert relative["sigma_at_centroid_m"] < gls["sigma_at_centroid_m"]
    assert relative["error_at_centroid_m"] < 3 * relative["sigma_at_centroid_m"]
    # after 5 s (--until-s) the graph holds half the ranges and knows the frame far less
    early = graph_frame_fit(run, "a2", cfg, until_s=5.0)
    assert early["ranges"] == 51
    assert early["drift_aware"]["sigma_at_centroid_m"] > 2 * gls["sigma_at_centroid_m"]
    # with no known start the world is a0's start: the truth is read in that frame too
    anchored = load_dataset(
        "sim:world=indoor,sensor=radio,agents=3,steps=100,known_start=none,seed=1", cfg
    )
    unknown = graph_frame_fit(anchored, "a2", cfg)["drift_aware"]
    assert unknown["converged"]
    assert unknown["error_at_centroid_m"] < 3 * unknown["sigma_at_centroid_m"]
    with pytest.raises(InputError, match="merged into the world"):
        graph_frame_fit(run, "a0", cfg)
    with pytest.raises(InputError, match="no fleet graph"):
        graph_frame_fit(run, "a2", cfg, method="dead-reckoning")
