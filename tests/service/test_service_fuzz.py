"""schemathesis against the served OpenAPI schema: a bounded run, no 5xx."""

from __future__ import annotations

from api.loadtest import fuzz
from api.server import ServerProcess
from gpc_server.runlog import RunLog


def test_schemathesis_finds_no_server_error(
    live_server: ServerProcess, three_agent_fleet: RunLog, graph_method: str
) -> None:
    res = fuzz(
        live_server.url,
        three_agent_fleet,
        cases=150,
        time_limit_s=40,
        method=graph_method,
        admin_token=live_server.admin_token,
    )
    assert res.cases >= 100, res.to_json()
    assert res.server_errors == [], res.to_json()
    assert {200, 401, 404, 422} <= set(res.by_status), res.to_json()
