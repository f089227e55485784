"""`gpc fleet create` and `gpc push` as a user runs them, against a real `gpc serve`."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from api.client import GPCClient
from api.server import ServerProcess
from gpc_server.runlog import RunLog, write_run_log

GPC = [sys.executable, "-m", "gpc_server.cli"]


def _gpc(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    clean = {
        k: v for k, v in os.environ.items() if k not in ("GPC_SERVER__ADMIN_TOKEN", "GPC_TRACEBACK")
    }
    return subprocess.run(
        [*GPC, *args], env={**clean, **(env or {})}, capture_output=True, text=True, timeout=300
    )


@pytest.mark.slow
def test_fleet_create_needs_the_admin_token_and_push_resumes_without_duplicates(
    tmp_path: Path, live_server: ServerProcess, three_agent_fleet: RunLog
) -> None:
    log = tmp_path / "run.gpclog"
    write_run_log(log, three_agent_fleet)
    url = live_server.url
    base = ["fleet", "create", "--server", url, "--agents-from", str(log), "--method"]
    refused = _gpc(*base, "dead-reckoning", "--admin-token", "gpca_wrong")
    assert refused.returncode == 2 and "admin token" in refused.stderr
    env = {"GPC_SERVER__ADMIN_TOKEN": live_server.admin_token}
    key = ["--idempotency-key", "cli-test-1"]
    first = _gpc(*base, "dead-reckoning", *key, env=env)
    assert first.returncode == 0, first.stderr
    again = _gpc(*base, "dead-reckoning", *key, env=env)  # a retried command: the same fleet
    created, retried = json.loads(first.stdout), json.loads(again.stdout)
    assert created["fleet_id"] == retried["fleet_id"] and created["agents"] == ["a0", "a1", "a2"]
    push = ["push", str(log), "--server", url, "--fleet", retried["fleet_id"]]
    out = _gpc(*push, "--token", retried["token"], "--batch", "50")
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["accepted"] == len(three_agent_fleet.packets)
    stale = _gpc(*push, "--token", created["token"])  # replaced by the retried create
    assert stale.returncode == 2 and "does not open" in stale.stderr
    resumed = json.loads(_gpc(*push, "--token", retried["token"]).stdout)
    assert resumed["accepted"] == 0 and resumed["sent"] == 0
    with GPCClient(url, token=retried["token"]) as client:
        assert client.wait_idle(retried["fleet_id"]).applied == len(three_agent_fleet.packets) + 3


def test_a_server_url_without_scheme_is_refused_at_once(tmp_path: Path) -> None:
    """`localhost:8000` parses as scheme "localhost": the client says so at once instead of
    retrying an unsupported protocol for its whole deadline."""
    from api.client import ClientError

    for bad in ("localhost:8000", "127.0.0.1", "ftp://127.0.0.1:8000"):
        with pytest.raises(ClientError, match="http://127.0.0.1:8000"):
            GPCClient(bad)
    GPCClient("http://127.0.0.1:8000").close()
    log = tmp_path / "run.gpclog"
    assert _gpc("sim", "--agents", "2", "--steps", "5", "--out", str(log)).returncode == 0
    proc = _gpc("push", str(log), "--server", "localhost:8000", "--fleet", "f", "--token", "t")
    assert proc.returncode == 2 and "scheme" in proc.stderr, proc.stderr
    proc = _gpc("sim", "--out", str(tmp_path / "missing" / "dir" / "run.gpclog"))
    assert proc.returncode == 2 and proc.stderr.startswith("error:"), proc.stderr
    assert "Traceback" not in proc.stderr
