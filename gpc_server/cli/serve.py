"""`gpc serve`, `gpc fleet create`, `gpc push`: the service and its client from the shell."""

from __future__ import annotations

import enum
import importlib
import json
import time
from pathlib import Path
from types import ModuleType
from typing import Annotated

import typer
from pydantic import SecretStr

from api.errors import GPCError
from gpc_server.cli import ConfigOpt, app, fail, load

fleet_app = typer.Typer(no_args_is_help=True, help="Fleets of a running server.")
app.add_typer(fleet_app, name="fleet")
ServerOpt = Annotated[str, typer.Option("--server", help="base URL of a `gpc serve`")]
ADMIN_ENV = "GPC_SERVER__ADMIN_TOKEN"


class LogLevel(enum.StrEnum):
    """uvicorn's log levels."""

    critical = "critical"
    error = "error"
    warning = "warning"
    info = "info"
    debug = "debug"
    trace = "trace"


def http(module: str) -> ModuleType:
    """A module of the HTTP layer (`api.app`, `api.client`, `api.server`), imported lazily:
    the CLI is a shell over both layers, `gpc_server` itself never imports `api/`."""
    return importlib.import_module(f"api.{module}")


@app.command()
def serve(
    host: Annotated[str, typer.Option(help="interface; 0.0.0.0 only behind a proxy")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="TCP port", min=0, max=65535)] = 8000,
    data_dir: Annotated[Path | None, typer.Option(help="store folder (server.store_dir)")] = None,
    log_level: Annotated[
        LogLevel, typer.Option(help="uvicorn log level", case_sensitive=False)
    ] = LogLevel.info,
    admin_token: Annotated[
        str | None,
        typer.Option(
            help="token that creates fleets (server.admin_token); unset: one is generated "
            "and printed",
            envvar=ADMIN_ENV,
            show_envvar=True,
        ),
    ] = None,
    config: ConfigOpt = None,
) -> None:
    """Serve the HTTP API (one process, one worker); every fleet is rebuilt from its log first.

    Creating a fleet (and /v1/batch) needs the admin token: pass it, set GPC_SERVER__ADMIN_TOKEN,
    or let this command generate one and print it (valid until the process stops).

    \b
    Example:
      GPC_SERVER__ADMIN_TOKEN=$(openssl rand -hex 24) gpc serve --port 8000 --data-dir gpc-store
    """
    cfg = load(config)
    if admin_token:
        secret = SecretStr(admin_token)
        cfg = cfg.model_copy(
            update={"server": cfg.server.model_copy(update={"admin_token": secret})}
        )
    store = data_dir if data_dir is not None else cfg.server.store_dir
    server = http("server")
    generated = cfg.server.admin_token is None
    cfg, token = server.with_admin_token(cfg)
    if generated:
        typer.echo(f"admin token (creates fleets; set {ADMIN_ENV} to keep one): {token}")
    server.serve(cfg, host=host, port=port, data_dir=store, log_level=log_level.value)


@fleet_app.command("create")
def fleet_create(
    server: ServerOpt,
    agents_from: Annotated[Path, typer.Option(help="a run log whose agents to register")],
    admin_token: Annotated[
        str,
        typer.Option(help="the server's admin token", envvar=ADMIN_ENV, show_envvar=True),
    ],
    method: Annotated[str | None, typer.Option(help="default: the server's best method")] = None,
    idempotency_key: Annotated[
        str | None,
        typer.Option(help="re-run with the same key after a failure: same fleet, fresh token"),
    ] = None,
) -> None:
    """Create a fleet, register a run's agents, print JSON with `fleet_id` and `token`.

    \b
    Example:
      gpc fleet create --server http://127.0.0.1:8000 --agents-from run.gpclog --admin-token A
    """
    from gpc_server.runlog import iter_run_log

    try:
        header, _ = iter_run_log(agents_from)
        with http("client").GPCClient(server, admin_token=admin_token) as client:
            fleet = client.create_fleet(
                method=method,
                meta=header.meta.model_dump(mode="json"),
                idempotency_key=idempotency_key,
            )
            client.register_agents(fleet.fleet_id, header.agents)
    except GPCError as exc:
        fail(exc)
    out = {**fleet.model_dump(), "agents": [a.agent_id for a in header.agents]}
    typer.echo(json.dumps(out))


@app.command()
def push(
    run: Annotated[Path, typer.Argument(help="run log (.gpclog) to stream")],
    server: ServerOpt,
    fleet: Annotated[str, typer.Option(help="fleet id (gpc fleet create)")],
    token: Annotated[str, typer.Option(help="the fleet's bearer token", envvar="GPC_TOKEN")],
    rate: Annotated[
        float | None, typer.Option(help="time steps per second; default: max", min=0.001)
    ] = None,
    batch: Annotated[int, typer.Option(help="packets per request")] = 100,
    float16: Annotated[bool, typer.Option(help="send scans as float16 (half the bytes)")] = False,
) -> None:
    """Stream a run log's packets into a fleet, in log order; re-running resumes (the server's
    next seq per agent is skipped to, and repeats are acknowledged, never applied twice).

    \b
    Example:
      gpc push run.gpclog --server http://127.0.0.1:8000 --fleet fl_... --token gpct_...
    """
    from gpc_server.runlog import read_run_log

    try:
        log = read_run_log(run)
        with http("client").GPCClient(server, token=token) as client:
            done = {a.agent_id: a.next_seq for a in client.agents(fleet)}
            todo = [p for p in log.packets if p.seq >= done.get(p.agent_id, 0)]
            t0, n = time.monotonic(), 0
            for start in range(0, len(todo), batch):
                part = todo[start : start + batch]
                if rate is not None and log.header.meta.dt_s:
                    due = t0 + (part[0].stamp_s - todo[0].stamp_s) / (log.header.meta.dt_s * rate)
                    time.sleep(max(0.0, due - time.monotonic()))
                acks = client.post_packets(fleet, part, batch_size=batch, float16=float16)
                n += sum(a.accepted for a in acks)
    except GPCError as exc:
        fail(exc)
    skipped = len(log.packets) - len(todo)
    typer.echo(json.dumps({"accepted": n, "skipped_already_applied": skipped, "sent": len(todo)}))
