"""Snapshots of the iSAM2 graph methods through rebases (graph/graph_state.py).

Every `graph.rebase_every_factors` new factors the live FleetGraph rebuilds itself, with a fresh
iSAM2, from its own state as plain data; a snapshot stores that state and the journal since.
Shown here: a graph rebuilt from the state and the journal is the live graph bit for bit (with
pending cross-frame ranges and a merge among the calls); estimators restored from a snapshot
and fed the rest equal the never-stopped ones; a rebase moves the estimate by less than a few
millimetres (it changes how iSAM2 was built, not the problem); a graph with a factor that has no
plain form (RSSI, a Python closure) keeps its whole journal and still restores; and the session
layer on a real SQLite file restarts a rebased fleet from its snapshot to the never-stopped
estimates; a rebasing fleet fed over HTTP ends where `replay` with the same config ends.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from fastapi.testclient import TestClient
from service_feeds import (
    assert_same_graph,
    new_fleet,
    post,
    restart_beside_never_stopped,
    trajectories,
)

from api.app import create_app
from gpc_server.config import GPCConfig
from gpc_server.datasets import load_dataset
from gpc_server.methods import make_estimator
from gpc_server.runlog import RunLog
from gpc_server.service.snapshot import capture, restore
from graph import factors, graph_state
from graph.config import GraphConfig
from graph.fleet_graph import FleetGraph

# small, so that the 123-packet test fleets rebase several times
REBASING = GPCConfig.model_validate({"graph": {"rebase_every_factors": 12}})


def _fed(method: str, run: RunLog, n: int, cfg: GPCConfig = REBASING) -> Any:
    est = make_estimator(method, run.header.meta, cfg)
    for spec in run.header.agents:
        est.add_agent(spec)
    for p in run.packets[:n]:
        est.ingest(p)
    return est


@pytest.fixture(scope="module")
def unknown_frames() -> RunLog:
    """3 agents (603 packets), 2 in their own frames: ranges are buffered, then both frames
    merge by range alignment at packet 467 (the second fits the ranges the first pooled; until
    session 11 it waited until packet 557). Until session 21, with one 64-range buffer for the
    three frame pairs, that buffer was full from packet 500 and the merges came at 527; the
    overflow's round trip through a state is tested in tests/graph/test_fleet_graph.py."""
    return load_dataset("sim:agents=3,steps=200,known_start=first,seed=2", GPCConfig())


