"""Estimator snapshots: a restart from one reaches exactly the estimates of never stopping.

The codec round trip on each snapshot-able method (state after N packets, restored into a fresh
estimator, fed the rest == fed everything), the explicit refusal for methods with other GTSAM state,
the decoder's refusals, and a SIGKILLed real `gpc serve` on a real SQLite file that restarts
from the snapshot and replays only the events after it.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from fastapi.testclient import TestClient
from service_feeds import fed

from api.app import create_app
from api.client import GPCClient
from api.server import ServerProcess
from gpc_server.config import GPCConfig, SimConfig
from gpc_server.methods import make_estimator
from gpc_server.replay import replay
from gpc_server.runlog import RunLog
from gpc_server.service.snapshot import NotSnapshotable, capture, restore
from gpc_server.sim import simulate

SNAPSHOTABLE = [
    "dead-reckoning",
    "3dma-gnss-dcl",
    "cdc-cl",
    "mas-rdi",
    "ms-ae-cl",
    "si-lot",
    "uwb-cl",
    "odom-range",  # the iSAM2 graph methods: as the graph's journal (test_service_journal.py)
    "odom-range-icp",
    "laser-slam",  # its scan odometry is plain data too
]
REPLAY_ONLY = ["ccm-slam", "vio-uwb-clsr"]


def _restored_equals_never_stopped(
    method: str, run: RunLog, cfg: GPCConfig | None = None
) -> dict[str, Any]:
    """State after half the packets, restored into a fresh estimator and fed the rest, is the
    estimator fed everything, bit for bit, stats included; returns those stats."""
    half = len(run.packets) // 2
    never_stopped = fed(method, run, half, cfg)
    blob = capture(never_stopped)
    restarted = restore(make_estimator(method, run.header.meta, cfg or GPCConfig()), blob)
    for p in run.packets[half:]:
        never_stopped.ingest(p)
        restarted.ingest(p)
    want, got = never_stopped.trajectories(), restarted.trajectories()
    assert set(got) == set(want) == set(run.agents)
    for a, t in want.items():
        np.testing.assert_array_equal(got[a].xyt, t.xyt)
        np.testing.assert_array_equal(got[a].cov_xyt, t.cov_xyt)
        np.testing.assert_array_equal(got[a].stamps_s, t.stamps_s)
    assert restarted.stats() == never_stopped.stats()
    return restarted.stats()


@pytest.mark.parametrize("method", SNAPSHOTABLE)
def test_restored_then_fed_the_rest_equals_fed_everything_bit_for_bit(
    method: str, three_agent_fleet: RunLog
) -> None:
    _restored_equals_never_stopped(method, three_agent_fleet)


@pytest.mark.parametrize("source", ["wheel", "scan-icp"])
@pytest.mark.parametrize("method", ["odom-range", "odom-range-icp"])
def test_either_odometry_source_restores_bit_for_bit(
    method: str, source: str, three_agent_fleet: RunLog
) -> None:
    """`fusion.odometry_source`: with `scan-icp` (the default) each agent's `ScanOdometry` (its
    local map and the map's prepared target) is plain data, so the snapshot holds it and the
    restarted fleet registers the later scans against the same map; `wheel` has none."""
    cfg = GPCConfig(fusion={"odometry_source": source})
    half = fed(method, three_agent_fleet, len(three_agent_fleet.packets) // 2, cfg)
    odometry = [log.scan_odometry for log in half._agents.values()]
    if source == "wheel":
        assert odometry == [None] * len(odometry)
    else:
        assert all(o is not None and o.matches > 0 for o in odometry)
        assert any(o is not None and o._target is not None for o in odometry)
    stats = _restored_equals_never_stopped(method, three_agent_fleet, cfg)
    assert (stats["counts"].get("odometry_scan_icp", 0) > 0) == (source == "scan-icp")


def test_kiss_icp_odometry_is_refused_and_says_why() -> None:
    """KISS-ICP's pipeline (`fusion.odometry_source=kiss-icp`, lidar3d) is not plain data."""
    run = simulate(SimConfig(agents=2, steps=6, seed=3, sensor="lidar3d", threads=1))
    est = fed("odom-range", run, 6, GPCConfig(fusion={"odometry_source": "kiss-icp"}))
    with pytest.raises(NotSnapshotable, match="not plain data"):
        capture(est)


