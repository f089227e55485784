"""`gpc bench consistency | graph | g2o | robustness | sim`: back-end and simulator benchmarks."""

from __future__ import annotations

import json
import time
from typing import Annotated, Any

import typer

from gpc_server.cli import ConfigOpt, load
from gpc_server.cli.bench import bench_app


def _emit(result: Any, as_json: bool) -> None:
    typer.echo(json.dumps(result) if as_json else json.dumps(result, indent=2))


JsonOpt = Annotated[bool, typer.Option("--json", help="print one JSON object")]


@bench_app.command("consistency")
def consistency(
    runs: Annotated[int, typer.Option(help="seeded simulations")] = 50,
    as_json: JsonOpt = False,
) -> None:
    """ANEES of final smoothed poses over seeded runs with matched Gaussian noise models.

    \b
    Example:
      gpc bench consistency --runs 50 --json
    """
    from gpc_server.bench.graph import consistency as run

    _emit(run(runs), as_json)


@bench_app.command("graph")
def graph(
    agents: Annotated[str, typer.Option(help="comma-separated fleet sizes")] = "6,20,100",
    steps: Annotated[int, typer.Option(help="stamps per run")] = 200,
    with_rebase: Annotated[
        bool,
        typer.Option(
            "--with-rebase",
            help="also time our layer alone with the config's snapshot rebases (slow at 100)",
        ),
    ] = False,
    as_json: JsonOpt = False,
) -> None:
    """Per-step cost of our graph layer vs a bare iSAM2 loop given the same factors.

    \b
    Example:
      gpc bench graph --agents 6,20,100 --json
      gpc bench graph --agents 6,20 --with-rebase --json
    """
    from gpc_server.bench.graph import speed

    counts = [int(a) for a in agents.split(",")]
    _emit(speed(counts, steps=steps, with_rebase=with_rebase), as_json)


@bench_app.command("g2o")
def g2o(
    names: Annotated[str, typer.Option(help="pose graphs in DATA_DIR/pose_graphs")] = (
        "M3500,intel,city10000"
    ),
    as_json: JsonOpt = False,
    config: ConfigOpt = None,
) -> None:
    """Our g2o load + LM vs bare gtsam.readG2o + LM: final chi-square and time ratio.

    \b
    Example:
      gpc bench g2o --json
    """
    from gpc_server.bench.graph import g2o as run

    _emit(run(names.split(","), load(config).data_dir), as_json)


@bench_app.command("robustness")
def robustness(
    runs: Annotated[int, typer.Option(help="seeded 6-agent simulations")] = 3,
    steps: Annotated[int, typer.Option(help="steps per run")] = 400,
    as_json: JsonOpt = False,
) -> None:
    """RMSE of dead reckoning vs graph methods, clean and with 30 % / 50 % false factors.

    \b
    Example:
      gpc bench robustness --runs 3 --json
    """
    from gpc_server.bench.graph import robustness as run

    _emit(run(runs, steps=steps), as_json)


@bench_app.command("long")
def long(
    steps: Annotated[int, typer.Option(help="steps of 0.1 s for 6 agents")] = 20000,
    window_s: Annotated[float, typer.Option(help="re-anchoring window of the bounded mode")] = 60.0,
    as_json: JsonOpt = False,
) -> None:
    """Memory and per-step time over a long run: full smoothing vs windowed re-anchoring.

    \b
    Example:
      gpc bench long --steps 20000 --json
    """
    from gpc_server.bench.graph import long_run

    _emit(long_run(steps, window_s=window_s), as_json)


@bench_app.command("sim")
def sim(
    agents: Annotated[int, typer.Option(help="fleet size")] = 6,
    steps: Annotated[int, typer.Option(help="time steps")] = 1000,
    sensor: Annotated[str, typer.Option(help="lidar2d, lidar3d or radio")] = "lidar2d",
    as_json: JsonOpt = False,
) -> None:
    """Simulator throughput: seconds to simulate a fleet, and to write its run log.

    \b
    Example:
      gpc bench sim --agents 6 --steps 1000 --json
    """
    import io

    from gpc_server.config import SimConfig
    from gpc_server.runlog import write_run_log
    from gpc_server.sim import simulate

    t0 = time.perf_counter()
    run = simulate(SimConfig(agents=agents, steps=steps, sensor=sensor))
    sim_s = time.perf_counter() - t0
    buf = io.BytesIO()
    write_run_log(buf, run)
    _emit(
        {
            "agents": agents,
            "steps": steps,
            "sensor": sensor,
            "simulate_s": sim_s,
            "write_s": time.perf_counter() - t0 - sim_s,
            "packets": len(run.packets),
            "run_log_mb": len(buf.getvalue()) / 1e6,
        },
        as_json,
    )


@bench_app.command("map-check")
def map_check(
    dataset: Annotated[str, typer.Option(help="a registered dataset, e.g. sim:...,seed=N")],
    method: Annotated[str, typer.Option(help="a graph method")] = "gpc",
    as_json: JsonOpt = False,
    config: ConfigOpt = None,
) -> None:
    """Is the run's estimate its graph's minimum (iSAM2 against batch LM from it and from the
    truth), and are the factors consistent at the truth (chi-square per dimension by kind)?

    \b
    Example:
      gpc bench map-check --json \\
        --dataset sim:world=mixed,sensor=radio,agents=6,steps=300,known_start=none,seed=25002
    """
    from api.errors import GPCError
    from gpc_server.bench.map_check import map_check as check
    from gpc_server.cli import fail
    from gpc_server.datasets import load_dataset

    try:
        cfg = load(config)
        result = {"dataset": dataset, **check(load_dataset(dataset, cfg), cfg, method)}
    except (GPCError, ValueError) as exc:
        fail(exc)
    _emit(result, as_json)
