"""`gpc calibrate mrclam`: MRCLAM's camera, odometry lag and odometry noise, without truth."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from api.errors import GPCError
from gpc_server.cli import ConfigOpt, app, fail, load

calibrate_app = typer.Typer(
    name="calibrate", no_args_is_help=True, help="Calibrate a data set's loader without truth."
)
app.add_typer(calibrate_app, name="calibrate")


@calibrate_app.command("mrclam")
def mrclam(
    datasets: Annotated[str, typer.Option(help="MRCLAM data sets to fit on, comma separated")] = (
        "1,2"
    ),
    keep_camera: Annotated[
        bool, typer.Option(help="keep the file's camera model (skips two replays, minutes)")
    ] = False,
    out: Annotated[
        Path | None, typer.Option(help="file to write (default: the one the loader reads)")
    ] = None,
    config: ConfigOpt = None,
) -> None:
    """Fit the calibration `mrclam:N` uses by default and write it (JSON).

    \b
    Example (what produced the shipped file; docs/real-data.md):
      gpc calibrate mrclam --datasets 1,2 --keep-camera
    """
    from gpc_server.datasets.mrclam_calibrate import calibrate_mrclam
    from gpc_server.datasets.mrclam_calibration import CALIBRATION_FILE, write_calibration

    cfg = load(config)
    try:
        cal = calibrate_mrclam(
            cfg,
            tuple(d.strip() for d in datasets.split(",") if d.strip()),
            camera=not keep_camera,
            log=lambda line: typer.echo(line, err=True),
        )
    except (GPCError, ValueError) as exc:
        fail(exc)
    path = write_calibration(cal, out or CALIBRATION_FILE)
    typer.echo(json.dumps({"written": str(path), **cal.to_json()}, indent=2, default=str))
