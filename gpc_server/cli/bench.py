"""`gpc bench ...`: benchmarks, one module per subject registers its command on `bench_app`."""

from __future__ import annotations

import typer

from gpc_server.cli import app

bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks; each prints JSON with --json.")
app.add_typer(bench_app, name="bench")
