"""A simulated fleet pushed through HTTP ends where `replay` of the same run ends."""

from __future__ import annotations

import random

import numpy as np

from api.client import GPCClient
from api.server import ServerProcess
from gpc_server.config import GPCConfig
from gpc_server.replay import replay
from gpc_server.runlog import RunLog


def _assert_same_estimates(client: GPCClient, fleet_id: str, run: RunLog, method: str) -> None:
    expected = replay(run, method, GPCConfig()).result.estimates
    assert set(expected) == set(run.agents)
    for agent, traj in expected.items():
        got = client.trajectory(fleet_id, agent)
        np.testing.assert_array_equal(got.stamps_s, traj.stamps_s)
        np.testing.assert_allclose(np.asarray(got.xyt), traj.xyt, rtol=0, atol=1e-9)
        assert got.cov_xyt is not None and traj.cov_xyt is not None
        np.testing.assert_allclose(np.asarray(got.cov_xyt), traj.cov_xyt, rtol=1e-9, atol=1e-15)
        assert got.frame == traj.frame
    latest = client.poses(fleet_id).agents
    for agent, traj in expected.items():
        assert latest[agent].stamp == traj.stamps_s[-1]


def test_fleet_route_in_log_order_reaches_the_replay_estimates(
    live_server: ServerProcess, three_agent_fleet: RunLog, graph_method: str
) -> None:
    with GPCClient(live_server.url, admin_token=live_server.admin_token) as client:
        meta = three_agent_fleet.header.meta.model_dump(mode="json")
        fleet = client.create_fleet(method=graph_method, meta=meta)
        client.register_agents(fleet.fleet_id, three_agent_fleet.header.agents)
        acks = client.post_packets(fleet.fleet_id, three_agent_fleet.packets, batch_size=25)
        assert sum(a.accepted for a in acks) == len(three_agent_fleet.packets)
        again = client.post_packets(fleet.fleet_id, three_agent_fleet.packets[:30])
        assert again[0].duplicates == 30 and again[0].accepted == 0
        state = client.wait_idle(fleet.fleet_id)
        assert state.applied == len(three_agent_fleet.packets) + 3
        _assert_same_estimates(client, fleet.fleet_id, three_agent_fleet, fleet.method)


def test_per_agent_json_route_out_of_order_within_the_window_reaches_dead_reckoning(
    live_server: ServerProcess, three_agent_fleet: RunLog
) -> None:
    """Dead reckoning is independent per agent, so per-agent posts in any interleaving, each
    agent's packets shuffled within the out-of-order window, must give the replay result."""
    rng = random.Random(4)
    with GPCClient(live_server.url, admin_token=live_server.admin_token) as client:
        meta = three_agent_fleet.header.meta.model_dump(mode="json")
        fleet = client.create_fleet(method="dead-reckoning", meta=meta)
        client.register_agents(fleet.fleet_id, three_agent_fleet.header.agents)
        for agent in three_agent_fleet.agents:
            mine = [p for p in three_agent_fleet.packets if p.agent_id == agent]
            for start in range(0, len(mine), 4):  # shuffle inside blocks of 4 < window 8
                block = mine[start : start + 4]
                rng.shuffle(block)
                client.post_packets(
                    fleet.fleet_id, block, agent_id=agent, binary=False, batch_size=2
                )
        client.wait_idle(fleet.fleet_id)
        _assert_same_estimates(client, fleet.fleet_id, three_agent_fleet, "dead-reckoning")


def test_batch_upload_answers_what_replay_computes(
    live_server: ServerProcess, three_agent_fleet: RunLog
) -> None:
    import io

    from gpc_server.runlog import write_run_log

    buf = io.BytesIO()
    write_run_log(buf, three_agent_fleet)
    with GPCClient(live_server.url, admin_token=live_server.admin_token) as client:
        res = client.batch(buf.getvalue(), method="dead-reckoning")
    expected = replay(three_agent_fleet, "dead-reckoning", GPCConfig())
    assert res.metrics["rmse_m"] == expected.to_json()["rmse_m"]
    np.testing.assert_allclose(
        np.asarray(res.trajectories["a1"].xyt), expected.result.estimates["a1"].xyt, atol=1e-12
    )


def test_the_stream_sends_pose_updates(
    live_server: ServerProcess, three_agent_fleet: RunLog
) -> None:
    with GPCClient(live_server.url, admin_token=live_server.admin_token) as client:
        fleet = client.create_fleet(method="dead-reckoning")
        client.register_agents(fleet.fleet_id, three_agent_fleet.header.agents)
        client.post_packets(fleet.fleet_id, three_agent_fleet.packets[:9])
        client.wait_idle(fleet.fleet_id)
        events = list(client.follow(fleet.fleet_id, max_events=1, timeout_s=5))
        assert len(events) == 1 and set(events[0].agents) == {"a0", "a1", "a2"}
