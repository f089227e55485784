"""Snapshots of the iSAM2 graph methods through the FleetGraph journal.

A `FleetGraph` records every outermost public call (name and plain-data arguments); a snapshot
stores that journal instead of the iSAM2 object, and a restore re-issues the calls on a fresh
graph. Shown here: the rebuilt graph equals the recording one bit for bit (estimates, marginals,
counts), also after a raised call and a frame merge; a journal entry naming anything else is
refused; `odom-range`, `odom-range-icp` and `gpc` estimators restored from a snapshot and fed
the rest equal the never-stopped ones bit for bit, ICP included; and the session layer on a
real SQLite file restarts a graph fleet from its snapshot (replaying nothing) to the
never-stopped fleet's estimates, bit for bit.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from service_feeds import assert_same_graph, fed, restart_beside_never_stopped

from api.errors import GraphError, InputError
from gpc_server.config import GPCConfig
from gpc_server.datasets import load_dataset
from gpc_server.methods import make_estimator
from gpc_server.runlog import RunLog
from gpc_server.service.snapshot import NotSnapshotable, capture, restore
from graph.fleet_graph import FleetGraph
from graph.types import RelativePoseMeasurement


def _two_frames_that_merge() -> FleetGraph:
    """a anchored, b in its own frame; odometry, ranges, a refused call, relative poses."""
    rng = np.random.default_rng(7)
    g = FleetGraph()
    g.add_agent("a", np.zeros(3))
    g.add_agent("b", None)
    cov = np.diag([1e-4, 1e-4, 1e-5])
    true_b = np.array([2.0, 1.0, 0.3])  # b's start in a's (the world) frame
    for k in range(1, 61):
        stamp = 0.1 * k
        for agent in ("a", "b"):
            g.add_odometry(agent, stamp, np.array([0.05, 0.0, 0.01]) + rng.normal(0, 1e-3, 3), cov)
        if k % 5 == 0:
            g.add_range("a", "b", stamp, float(np.hypot(*true_b[:2])) + rng.normal(0, 0.05))
        g.update()
        if k % 20 == 0:
            g.latest_estimates()
    with pytest.raises(InputError):  # refused before any change: not journaled
        g.add_odometry("a", 1.0, np.zeros(3), cov)
    with pytest.raises(InputError):  # recorded as raised: replay must raise it again
        g.add_range("a", "a", 6.0, 2.0)
    for k in (10, 30, 50):
        T = true_b if k == 10 else true_b + rng.normal(0, 0.01, 3)
        m = RelativePoseMeasurement("a", "b", 0.1 * k, 0.1 * k, T, np.diag([1e-3, 1e-3, 1e-4]))
        g.add_relative_pose(m)
    g.update()
    return g


def test_a_graph_rebuilt_from_its_journal_is_the_same_graph() -> None:
    g = _two_frames_that_merge()
    journal = g.journal()
    assert journal[0][0] == "add_agent" and any(len(e) == 4 for e in journal)
    assert all(e[0] != "update" or e[1] == () for e in journal)
    assert g.merge_info("b").state == "merged" and g.counts()["merges"] == 1
    rebuilt = FleetGraph.from_journal(journal)
    assert_same_graph(rebuilt, g, ["a", "b"])
    # and both go on the same way
    for graph in (g, rebuilt):
        graph.add_odometry("a", 6.1, np.array([0.05, 0.0, 0.0]), np.eye(3) * 1e-4)
        graph.add_odometry("b", 6.1, np.array([0.05, 0.0, 0.0]), np.eye(3) * 1e-4)
        graph.add_range("a", "b", 6.1, 2.5)
    assert_same_graph(rebuilt, g, ["a", "b"])


def test_a_journal_entry_naming_anything_else_is_refused() -> None:
    for entry in (("_merge", (), None), ("__init__", (), None), ("journal", (), None)):
        with pytest.raises(GraphError, match="not a journaled"):
            FleetGraph.from_journal([entry])
    raised_then_fine = [("add_agent", ("a", np.zeros(3)), None, "raised")]
    with pytest.raises(GraphError, match="raised when recorded"):
        FleetGraph.from_journal(raised_then_fine)


# Methods with ICP, too, bit for bit: graph.scan_matching runs open3d's ICP on one thread. On
# several, its reductions summed in scheduling order, and CI once saw a restored `gpc` estimator
# 3e-9 (5e-4 relative) off the never-stopped one's covariances, over the 1e-6 m / 1e-6 relative
# tolerance this file then had for ICP methods.


def _without_timing(stats: dict[str, Any]) -> dict[str, Any]:
    """Stats less the front-end's busy seconds (`busy_s`, `frame_hypothesis_busy_s`):
    wall-clock times, not state."""
    out = dict(stats)
    if "frontend" in out:
        out["frontend"] = {k: v for k, v in out["frontend"].items() if not k.endswith("busy_s")}
    return out


def _restart_equals_never_stopped(method: str, run: RunLog, cut: int) -> tuple[Any, Any]:
    never_stopped = fed(method, run, cut)
    fresh = make_estimator(method, run.header.meta, GPCConfig())
    restarted = restore(fresh, capture(never_stopped))
    for p in run.packets[cut:]:
        never_stopped.ingest(p)
        restarted.ingest(p)
    want, got = never_stopped.trajectories(), restarted.trajectories()
    assert set(got) == set(want) == set(run.agents)
    for a, t in want.items():
        np.testing.assert_array_equal(got[a].xyt, t.xyt)
        np.testing.assert_array_equal(got[a].cov_xyt, t.cov_xyt)
        np.testing.assert_array_equal(got[a].stamps_s, t.stamps_s)
    assert _without_timing(restarted.stats()) == _without_timing(never_stopped.stats())
    return never_stopped, restarted


@pytest.mark.parametrize("method", ["odom-range", "odom-range-icp"])
def test_graph_methods_restored_then_fed_the_rest_equal_fed_everything(
    method: str, three_agent_fleet: RunLog
) -> None:
    half = len(three_agent_fleet.packets) // 2
    _restart_equals_never_stopped(method, three_agent_fleet, half)


@pytest.mark.slow  # about 30 s: the learned front-end runs on 1.5 runs of 1200 packets
def test_gpc_with_frontend_searches_restored_equals_never_stopped() -> None:
    """The run of tests/test_gpc_method.py (4 unknown frames that merge): the snapshot is taken
    while the front-end holds keyframes (torch latents), a search queue and pending evidence."""
    cfg = GPCConfig()
    run = load_dataset("sim:agents=4,steps=300,known_start=first,seed=1001", cfg)
    cut = len(run.packets) // 2
    half = fed("gpc", run, cut).stats()
    assert half["frontend"]["keyframes"] > 0 and half["frontend"].get("calibrations", 0) > 0
    never_stopped, _ = _restart_equals_never_stopped("gpc", run, cut)
    assert set(never_stopped.stats()["merge_state"].values()) == {"merged"}


def test_one_frontend_object_is_one_object_after_restore(three_agent_fleet: RunLog) -> None:
    """`GPCEstimator.frontend` is `GraphEstimator._frontend`; its model and callables are the
    fresh estimator's, not stored."""
    est = fed("gpc", three_agent_fleet, 30)
    blob = capture(est)
    doc = msgpack.unpackb(blob)
    assert "model" not in doc["attrs"]["_frontend"]["fields"]
    assert "__ref__" in doc["attrs"]["frontend"]
    # the calibrator is the fresh one's, but its generators' stream positions are stored
    generators = doc["attrs"]["_frontend"]["generators"]
    assert set(generators) == {"calibrator.generator", "calibrator.rng"}
    fresh: Any = make_estimator("gpc", three_agent_fleet.header.meta, GPCConfig())
    model = fresh.frontend.calibrator
    restored = restore(fresh, blob)
    assert restored.frontend is restored._frontend and restored.frontend.calibrator is model
    assert restored.frontend.frame_of.__self__ is restored  # bound to the restored estimator


