"""`gpc demo`: the README's main job, end to end through the HTTP service.

Starts a server on 127.0.0.1 (in this process, store in a temporary folder), streams a
simulated fleet into it through the Python client faster than real time, then prints per-agent
RMSE, NEES and merge state and writes a PNG of true and estimated trajectories with 2-sigma
covariance ellipses.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import numpy as np
import typer

from api.errors import GPCError
from gpc_server.cli import ConfigOpt, app, fail, load
from gpc_server.cli.serve import http

# The demo runs the server's default method, the full `gpc` pipeline: on the demo's fleet
# (known starts) it kept 8 agents at 10 Hz in `gpc bench service` (docs/service.md). Benches
# that replay whole logs many times (crash, fuzz) keep the cheaper graph method.
DEFAULT_METHOD = "gpc"
FAST_METHOD = "odom-range-icp"

if TYPE_CHECKING:
    from gpc_server.runlog import RunLog
    from gpc_server.trajectory import Trajectory


@app.command()
def demo(
    agents: Annotated[int, typer.Option(help="fleet size")] = 6,
    steps: Annotated[int, typer.Option(help="time steps of 0.1 s")] = 500,
    seed: Annotated[int, typer.Option(help="random seed")] = 1,
    method: Annotated[
        str,
        typer.Option(help="a registered method (`odom-range-icp`: the graph without front-end)"),
    ] = DEFAULT_METHOD,
    out: Annotated[Path, typer.Option(help="PNG of true and estimated trajectories")] = Path(
        "demo.png"
    ),
    config: ConfigOpt = None,
) -> None:
    """Serve on 127.0.0.1, stream a simulated fleet through the client, print its metrics.

    \b
    Example:
      gpc demo --agents 6 --steps 500 --out demo.png
    """
    from gpc_server.datasets import load_dataset

    try:
        cfg = load(config)
        typer.echo(f"simulating {agents} agents for {steps} steps (indoor, lidar2d, seed {seed})")
        run = load_dataset(f"sim:agents={agents},steps={steps},seed={seed}", cfg)
        with tempfile.TemporaryDirectory() as store:
            server = http("server").ServerThread(cfg, Path(store))
            with server as url:
                used, est, merge = _stream(url, server.admin_token, run, method)
        truth = run.truth_trajectories()
        _print_table(used, est, truth, merge, cfg)
        _plot(out, est, truth, run)
    except GPCError as exc:
        fail(exc)
    typer.echo(f"wrote {out}")


def _stream(
    url: str, admin_token: str, run: RunLog, method: str | None
) -> tuple[str, dict[str, Any], dict[str, str]]:
    from rich.progress import Progress

    from gpc_server.trajectory import Trajectory

    steps: dict[float, list[Any]] = {}
    for p in run.packets:
        steps.setdefault(p.stamp_s, []).append(p)
    with http("client").GPCClient(url, admin_token=admin_token) as client:
        fleet = client.create_fleet(method=method, meta=run.header.meta.model_dump(mode="json"))
        client.register_agents(fleet.fleet_id, run.header.agents)
        with Progress(transient=True) as progress:
            task = progress.add_task(f"streaming to {url} ({fleet.method})", total=len(steps))
            for packets in steps.values():  # one request per time step, all agents
                client.post_packets(fleet.fleet_id, packets)
                progress.advance(task)
        client.wait_idle(fleet.fleet_id)
        est = {}
        for a in run.agents:
            t = client.trajectory(fleet.fleet_id, a)
            est[a] = Trajectory(stamps_s=t.stamps_s, xyt=t.xyt, cov_xyt=t.cov_xyt, frame=t.frame)
        merge = {a: e.merge_state for a, e in client.poses(fleet.fleet_id).agents.items()}
        typer.echo(
            f"streamed {len(run.packets)} packets in {len(steps)} requests "
            f"({client.bytes_sent} bytes)"
        )
    return fleet.method, est, merge


def _print_table(
    method: str,
    est: dict[str, Trajectory],
    truth: dict[str, Trajectory],
    merge: dict[str, str],
    cfg: Any,
) -> None:
    from gpc_server.cli.replay import print_metrics
    from gpc_server.metrics import evaluate

    m = evaluate(
        est, truth, alignment=cfg.eval.alignment, rpe_delta_m=cfg.eval.rpe_delta_m
    ).to_json()
    print_metrics(m, title=f"method {method} over HTTP", merge=merge)


def _plot(out: Path, est: dict[str, Trajectory], truth: dict[str, Trajectory], run: RunLog) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse

    fig, ax = plt.subplots(figsize=(11, 7))
    for x0, y0, x1, y1 in run.header.meta.map_walls_xy_m or []:
        ax.plot([x0, x1], [y0, y1], color="0.75", lw=1)
    for k, (agent, e) in enumerate(sorted(est.items())):
        color = f"C{k % 10}"
        if agent in truth:
            g = truth[agent]
            ax.plot(g.xyt[:, 0], g.xyt[:, 1], "--", color=color, lw=1, alpha=0.7)
        ax.plot(e.xyt[:, 0], e.xyt[:, 1], "-", color=color, lw=1.5, label=f"{agent} ({e.frame})")
        if e.cov_xyt is None:
            continue
        for i in range(0, len(e), max(1, len(e) // 10)):
            c, s = np.cos(e.xyt[i, 2]), np.sin(e.xyt[i, 2])
            rot = np.array([[c, -s], [s, c]])
            cov = rot @ e.cov_xyt[i, :2, :2] @ rot.T  # body tangent -> world axes
            vals, vecs = np.linalg.eigh(cov)
            angle = np.degrees(np.arctan2(vecs[1, 1], vecs[0, 1]))
            w, h = 2 * 2 * np.sqrt(np.maximum(vals[::-1], 0))  # 2 sigma
            ax.add_patch(Ellipse(tuple(e.xyt[i, :2]), w, h, angle=angle, fill=False, color=color))
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("true (dashed) and estimated (solid) trajectories, 2-sigma ellipses")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
