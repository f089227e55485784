"""Helpers shared by the snapshot and journal tests (a uniquely named module, not conftest)."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
from fastapi.testclient import TestClient

from api.app import create_app
from gpc_server.config import GPCConfig
from gpc_server.methods import make_estimator
from gpc_server.runlog import RunLog
from graph.fleet_graph import FleetGraph


def fed(method: str, run: RunLog, n: int, cfg: GPCConfig | None = None) -> Any:
    """A fresh estimator of `method` with the run's agents, fed its first `n` packets."""
    est = make_estimator(method, run.header.meta, cfg or GPCConfig())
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


def new_fleet(app: TestClient, method: str, run: RunLog) -> tuple[str, dict[str, str]]:
    """Create a fleet of `method` with the run's meta and agents; its id and bearer header."""
    admin = {"Authorization": f"Bearer {app.app.state.service.admin_token}"}  # type: ignore[attr-defined]
    meta = run.header.meta.model_dump(mode="json")
    r = app.post("/v1/fleets", json={"method": method, "meta": meta}, headers=admin)
    assert r.status_code == 201, r.text
    fid, auth = r.json()["fleet_id"], {"Authorization": f"Bearer {r.json()['token']}"}
    for spec in run.header.agents:
        r = app.post(f"/v1/fleets/{fid}/agents", json=spec.model_dump(mode="json"), headers=auth)
        assert r.status_code == 201, r.text
    return fid, auth


def post(app: TestClient, fid: str, auth: dict[str, str], packets: list[Any]) -> None:
    """POST `packets` in one request and wait until they are applied."""
    doc = {"packets": [p.model_dump(mode="json", exclude_none=True) for p in packets]}
    r = app.post(f"/v1/fleets/{fid}/measurements?wait=true", json=doc, headers=auth)
    assert r.status_code == 200, r.text


def trajectories(app: TestClient, fid: str, auth: dict[str, str], run: RunLog) -> dict[str, Any]:
    """Every agent's trajectory document, by agent id."""
    out = {}
    for a in run.agents:
        r = app.get(f"/v1/fleets/{fid}/agents/{a}/trajectory", headers=auth)
        assert r.status_code == 200, r.text
        out[a] = r.json()
    return out


def restart_beside_never_stopped(
    cfg: GPCConfig, data_dir: Path, method: str, run: RunLog, cut: int
) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """Session layer on real SQLite files: fleet R gets `run`'s first `cut` packets, the app
    stops (a clean stop snapshots), a new app restarts it and feeds the rest; fleet N, fed the
    same batches, never stops. Returns R's fleet status once its rebuild is done (read after the
    rest is applied: the rebuild runs on the fleet's worker, so a status read at start-up may
    race it), R's and N's trajectories."""
    with TestClient(create_app(cfg, data_dir=data_dir / "r")) as app:
        fid, auth = new_fleet(app, method, run)
        post(app, fid, auth, run.packets[:cut])
    with TestClient(create_app(cfg, data_dir=data_dir / "r")) as app:
        post(app, fid, auth, run.packets[cut:])  # waits: applied after the rebuild finished
        status = app.get(f"/v1/fleets/{fid}", headers=auth).json()
        got = trajectories(app, fid, auth, run)
    with TestClient(create_app(cfg, data_dir=data_dir / "n")) as app:
        fid, auth = new_fleet(app, method, run)
        post(app, fid, auth, run.packets[:cut])
        post(app, fid, auth, run.packets[cut:])
        want = trajectories(app, fid, auth, run)
    return status, got, want