def test_a_journal_that_does_not_replay_falls_back_with_the_reason(
    three_agent_fleet: RunLog,
) -> None:
    doc = msgpack.unpackb(capture(fed("odom-range", three_agent_fleet, 30)))
    journal = doc["attrs"]["_graph"]["journal"]
    journal.insert(1, journal[0])  # the first agent registered twice
    fresh = make_estimator("odom-range", three_agent_fleet.header.meta, GPCConfig())
    with pytest.raises(NotSnapshotable, match="journal does not replay.*already registered"):
        restore(fresh, msgpack.packb(doc, use_bin_type=True))


def _snapshot_steps(
    run: RunLog, cfg: GPCConfig | None = None
) -> tuple[Any, dict[str, Any], list[dict[str, Any]]]:
    """An odom-range estimator fed 30 packets, its snapshot as plain data, and the encoded
    StepPackets of its graph's journal (each a `{"__dc__", "fields"}` node, edited in place)."""
    est = fed("odom-range", run, 30, cfg)
    doc = msgpack.unpackb(capture(est))
    steps = [
        e["__tuple__"][1]["__tuple__"][0]
        for e in doc["attrs"]["_graph"]["journal"]
        if e["__tuple__"][0] == "add_step"
    ]
    return est, doc, steps


def test_a_snapshot_step_whose_arrays_do_not_fit_is_refused_before_it_reaches_compiled_code(
    three_agent_fleet: RunLog,
) -> None:
    """`FleetGraph.add_step` hands its packets' arrays to compiled code unchecked: a snapshot
    must not smuggle in arrays that StepPackets did not check (here odometry flattened)."""
    est, doc, steps = _snapshot_steps(three_agent_fleet)
    steps = [step for step in steps if step["fields"]["odometry"]["shape"][0] > 0]
    assert steps and steps[0]["__dc__"] == "graph.types:StepPackets"
    odometry = steps[0]["fields"]["odometry"]
    odometry["shape"] = [int(np.prod(odometry["shape"]))]
    fresh = make_estimator("odom-range", three_agent_fleet.header.meta, GPCConfig())
    with pytest.raises(NotSnapshotable, match=r"does not decode.*odometry must be \(k, 12\)"):
        restore(fresh, msgpack.packb(doc, use_bin_type=True))