def test_a_fleet_anchored_at_its_first_agent_restores_with_its_anchor(
    three_agent_fleet: RunLog,
) -> None:
    """No agent registered a start pose, so the world is a0's start (`fusion.world_anchor`):
    the snapshot keeps the anchor, and the restored fleet goes on in that frame."""
    agents = [a.without_start() for a in three_agent_fleet.header.agents]
    header = three_agent_fleet.header.model_copy(update={"agents": agents})
    stats = _restored_equals_never_stopped("odom-range", RunLog(header, three_agent_fleet.packets))
    assert stats["world_anchor"]["agent"] == "a0"
    assert stats["merge_state"]["a0"] == "merged"  # in the world: without the anchor, no one is


@pytest.mark.parametrize("method", REPLAY_ONLY)
def test_methods_with_gtsam_state_are_refused_and_say_why(
    method: str, three_agent_fleet: RunLog
) -> None:
    est = fed(method, three_agent_fleet, 6)
    with pytest.raises(NotSnapshotable, match="not plain data"):
        capture(est)


def test_the_decoder_builds_only_plain_data_and_gpc_types(three_agent_fleet: RunLog) -> None:
    fresh = make_estimator("dead-reckoning", three_agent_fleet.header.meta, GPCConfig())
    doc = msgpack.unpackb(capture(fed("dead-reckoning", three_agent_fleet, 9)))
    for evil in (
        {"__dc__": "os:system", "fields": {}},
        {"__pd__": "subprocess:Popen", "json": "{}"},
        {"__dc__": "gpc_server.service.snapshot:__builtins__", "fields": {}},
        {"__nd__": "|O", "shape": [1], "data": b"\0" * 8},
        {"__map__": "defaultdict", "default": "eval", "items": []},
    ):
        doc["attrs"]["_tracks"] = evil
        with pytest.raises(NotSnapshotable):
            restore(fresh, msgpack.packb(doc, use_bin_type=True))
    with pytest.raises(NotSnapshotable, match="extension"):
        restore(fresh, msgpack.packb(msgpack.ExtType(1, b"x")))
    doc["attrs"].pop("_tracks")
    with pytest.raises(NotSnapshotable, match="lacks"):
        restore(fresh, msgpack.packb(doc, use_bin_type=True))


def _push(url: str, admin: str, run: RunLog, method: str, n: int) -> tuple[str, str]:
    with GPCClient(url, admin_token=admin) as client:
        fleet = client.create_fleet(method=method, meta=run.header.meta.model_dump(mode="json"))
        client.register_agents(fleet.fleet_id, run.header.agents)
        client.post_packets(fleet.fleet_id, run.packets[:n], batch_size=20)
        client.wait_idle(fleet.fleet_id)
        assert client.token is not None
        return fleet.fleet_id, client.token


