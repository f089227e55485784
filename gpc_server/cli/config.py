"""`gpc config`: inspect the effective configuration."""

from __future__ import annotations

import typer

from api.errors import GPCError
from gpc_server.cli import ConfigOpt, app, fail, load

config_app = typer.Typer(help="Inspect the effective configuration.", no_args_is_help=True)
app.add_typer(config_app, name="config")


@config_app.command("dump")
def config_dump(config: ConfigOpt = None) -> None:
    """Print the effective configuration as YAML (defaults < file < GPC_ env).

    \b
    Example:
      GPC_SIM__AGENTS=8 gpc config dump
    """
    from gpc_server.config import dump_config

    try:
        typer.echo(dump_config(load(config)), nl=False)
    except (GPCError, ValueError) as exc:
        fail(exc)
