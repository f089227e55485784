"""The full `gpc` method on a fleet with unknown start frames.

Regressions: iSAM2 used to stop with IndeterminateLinearSystem after merges whose inter-agent
factors were all down-weighted; and on this very run the front-end used to merge on a wrong,
self-consistent hypothesis from repeated rooms (RMSE 0.46 m), before matches had to be
verified against time and ranges (`gpc_server/frontend/verification.py`)."""

from __future__ import annotations

import numpy as np
import pytest

from gpc_server.config import GPCConfig
from gpc_server.datasets import load_dataset
from gpc_server.methods import run_method
from gpc_server.metrics import rmse_m


@pytest.mark.slow  # about 10-20 s: a 1200-packet replay with the learned front-end
def test_gpc_merges_four_unknown_frames_on_true_hypotheses_only() -> None:
    cfg = GPCConfig()
    run = load_dataset("sim:agents=4,steps=300,known_start=first,seed=1001", cfg)
    res = run_method("gpc", run, cfg)
    truth = run.truth_trajectories()
    assert set(res.estimates) == set(truth)
    for agent, traj in res.estimates.items():
        np.testing.assert_array_equal(traj.stamps_s, truth[agent].stamps_s)
        assert np.all(np.isfinite(traj.xyt))
    assert set(res.stats["merge_state"].values()) == {"merged"}
    per_agent = rmse_m(res.estimates, truth).per_agent_m
    assert all(v is not None and v < 0.2 for v in per_agent.values()), per_agent
    fe = res.stats["frontend"]
    assert fe["verify_verified"] >= 1 and fe["emitted"] >= 3
    # per agent pair, the same counts: they add up to the fleet's
    pairs = fe["pairs"]
    assert sum(p.get("calibrations", 0) for p in pairs.values()) == fe["calibrations"]
    assert sum(p.get("verify_verified", 0) for p in pairs.values()) == fe["verify_verified"]
    assert all(a < b for a, b in (k.split("-") for k in pairs))


@pytest.mark.slow  # about 8-12 s: a 600-packet outdoor replay with the learned front-end
def test_gpc_merges_an_outdoor_agent_seen_from_7_to_10_m_by_the_range_ring_search() -> None:
    """Outdoors the two agents stay 7.2-10.1 m apart (beyond the learned search's ~5 m reach):
    the range ring search (`wide_search.py`) finds matches, verification passes them, and they
    merge the unknown agent (measured: before the graph's range-only alignment would, which
    alone gives a1 0.055 m, with the ring 0.048 m)."""
    cfg = GPCConfig()
    run = load_dataset("sim:world=outdoor,agents=2,steps=300,known_start=first,seed=5042", cfg)
    truth = run.truth_trajectories()
    res = run_method("gpc", run, cfg)
    assert res.stats["merge_state"] == {"a0": "merged", "a1": "merged"}
    fe = res.stats["frontend"]
    assert fe["ring_matched"] >= 3 and fe["pairs"]["a0-a1"]["verify_verified"] == 1
    per_agent = rmse_m(res.estimates, truth).per_agent_m
    assert all(v is not None and v < 0.1 for v in per_agent.values()), per_agent


@pytest.mark.slow  # about 10 s each: an 1800-packet radio replay with the learned front-end
@pytest.mark.parametrize("per_pair", [False, True])
def test_gpc_merges_a_radio_fleet_on_agreeing_range_fits(per_pair: bool) -> None:
    """Radio agents share no view. With one range buffer for all frame pairs
    (`graph.range_buffer_per_frame_pair` off, the graph until session 21) no frame pair
    collects enough ranges, and the front-end's frame hypotheses merge them on the gates and
    `min_agreeing_without_scans` agreeing range fits (dev seed 2002, session 7: all six merged,
    worst agent 0.29 m; before, only the known-start agent). Per frame pair the graph's own
    range alignment merges them first."""
    cfg = GPCConfig.model_validate({"graph": {"range_buffer_per_frame_pair": per_pair}})
    run = load_dataset("sim:sensor=radio,agents=6,steps=300,known_start=first,seed=2002", cfg)
    truth = run.truth_trajectories()
    res = run_method("gpc", run, cfg)
    assert set(res.stats["merge_state"].values()) == {"merged"}
    fe = res.stats["frontend"]
    if not per_pair:
        assert fe["frame_emitted"] >= 2 and "frame_free" not in fe and "frame_support" not in fe
    per_agent = rmse_m(res.estimates, truth).per_agent_m
    assert all(v is not None and v < 0.5 for v in per_agent.values()), per_agent


@pytest.mark.slow  # 35 s alone, 85-133 s in `make test` on 2 cores: a 3600-packet lidar replay
def test_gpc_merges_an_agent_whose_ranges_fix_it_far_from_its_start() -> None:
    """Held-out lidar mixed 10003 (session 9): a1 shares no verified view and merges on ranges
    alone. Its fit's heading sigma is 0.042 rad and its translation sigma 0.33 m where it
    ranged, but 1.56 m at its start; the graph gated the latter until session 11 and left a1
    unmerged (2 of 3 reachable). Now the gate is where B ranged (`gating.point_sigma_m`)."""
    _assert_merged_within_half_a_metre("world=mixed", 10003, "a1", with_=("a0", "a5"))


@pytest.mark.slow  # 21 s alone, 85-133 s in `make test` on 2 cores: a 3600-packet lidar replay
def test_gpc_merges_an_agent_whose_range_names_the_world_agent_second() -> None:
    """Held-out lidar outdoor 13003 (session 11's unstudied miss): a4 ranges 19 m from the world
    agents a0 and a5 and stays near its own start. The graph fitted (start:a4, world) and, until
    session 12, gated the sigma where the world agents sit in a4's frame (1.2-1.6 m), not where
    a4 sits in the world (0.2-0.4 m), and a4 stayed unmerged (2 of 3 reachable)."""
    _assert_merged_within_half_a_metre("world=outdoor", 13003, "a4", with_=("a0", "a5"))


def _assert_merged_within_half_a_metre(
    world: str, seed: int, agent: str, with_: tuple[str, ...]
) -> None:
    """`gpc` on a 6-agent, 60 s lidar run: `agent` and `with_` end merged, `agent` within 0.5 m."""
    cfg = GPCConfig()
    run = load_dataset(f"sim:{world},agents=6,steps=600,known_start=first,seed={seed}", cfg)
    res = run_method("gpc", run, cfg)
    state = res.stats["merge_state"]
    assert {a for a, s in state.items() if s == "merged"} >= {agent, *with_}, state
    per_agent = rmse_m(res.estimates, run.truth_trajectories()).per_agent_m
    assert per_agent[agent] is not None and per_agent[agent] < 0.5, per_agent