def test_a_rebased_graph_rebuilt_from_state_and_journal_is_the_live_graph(
    unknown_frames: RunLog,
) -> None:
    est = _fed("odom-range", unknown_frames, len(unknown_frames.packets) // 2)
    live = est._graph
    base = live.base_state()
    assert base is not None and live.counts()["factors"] > 3 * 12  # rebased more than once
    rebuilt = FleetGraph.from_state(base, live.journal(), live.config)
    assert_same_graph(rebuilt, live)


@pytest.mark.parametrize(
    "method", ["odom-range", pytest.param("odom-range-icp", marks=pytest.mark.slow)]
)
def test_estimators_restored_from_a_rebased_snapshot_equal_the_never_stopped(
    unknown_frames: RunLog, method: str
) -> None:
    run = unknown_frames
    for cut in (400, 460):  # ranges buffered, both merges after the cut
        never_stopped = _fed(method, run, cut)
        assert never_stopped._graph.base_state() is not None
        assert never_stopped._graph._pending_ranges
        blob = capture(never_stopped)
        doc = msgpack.unpackb(blob)
        assert doc["attrs"]["_graph"]["base"] is not None
        restarted = restore(make_estimator(method, run.header.meta, REBASING), blob)
        assert_same_graph(restarted._graph, never_stopped._graph)
        for p in run.packets[cut:]:
            never_stopped.ingest(p)
            restarted.ingest(p)
        want, got = never_stopped.trajectories(), restarted.trajectories()
        assert set(got) == set(want) == set(run.agents)
        for a, t in want.items():
            np.testing.assert_array_equal(got[a].stamps_s, t.stamps_s)
            if method == "odom-range":
                np.testing.assert_array_equal(got[a].xyt, t.xyt)
                np.testing.assert_array_equal(got[a].cov_xyt, t.cov_xyt)
            else:  # ICP runs again after the restore: open3d's threaded sums (~1e-8 m seen)
                np.testing.assert_allclose(got[a].xyt, t.xyt, rtol=0, atol=1e-6)
        assert restarted.stats() == never_stopped.stats()
        merged = set(never_stopped.stats()["merge_state"].values())
        assert merged == {"merged"}, merged


def test_a_rebase_changes_the_estimate_by_millimetres_only(unknown_frames: RunLog) -> None:
    never = GPCConfig.model_validate({"graph": {"rebase_every_factors": None}})
    plain = _fed("odom-range", unknown_frames, len(unknown_frames.packets), never)
    rebased = _fed("odom-range", unknown_frames, len(unknown_frames.packets))
    assert plain._graph.base_state() is None and rebased._graph.base_state() is not None
    want, got = plain.trajectories(), rebased.trajectories()
    worst = max(float(np.abs(got[a].xyt[:, :2] - want[a].xyt[:, :2]).max()) for a in want)
    assert worst < 5e-3, worst


@pytest.mark.parametrize("registered", [True, False])
def test_a_graph_with_rssi_rebases_and_one_with_an_unregistered_closure_keeps_its_journal(
    registered: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    if not registered:  # a CustomFactor built outside a @plain_factor builder
        monkeypatch.setattr(factors, "rssi_factor", factors.rssi_factor.__wrapped__)  # type: ignore[attr-defined]
    g = FleetGraph(GraphConfig(rebase_every_factors=4))
    g.add_agent("a", np.zeros(3))
    cov = np.diag([1e-4, 1e-4, 1e-5])
    for k in range(1, 80):
        g.add_odometry("a", 0.1 * k, np.array([0.1, 0.0, 0.02]), cov)
        if k == 40:
            assert g.base_state() is not None  # rebased on the odometry factors
        if k >= 40 and k % 5 == 0:
            g.add_rssi(
                "a",
                0.1 * k,
                np.array([3.0, 1.0]),
                -50.0,
                sigma_db=4.0,
                tx_power_dbm=-40.0,
                path_loss_exponent=2.0,
            )
        g.update()
    status = g.rebase_status()
    rssi_calls = [e for e in g.journal() if e[0] == "add_rssi"]
    if registered:
        assert status["rebases"] and status["rebase_blocked"] is None
        assert len(rssi_calls) < 3  # the others are in the base now, as specs
        assert len(g.base_state()["custom"]) >= 6  # type: ignore[index]
    else:
        assert not status["rebases"] and "CustomFactor" in status["rebase_blocked"]
        assert len(rssi_calls) == 8  # the journal since the last base
    base = g.base_state()
    assert base is not None
    assert_same_graph(FleetGraph.from_state(base, g.journal(), g.config), g)


def test_a_rebased_fleet_restarts_from_its_snapshot_to_the_never_stopped_estimates(
    tmp_path: Path, unknown_frames: RunLog
) -> None:
    """Session layer, real SQLite file, `odom-range`: fleet R stops after `cut` packets (a clean
    stop snapshots) and restarts from the snapshot; fleet N, fed the same batches, never stops."""
    run, cut = unknown_frames, len(unknown_frames.packets) // 2
    cfg = REBASING.model_copy(
        update={"server": REBASING.server.model_copy(update={"snapshot_every": 50})}
    )
    f, got, want = restart_beside_never_stopped(cfg, tmp_path, "odom-range", run, cut)
    assert f["not_snapshotable"] is None
    assert f["restored_from"] == cut + len(run.agents)  # nothing replayed
    assert f["graph_rebase"]["rebases"] is True
    assert f["graph_rebase"]["rebase_blocked"] is None
    assert f["graph_rebase"]["base_records"] > 0
    for a in run.agents:
        assert got[a]["stamps_s"] == want[a]["stamps_s"]
        assert got[a]["xyt"] == want[a]["xyt"]
        assert got[a]["cov_xyt"] == want[a]["cov_xyt"]


@pytest.mark.slow  # 29 s / 43 s on the loaded 2-core machine
@pytest.mark.parametrize("method", ["odom-range", "odom-range-icp"])
def test_a_rebasing_fleet_fed_over_http_ends_where_replay_ends(
    tmp_path: Path, unknown_frames: RunLog, method: str
) -> None:
    """Rebases are the estimator's, not the service's: `replay` with the same config rebases at
    the same points, so the fleet (fed in batches, read in between) ends at its estimates."""
    from gpc_server.replay import replay

    run = unknown_frames
    with TestClient(create_app(REBASING, data_dir=tmp_path)) as app:
        fid, auth = new_fleet(app, method, run)
        for start in range(0, len(run.packets), 97):
            post(app, fid, auth, run.packets[start : start + 97])
        got = trajectories(app, fid, auth, run)
    expected = replay(run, method, REBASING).result.estimates
    for a, traj in expected.items():
        np.testing.assert_array_equal(got[a]["stamps_s"], traj.stamps_s)
        np.testing.assert_allclose(got[a]["xyt"], traj.xyt, rtol=0, atol=1e-9)


# real-data-like runs whose graphs hold CustomFactors (range-bearings, landmark ranges, RSSI);
# the data directory as tests/datasets/conftest.py finds it
DATA_DIR = Path(
    os.environ.get("GPC_DATA_DIR", Path(__file__).resolve().parents[3] / "shared" / "data")
)
CUSTOM_RUNS = {
    "mrclam": ("mrclam:6,duration=15", {}),  # robot and landmark range-bearings
    "tiers": ("cora:tiers,count=120", {}),  # landmark (UWB anchor) ranges
    "radio": ("sim:sensor=radio,agents=3,steps=80,known_start=all,seed=1", {"use_map": True}),
}
CUSTOM_BUILDERS = {
    "mrclam": {"landmark_range_bearing_factor"},  # robot range-bearings are gtsam's own type
    "tiers": {"landmark_range_factor"},
    "radio": {"rssi_scan_factor"},
}


@pytest.mark.parametrize("case", sorted(CUSTOM_RUNS))
def test_a_rebasing_graph_with_custom_factors_restores_bit_for_bit(case: str) -> None:
    name, fusion = CUSTOM_RUNS[case]
    cfg = GPCConfig.model_validate(
        {"graph": {"rebase_every_factors": 40}, "fusion": fusion, "data_dir": DATA_DIR}
    )
    run = load_dataset(name, cfg)
    cut = len(run.packets) * 2 // 3
    never_stopped = _fed("odom-range", run, cut, cfg)
    graph = never_stopped._graph
    assert graph.rebase_status()["rebases"], graph.rebase_status()
    base = graph.base_state()
    assert base is not None
    assert {c[2].rpartition(".")[2] for c in base["custom"]} == CUSTOM_BUILDERS[case]
    blob = capture(never_stopped)
    assert len(msgpack.unpackb(blob)["attrs"]["_graph"]["journal"]) < cut // 2  # only a tail
    restarted = restore(make_estimator("odom-range", run.header.meta, cfg), blob)
    assert_same_graph(restarted._graph, graph)
    for p in run.packets[cut:]:
        never_stopped.ingest(p)
        restarted.ingest(p)
    want, got = never_stopped.trajectories(), restarted.trajectories()
    for a, t in want.items():
        np.testing.assert_array_equal(got[a].xyt, t.xyt)
        np.testing.assert_array_equal(got[a].cov_xyt, t.cov_xyt)
    assert restarted.stats() == never_stopped.stats()
    assert restarted._graph.rebase_status() == never_stopped._graph.rebase_status()


def test_the_fleet_status_says_whether_its_graph_rebases_and_why_it_stopped(
    tmp_path: Path, unknown_frames: RunLog, monkeypatch: pytest.MonkeyPatch
) -> None:
    run = unknown_frames
    with TestClient(create_app(REBASING, data_dir=tmp_path)) as app:
        fid, auth = new_fleet(app, "dead-reckoning", run)
        assert app.get(f"/v1/fleets/{fid}", headers=auth).json()["graph_rebase"] is None
        fid, auth = new_fleet(app, "odom-range", run)
        f = app.get(f"/v1/fleets/{fid}", headers=auth).json()
        assert f["graph_rebase"] == {"rebases": True, "rebase_blocked": None, "base_records": 0}
        post(app, fid, auth, run.packets[:100])
        f = app.get(f"/v1/fleets/{fid}", headers=auth).json()
        assert f["graph_rebase"]["rebases"] and f["graph_rebase"]["base_records"] > 0

        def refuse(graph: FleetGraph) -> None:  # a factor without a plain form, say
            raise graph_state.GraphStateError("a TestFactor has no plain form")

        monkeypatch.setattr(graph_state, "export_state", refuse)
        post(app, fid, auth, run.packets[100:200])
        f = app.get(f"/v1/fleets/{fid}", headers=auth).json()
        assert f["graph_rebase"]["rebases"] is False
        assert f["graph_rebase"]["rebase_blocked"] == (
            "GraphStateError: a TestFactor has no plain form"
        )
