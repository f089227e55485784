"""Helpers shared by the snapshot and journal tests (a uniquely named module, not conftest)."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

from gpc_server.config import GPCConfig
from gpc_server.methods import make_estimator
from gpc_server.runlog import RunLog
from graph.fleet_graph import FleetGraph


def fed(method: str, run: RunLog, n: int) -> Any:
    """A fresh estimator of `method` with the run's agents, fed its first `n` packets."""
    est = make_estimator(method, run.header.meta, GPCConfig())
    for spec in run.header.agents:
        est.add_agent(spec)
    for p in run.packets[:n]:
        est.ingest(p)
    return est


def assert_same_graph(
    got: FleetGraph, want: FleetGraph, agents: Iterable[str] | None = None
) -> None:
    """Two FleetGraphs agree bit for bit: latest estimates and covariances, trajectories,
    keyframe covariances and merge states of `agents` (default: all, and the same set), counts
    and rejections."""
    est_got, est_want = got.latest_estimates(), want.latest_estimates()
    if agents is None:
        assert set(est_got) == set(est_want)
        agents = list(est_want)
    for a in agents:
        np.testing.assert_array_equal(est_got[a].xyt, est_want[a].xyt)
        np.testing.assert_array_equal(est_got[a].cov_xyt, est_want[a].cov_xyt)
        np.testing.assert_array_equal(got.trajectory(a).xyt, want.trajectory(a).xyt)
        np.testing.assert_array_equal(got.keyframe_covariances(a), want.keyframe_covariances(a))
        assert got.merge_info(a) == want.merge_info(a)
    assert got.counts() == want.counts()
    assert got.rejections == want.rejections