@pytest.mark.slow
def test_a_sigkilled_server_restarts_from_the_snapshot_and_ends_where_replay_ends(
    tmp_path: Path, three_agent_fleet: RunLog, graph_method: str
) -> None:
    run, cut, store = three_agent_fleet, 80, tmp_path / "store"
    server = ServerProcess(store, env={"GPC_SERVER__SNAPSHOT_EVERY": "20"})
    server.start()
    try:
        dr = _push(server.url, server.admin_token, run, "dead-reckoning", cut)
        graph = _push(server.url, server.admin_token, run, graph_method, 30)
        with GPCClient(server.url, token=dr[1]) as client:
            before = {a: client.trajectory(dr[0], a) for a in run.agents}
        with GPCClient(server.url, token=graph[1]) as client:
            graph_before = {a: client.trajectory(graph[0], a) for a in run.agents}
    finally:
        server.kill()
    # snapshots off (in-process app on the same SQLite file): the whole log, same estimates
    off = GPCConfig.model_validate({"server": {"snapshot_restore": False}})
    with TestClient(create_app(off, data_dir=store)) as app:
        auth = {"Authorization": f"Bearer {dr[1]}"}
        assert app.get(f"/v1/fleets/{dr[0]}", headers=auth).json()["restored_from"] is None
        for a, t in before.items():
            got = app.get(f"/v1/fleets/{dr[0]}/agents/{a}/trajectory", headers=auth).json()
            np.testing.assert_array_equal(np.asarray(got["xyt"]), np.asarray(t.xyt))
    server.start()  # a real uvicorn again, same store and admin token, snapshots on
    try:
        with GPCClient(server.url, token=dr[1]) as client:
            f = client.fleet(dr[0])
            assert f.restored_from is not None and 20 <= f.restored_from <= cut + 3
            assert f.not_snapshotable is None and f.applied == cut + 3
            client.post_packets(dr[0], run.packets[cut:])
            client.wait_idle(dr[0])
            want = replay(run, "dead-reckoning", GPCConfig()).result.estimates
            for a, t in want.items():
                got = client.trajectory(dr[0], a)
                np.testing.assert_array_equal(np.asarray(got.xyt), t.xyt)
                np.testing.assert_array_equal(np.asarray(got.cov_xyt), t.cov_xyt)
        with GPCClient(server.url, token=graph[1]) as client:
            g = client.fleet(graph[0])
            # the graph fleet, too, restarts from its snapshot (the FleetGraph journal)
            assert g.restored_from is not None and 20 <= g.restored_from <= 33
            assert g.not_snapshotable is None and g.applied == 33
            for a, t in graph_before.items():  # to 1e-6 m, as the crash trials hold a restart
                got = client.trajectory(graph[0], a)
                np.testing.assert_allclose(np.asarray(got.xyt), np.asarray(t.xyt), atol=1e-6)
                np.testing.assert_allclose(
                    np.asarray(got.cov_xyt), np.asarray(t.cov_xyt), rtol=1e-6, atol=1e-9
                )
    finally:
        server.stop()


def test_a_clean_stop_snapshots_and_another_config_ignores_the_snapshot(
    tmp_path: Path, three_agent_fleet: RunLog
) -> None:
    run = three_agent_fleet
    cfg = GPCConfig.model_validate({"server": {"snapshot_every": 10}})
    with TestClient(create_app(cfg, data_dir=tmp_path)) as app:
        admin = {"Authorization": f"Bearer {app.app.state.service.admin_token}"}  # type: ignore[attr-defined]
        r = app.post("/v1/fleets", json={"method": "dead-reckoning"}, headers=admin)
        fid, auth = r.json()["fleet_id"], {"Authorization": f"Bearer {r.json()['token']}"}
        for spec in run.header.agents:
            app.post(f"/v1/fleets/{fid}/agents", json=spec.model_dump(mode="json"), headers=auth)
        for part in (run.packets[:40], run.packets[40:45]):  # snapshots due at 10, 20, ... 40
            doc = {"packets": [p.model_dump(mode="json", exclude_none=True) for p in part]}
            url = f"/v1/fleets/{fid}/measurements?wait=true"
            assert app.post(url, json=doc, headers=auth).json()["applied"]
    # a clean stop snapshots the 48 events applied (3 agents + 45 packets): nothing to replay
    with TestClient(create_app(cfg, data_dir=tmp_path)) as app:
        # the fleet's worker thread restores it: wait for the rebuild to end (a read before it
        # ends finds restored_from None on a loaded machine, as a fresh-clone make test did)
        deadline = time.monotonic() + 30
        f = app.get(f"/v1/fleets/{fid}", headers=auth).json()
        while f["rebuilding"] and time.monotonic() < deadline:
            time.sleep(0.05)
            f = app.get(f"/v1/fleets/{fid}", headers=auth).json()
        assert not f["rebuilding"] and f["restored_from"] == 48
    other = GPCConfig.model_validate(
        {"server": {"snapshot_every": 10}, "graph": {"prior_sigma_xy_m": 0.5}}
    )
    with TestClient(create_app(other, data_dir=tmp_path)) as app:
        deadline = time.monotonic() + 30  # the replay runs in the fleet's worker thread
        f = app.get(f"/v1/fleets/{fid}", headers=auth).json()
        while f["applied"] < 48 and time.monotonic() < deadline:
            time.sleep(0.05)
            f = app.get(f"/v1/fleets/{fid}", headers=auth).json()
        assert f["restored_from"] is None and f["applied"] == 48