def test_a_snapshot_written_before_the_steps_carried_fit_values_restores_the_same(
    three_agent_fleet: RunLog,
) -> None:
    """Snapshots before session 28 store StepPackets without `fit_range_m` and
    `fit_range_sigma_m`: such steps restore with the fits reading the ranges themselves, which
    is what those graphs did, and the restored estimator is the captured one."""
    est, doc, steps = _snapshot_steps(three_agent_fleet)
    ranged = [step for step in steps if step["fields"]["range_m"]["shape"][0] > 0]
    assert ranged
    assert any("fit_range_m" in step["fields"] for step in steps)  # combined two-way ranges
    for step in steps:
        for name in ("fit_range_m", "fit_range_sigma_m"):
            step["fields"].pop(name, None)
    fresh = make_estimator("odom-range", three_agent_fleet.header.meta, GPCConfig())
    restore(fresh, msgpack.packb(doc, use_bin_type=True))
    restored = [e[1][0] for e in fresh._graph.journal() if e[0] == "add_step"]
    assert sum(len(p.range_m) for p in restored) > 0
    for packets in restored:
        np.testing.assert_array_equal(packets.fit_range_m, packets.range_m)
    for a, t in est.trajectories().items():
        np.testing.assert_array_equal(fresh.trajectories()[a].xyt, t.xyt)


def test_steps_whose_fits_read_their_ranges_store_the_range_arrays_once(
    three_agent_fleet: RunLog,
) -> None:
    """With `fusion.two_way_ranges=first` the fits read the committed ranges: the StepPackets
    share the arrays, the snapshot stores them once, and the restored steps share them again."""
    cfg = GPCConfig.model_validate({"fusion": {"two_way_ranges": "first"}})
    est, doc, steps = _snapshot_steps(three_agent_fleet, cfg)
    live = [e[1][0] for e in est._graph.journal() if e[0] == "add_step"]
    assert sum(len(p.range_m) for p in live) > 0
    assert all(p.fit_range_m is p.range_m for p in live)
    assert steps and all("fit_range_m" not in s["fields"] for s in steps)
    assert all("fit_range_sigma_m" not in s["fields"] and "range_m" in s["fields"] for s in steps)
    fresh = make_estimator("odom-range", three_agent_fleet.header.meta, cfg)
    restore(fresh, msgpack.packb(doc, use_bin_type=True))
    restored = [e[1][0] for e in fresh._graph.journal() if e[0] == "add_step"]
    assert len(restored) == len(live)
    for packets in restored:
        assert packets.fit_range_m is packets.range_m
        assert packets.fit_range_sigma_m is packets.range_sigma_m
    # combined two-way ranges keep their own fit values (the first direction's)
    _, _, combined = _snapshot_steps(three_agent_fleet)
    assert any("fit_range_m" in s["fields"] for s in combined)
    for a, t in est.trajectories().items():
        np.testing.assert_array_equal(fresh.trajectories()[a].xyt, t.xyt)


@pytest.mark.parametrize("method", ["odom-range-icp"])
def test_a_graph_fleet_restarts_from_its_snapshot_to_the_never_stopped_estimates(
    tmp_path: Path, three_agent_fleet: RunLog, method: str
) -> None:
    """Session layer, real SQLite file: fleet R stops after 60 packets (a clean stop snapshots)
    and restarts from the snapshot; fleet N, fed the same batches, never stops."""
    run, cut = three_agent_fleet, 60
    cfg = GPCConfig.model_validate({"server": {"snapshot_every": 25}})
    f, got, want = restart_beside_never_stopped(cfg, tmp_path, method, run, cut)
    assert f["not_snapshotable"] is None
    assert f["restored_from"] == cut + len(run.agents)  # nothing replayed
    for a in run.agents:
        np.testing.assert_array_equal(got[a]["stamps_s"], want[a]["stamps_s"])
        np.testing.assert_array_equal(got[a]["xyt"], want[a]["xyt"])
        np.testing.assert_array_equal(got[a]["cov_xyt"], want[a]["cov_xyt"])


def test_the_graph_of_an_icp_fleet_rebuilt_from_its_journal_is_the_live_graph_bit_for_bit(
    three_agent_fleet: RunLog,
) -> None:
    """No ICP runs in the rebuild (its outcomes are in the journal), so here equality is exact;
    readouts replay in full (the poses each stamp's scans read)."""
    est = fed("odom-range-icp", three_agent_fleet, len(three_agent_fleet.packets))
    journal = est._graph.journal()
    assert {"latest_poses", "add_step", "update"} <= {e[0] for e in journal}
    rebuilt = FleetGraph.from_journal(journal, est._graph.config)
    assert [e[0] for e in rebuilt.journal()] == [e[0] for e in journal]
    assert_same_graph(rebuilt, est._graph, list(three_agent_fleet.agents))
