"""A fleet with no world reference is anchored at its first agent's start (`fusion.world_anchor`,
`gpc_server/methods/graph_method.py`): a change of frame, nothing else."""

from __future__ import annotations

import numpy as np
import pytest

from api.errors import InputError
from api.schemas import Pose2D
from gpc_server import se2
from gpc_server.config import GPCConfig, SimConfig
from gpc_server.methods import make_estimator, run_method
from gpc_server.replay import replay
from gpc_server.runlog import RunLog, RunMeta
from gpc_server.sim import simulate


def _sim(known_start: str) -> RunLog:
    """The simulator's run, a0's start (where known) at the graph's prior (`graph.prior_sigma_*`,
    which the anchor of a fleet without start poses takes), not the simulator's 1 mm / 1 mrad."""
    return simulate(
        SimConfig(
            agents=3,
            steps=300,
            seed=1001,
            known_start=known_start,
            threads=1,
            start_sigma_xy_m=None,
            start_sigma_theta_rad=None,
        )
    )


@pytest.fixture(scope="module")
def runs() -> dict[str, RunLog]:
    return {k: _sim(k) for k in ("first", "none")}


def test_a_fleet_without_start_poses_is_the_known_start_fleet_in_its_first_agents_frame(
    runs: dict[str, RunLog],
) -> None:
    """Same packets; a0's start known (first) or not (none). Anchored at a0's start, the
    estimate is the known-start one seen from a0's true start, and so are its metrics."""
    first, none = runs["first"], runs["none"]
    assert none.packets == first.packets
    assert all(a.start_pose is None for a in none.header.agents)
    res_first = replay(first, "odom-range", GPCConfig())
    res_none = replay(none, "odom-range", GPCConfig())
    stats = res_none.result.stats
    assert stats["world_anchor"] == {"agent": "a0", "stamp_s": none.packets[0].stamp_s}
    assert res_first.result.stats["world_anchor"] is None
    assert set(stats["merge_state"].values()) == {"merged"}
    assert stats["merge_state"] == res_first.result.stats["merge_state"]
    sp = first.header.agents[0].start_pose
    assert sp is not None
    T_w_a0 = np.array([sp.x, sp.y, sp.theta])
    for agent, est in res_none.result.estimates.items():
        seen_from_world = se2.compose(T_w_a0, est.xyt)
        known = res_first.result.estimates[agent].xyt
        np.testing.assert_allclose(seen_from_world[:, :2], known[:, :2], atol=1e-6)
    assert res_none.metrics is not None and res_first.metrics is not None
    assert res_none.metrics.rmse.rmse_m == pytest.approx(res_first.metrics.rmse.rmse_m, abs=1e-6)
    assert res_none.metrics.rmse.rmse_m < 0.5  # scored against the truth, not against itself


def test_start_poses_mode_leaves_a_fleet_without_them_unmerged(runs: dict[str, RunLog]) -> None:
    cfg = GPCConfig(fusion={"world_anchor": "start_poses"})
    stats = run_method("odom-range", runs["none"], cfg).stats
    assert stats["world_anchor"] is None
    assert set(stats["merge_state"].values()) == {"unmerged"}


def _started(run: RunLog, cfg: GPCConfig, meta: RunMeta | None = None):  # type: ignore[no-untyped-def]
    """An odom-range estimator that has applied the first 40 packets of `run`'s a0 and a1."""
    est = make_estimator("odom-range", meta or run.header.meta, cfg)
    for spec in run.header.agents[:2]:
        est.add_agent(spec)
    packets = [p for p in run.packets if p.agent_id in ("a0", "a1")]
    for p in packets[:40]:
        est.ingest(p)
    return est, run, packets


def test_a_start_pose_after_the_first_agent_anchored_the_world_is_refused_and_nothing_is_lost(
    runs: dict[str, RunLog],
) -> None:
    est, run, packets = _started(runs["none"], GPCConfig())
    assert est.stats()["world_anchor"]["agent"] == "a0"
    late = run.header.agents[2].model_copy(update={"start_pose": Pose2D(x=1.0, y=2.0, theta=0.0)})
    with pytest.raises(InputError, match=r"after the fleet's first packet.*'a0'.*world_anchor"):
        est.add_agent(late)
    for p in packets[40:]:
        est.ingest(p)
    traj = est.trajectories()
    assert set(traj) == {"a0", "a1"}
    assert len(traj["a0"]) == sum(p.agent_id == "a0" for p in packets)
    # read in a0's frame when asked for
    est, _, _ = _started(run, GPCConfig(fusion={"world_anchor": "first_agent"}))
    est.add_agent(late)


def test_the_anchor_is_decided_at_the_first_packet_not_when_its_stamp_is_applied(
    runs: dict[str, RunLog],
) -> None:
    """One packet ingested and still buffered (a1 has not reached its stamp): the fleet is
    anchored already, so a start pose is refused; registered before that packet, it is the world
    reference and nothing is anchored."""
    run = runs["none"]
    late = run.header.agents[2].model_copy(update={"start_pose": Pose2D(x=1.0, y=2.0, theta=0.0)})
    est = make_estimator("odom-range", run.header.meta, GPCConfig())
    for spec in run.header.agents[:2]:
        est.add_agent(spec)
    est.ingest(run.packets[0])
    assert est.stats()["world_anchor"] is None  # not applied yet
    with pytest.raises(InputError, match="after the fleet's first packet"):
        est.add_agent(late)
    est = make_estimator("odom-range", run.header.meta, GPCConfig())
    for spec in [*run.header.agents[:2], late]:
        est.add_agent(spec)
    for p in run.packets[:40]:
        est.ingest(p)
    assert est.stats()["world_anchor"] is None


def test_known_landmarks_are_a_world_reference_so_auto_does_not_anchor(
    runs: dict[str, RunLog],
) -> None:
    run = runs["none"]
    meta = run.header.meta.model_copy(update={"landmarks_xy_m": {"L1": (1.0, 2.0)}})
    est, _, _ = _started(run, GPCConfig(), meta)
    assert est.stats()["world_anchor"] is None


def test_stored_scans_follow_their_agent_into_the_frame_it_merges_into(
    runs: dict[str, RunLog],
) -> None:
    """After a merge the proximity search of ICP loops (`fusion.icp_radius_m`) compares stored
    scans with poses of the frame merged into, so the merged agents' scans must move there too.
    Until session 14 they kept their old frame's coordinates, tens of metres away, unless
    `icp_refresh_every` was set; found because the anchored fleet then differed from the
    known-start one (lidar indoor 17002 with `gpc`: 1.059 vs 0.266 m)."""
    run = runs["first"]
    est = make_estimator("odom-range-icp", run.header.meta, GPCConfig())
    for spec in run.header.agents:
        est.add_agent(spec)
    for p in run.packets:
        est.ingest(p)
    trajectories = est.trajectories()
    assert est.stats()["merge_state"] == {"a0": "merged", "a1": "merged", "a2": "merged"}
    for agent in ("a1", "a2"):
        traj = trajectories[agent]
        scans = est._agent_scans[agent]  # noqa: SLF001 - the stored scans are the subject
        assert scans
        for sc in scans:
            k = int(np.argmin(np.abs(traj.stamps_s - sc.stamp_s)))
            assert np.hypot(*(sc.xyt_at_store[:2] - traj.xyt[k, :2])) < 1.0, (agent, sc.stamp_s)
