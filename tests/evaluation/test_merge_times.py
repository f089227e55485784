"""Time to merge: read from the estimator's `stats()["merge_state"]` once per stamp group while
an episode is replayed, and reported in the merging table."""

from __future__ import annotations

from typing import Any

import pytest

from api.schemas import AgentSpec, MeasurementPacket
from gpc_server.config import GPCConfig, SimConfig
from gpc_server.evaluation.runner import (
    Episode,
    MethodSummary,
    run_polling_merges,
    score_episode,
    simulate_episode,
)
from gpc_server.evaluation.tables import merging_table
from gpc_server.methods import make_estimator
from gpc_server.sim import simulate
from gpc_server.trajectory import Trajectory


class _MergesAt:
    """Wraps a real estimator; says agent a1 is merged from `at_s` on (episode time)."""

    def __init__(self, inner: Any, at_s: float) -> None:
        self.inner, self.at_s, self.now, self.t0 = inner, at_s, 0.0, None

    def add_agent(self, spec: AgentSpec) -> None:
        self.inner.add_agent(spec)

    def ingest(self, packet: MeasurementPacket) -> None:
        self.t0 = packet.stamp_s if self.t0 is None else self.t0
        self.now = packet.stamp_s - self.t0
        self.inner.ingest(packet)

    def trajectories(self) -> dict[str, Trajectory]:
        return self.inner.trajectories()

    def stats(self) -> dict[str, Any]:
        merged = "merged" if self.now >= self.at_s else "unmerged"
        return {"merge_state": {"a0": "merged", "a1": merged}}


def test_merge_time_is_the_first_stamp_reported_merged() -> None:
    run = simulate(SimConfig(agents=2, steps=40, seed=1, known_start="first", threads=1))
    inner = make_estimator("dead-reckoning", run.header.meta, GPCConfig())
    _, merged_at = run_polling_merges(_MergesAt(inner, at_s=1.0), run)
    assert merged_at["a0"] == 0.0
    assert abs(merged_at["a1"] - 1.0) < 0.11  # polled once per 0.1 s stamp group


def test_methods_without_merge_state_report_no_merge_time() -> None:
    run = simulate(SimConfig(agents=3, steps=30, seed=1, known_start="first", threads=1))
    ep = Episode("indoor", "lidar2d", 1, "first")
    s = score_episode("uwb-cl", run, ep, GPCConfig())
    assert s.values["merge_time_s"] is None
    assert s.values["merged_unknown_frac"] == 0.0  # a1, a2 stay in their own frames
    summary = MethodSummary(
        "uwb-cl",
        "lidar2d",
        1,
        dict(s.values),
        {k: 0.0 for k in s.values},
        per_episode={k: [v] for k, v in s.values.items()},
    )
    row = merging_table({("uwb-cl", "lidar2d"): summary}, ["uwb-cl"], ["lidar2d"]).splitlines()[2]
    assert row.split("|")[5].strip() == "-"  # the mean-time-to-merge cell


def test_known_starts_have_no_unknown_frame_agents() -> None:
    run = simulate(SimConfig(agents=2, steps=10, seed=1, threads=1))
    s = score_episode("odom-range", run, Episode("indoor", "lidar2d", 1), GPCConfig())
    assert s.values["merged_unknown_frac"] is None and s.values["merge_time_s"] is None
    assert s.values["merged_frac"] == 1.0


@pytest.mark.slow
def test_gpc_reports_when_its_unknown_frame_agents_merge() -> None:
    """3 agents x 150 packets indoors, a1 and a2 in unknown frames: GPC's front-end merges
    them (15 s into the episode at commit time); the polled merge time lies inside it."""
    cfg = GPCConfig()
    ep = Episode("indoor", "lidar2d", 0, "first")
    run = simulate_episode(ep, cfg, agents=3, steps=150)
    s = score_episode("gpc", run, ep, cfg)
    assert s.values["merged_unknown_frac"] is not None and s.values["merged_unknown_frac"] > 0
    assert s.values["merge_time_s"] is not None and 0.0 < s.values["merge_time_s"] < 15.0
