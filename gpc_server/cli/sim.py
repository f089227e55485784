"""`gpc sim`: simulate a fleet into a run log."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from api.errors import GPCError
from gpc_server.cli import ConfigOpt, app, fail, load


@app.command()
def sim(
    out: Annotated[Path, typer.Option(help="run log to write (.gpclog)")],
    world: Annotated[str, typer.Option(help="indoor, outdoor or mixed")] = "indoor",
    agents: Annotated[int, typer.Option(help="number of agents")] = 6,
    steps: Annotated[int, typer.Option(help="time steps of dt_s (default 0.1 s)")] = 500,
    sensor: Annotated[str, typer.Option(help="lidar2d, lidar3d or radio")] = "lidar2d",
    seed: Annotated[int, typer.Option(help="random seed; same arguments, same bytes")] = 0,
    known_start: Annotated[str, typer.Option(help="all, first or none")] = "all",
    scan_every: Annotated[int, typer.Option(help="a scan in every n-th packet")] = 1,
    config: ConfigOpt = None,
) -> None:
    """Simulate a fleet and write its run log.

    \b
    Example:
      gpc sim --world indoor --agents 6 --steps 500 --sensor lidar2d --seed 1 --out run.gpclog
    """
    from gpc_server.runlog import write_run_log
    from gpc_server.sim import simulate

    try:
        cfg = load(config)
        sim_cfg = cfg.sim.model_validate(
            {
                **cfg.sim.model_dump(),
                "world": world,
                "agents": agents,
                "steps": steps,
                "sensor": sensor,
                "seed": seed,
                "known_start": known_start,
                "scan_every": scan_every,
            }
        )
        run = simulate(sim_cfg)
        write_run_log(out, run, scan_dtype=sim_cfg.scan_dtype)
    except (GPCError, ValueError) as exc:
        fail(exc)
    typer.echo(f"wrote {out}: {len(run.packets)} packets from {agents} agents")
