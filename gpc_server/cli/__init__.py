"""The `gpc` command line: a thin typer shell that loads, calls and saves.

One module per command group (`sim`, `replay`, `config`, `bench`, ...); each registers its
commands on `app` (or a sub-app) when imported below.

Heavy imports (open3d, gtsam, torch) happen inside the commands, so `gpc --help` is instant.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, NoReturn

import typer

if TYPE_CHECKING:
    from gpc_server.config import GPCConfig

app = typer.Typer(
    name="gpc",
    no_args_is_help=True,
    add_completion=False,
    help="""GPC: localize fleets of robots together.

    \b
    Examples:
      gpc sim --world indoor --agents 6 --steps 500 --sensor lidar2d --seed 1 --out run.gpclog
      gpc replay run.gpclog --method dead-reckoning --json
      gpc replay --dataset sim:world=outdoor,seed=3 --method dead-reckoning --out results/
      gpc demo
      gpc config dump

    A refused input ends in one error message and exit code 2; GPC_TRACEBACK=1 shows the
    traceback too.
    """,
)

ConfigOpt = Annotated[
    Path | None,
    typer.Option("--config", "-c", help="YAML config file (GPC_ env variables still override)"),
]


def load(config: Path | None, **overrides: Any) -> GPCConfig:
    """The effective config; a bad value (file, `GPC_` variable) exits 2 with pydantic's words."""
    from pydantic import ValidationError

    from gpc_server.config import load_config

    try:
        return load_config(config, **overrides)
    except ValidationError as exc:
        fail(ValueError(f"invalid configuration (check --config and GPC_ variables): {exc}"))


def fail(exc: Exception) -> NoReturn:
    typer.secho(f"error: {exc}", err=True, fg="red")
    raise typer.Exit(code=2)


def main() -> None:
    """`gpc`: a refused input (a project error, an invalid value pydantic names, a file that
    cannot be read or written) ends in an `error:` message and exit code 2, not a traceback; a
    bug (any other exception, or a GraphError: the graph used out of order) still shows its
    traceback. GPC_TRACEBACK=1 shows one for those too."""
    import os

    from pydantic import ValidationError

    from api.errors import GPCError, GraphError

    try:
        app()
    except GraphError:
        raise
    except (GPCError, ValidationError, OSError) as exc:
        if os.environ.get("GPC_TRACEBACK") == "1":
            raise
        typer.secho(f"error: {exc}", err=True, fg="red")
        raise SystemExit(2) from None


# command modules register themselves on import (kept last: they import `app` from here)
from gpc_server.cli import bench, bench_graph, bench_service, demo, replay, serve, sim  # noqa: E402, F401
from gpc_server.cli import bench_frontend as bench_frontend_cmd  # noqa: E402, F401
from gpc_server.cli import calibrate as calibrate_cmd  # noqa: E402, F401
from gpc_server.cli import config as config_cmd  # noqa: E402, F401
from gpc_server.cli import eval as eval_cmd  # noqa: E402, F401
from gpc_server.cli import import_bag as import_bag_cmd  # noqa: E402, F401
from gpc_server.cli import train as train_cmd  # noqa: E402, F401
