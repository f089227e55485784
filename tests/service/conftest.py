"""Fixtures of the service tests: a tiny seeded fleet, a real uvicorn subprocess on 127.0.0.1
with its SQLite store in tmp_path, and an in-process app for the 4xx paths."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from api.app import create_app
from api.server import ServerProcess
from gpc_server.config import GPCConfig, SimConfig
from gpc_server.runlog import RunLog
from gpc_server.sim import simulate


@pytest.fixture(scope="session")
def graph_method() -> str:
    """The graph method without front-end (odometry, ranges, ICP scan matching): `gpc` is the
    server default, but these compare against `gpc replay` and restart many times, and the
    front-end's torch inference would only add time."""
    return "odom-range-icp"


@pytest.fixture(scope="session")
def three_agent_fleet() -> RunLog:
    """3 agents, 40 steps of lidar2d indoors (123 packets)."""
    return simulate(SimConfig(agents=3, steps=40, seed=3, threads=1))


@pytest.fixture(scope="session")
def live_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    """`gpc serve` on a free port of 127.0.0.1, its store a real SQLite file in tmp."""
    # its default method is the fast one, so fleets the fuzzer creates cost little
    env = {"GPC_SERVER__METHOD": "odom-range-icp"}
    server = ServerProcess(tmp_path_factory.mktemp("store"), env=env)
    server.start()
    yield server
    server.stop()


@pytest.fixture
def small_limits_config() -> GPCConfig:
    return GPCConfig.model_validate(
        {"server": {"max_body_bytes": 64_000, "queue_max_packets": 50, "reorder_window": 4}}
    )


@pytest.fixture
def app_client(tmp_path: Path, small_limits_config: GPCConfig) -> Iterator[TestClient]:
    with TestClient(create_app(small_limits_config, data_dir=tmp_path)) as client:
        yield client


@pytest.fixture
def admin_headers(app_client: TestClient) -> dict[str, str]:
    """The app's admin token (generated at start: the config sets none) as a bearer header."""
    return {"Authorization": f"Bearer {app_client.app.state.service.admin_token}"}  # type: ignore[attr-defined]


@pytest.fixture
def fleet(
    app_client: TestClient, three_agent_fleet: RunLog, admin_headers: dict[str, str]
) -> tuple[str, dict[str, str]]:
    """A dead-reckoning fleet (the 4xx paths do not depend on the method) with the three agents
    registered: (fleet_id, auth headers)."""
    meta = three_agent_fleet.header.meta.model_dump(mode="json")
    r = app_client.post(
        "/v1/fleets", json={"method": "dead-reckoning", "meta": meta}, headers=admin_headers
    )
    assert r.status_code == 201, r.text
    fid, headers = r.json()["fleet_id"], {"Authorization": f"Bearer {r.json()['token']}"}
    for spec in three_agent_fleet.header.agents:
        r = app_client.post(
            f"/v1/fleets/{fid}/agents", json=spec.model_dump(mode="json"), headers=headers
        )
        assert r.status_code == 201, r.text
    return fid, headers
