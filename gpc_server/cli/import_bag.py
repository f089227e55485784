"""`gpc import bag`: a ROS bag (ROS 1 or ROS 2) with a 2D laser and odometry into a run log."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from api.errors import GPCError
from gpc_server.cli import app, fail

import_app = typer.Typer(name="import", no_args_is_help=True, help="Convert logs into run logs.")
app.add_typer(import_app, name="import")


@import_app.command("bag")
def bag(
    file: Annotated[Path, typer.Argument(help="ROS 1 .bag, or a ROS 2 bag folder / .db3 / .mcap")],
    scan_topic: Annotated[str, typer.Option(help="sensor_msgs/LaserScan topic")] = "/scan",
    odom_topic: Annotated[str, typer.Option(help="nav_msgs/Odometry topic")] = "/odom",
    out: Annotated[Path, typer.Option(help="run log to write (.gpclog)")] = Path("run.gpclog"),
    agent_id: Annotated[str, typer.Option(help="the agent's id in the run log")] = "robot",
) -> None:
    """Convert a bag: one packet per scan, with the odometry increment since the previous one.

    \b
    Example:
      gpc import bag ../shared/data/intel/intel.sort.bag --scan-topic /scan --odom-topic /odom \\
          --out intel.gpclog
      gpc replay intel.gpclog --method dead-reckoning --json
    """
    from gpc_server.datasets.rosbag import read_bag
    from gpc_server.runlog import write_run_log

    try:
        run = read_bag(file, scan_topic=scan_topic, odom_topic=odom_topic, agent_id=agent_id)
        write_run_log(out, run)
    except GPCError as exc:
        fail(exc)
    typer.echo(f"wrote {out}: {len(run.packets)} packets of agent {agent_id!r}")
