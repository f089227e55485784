"""`gpc bench frontend`: GPC against Scan Context, on unseen simulated seeds and a real log."""

from __future__ import annotations

import json
import logging
from typing import Annotated

import typer

from api.errors import GPCError
from gpc_server.cli import ConfigOpt, fail, load
from gpc_server.cli.bench import bench_app


@bench_app.command("frontend")
def frontend(
    real: Annotated[str, typer.Option(help="real log for the relations, or 'none'")] = (
        "carmen:intel"
    ),
    weights: Annotated[
        str,
        typer.Option(help="weights: 'main' (shipped), 'adapted' (shipped gpc_carmen.pt) or a path"),
    ] = "main",
    adapted_weights: Annotated[
        str,
        typer.Option(
            help="weights fine-tuned on a real log, scored on it beside --weights "
            "(default: the shipped gpc_carmen.pt; 'none' to skip)"
        ),
    ] = "shipped",
    pairs: Annotated[int, typer.Option(help="overlapping simulated pairs per world")] = 40,
    real_pairs: Annotated[int, typer.Option(help="relations sampled from the log (0 = all)")] = 300,
    lidar3d_pairs: Annotated[int, typer.Option(help="lidar3d pairs (0 = skip)")] = 12,
    threads: Annotated[int, typer.Option(help="torch threads for the speed section")] = 2,
    seed: Annotated[int, typer.Option(help="seed of the pair sampling")] = 0,
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    config: ConfigOpt = None,
) -> None:
    """Place recognition, pose before and after ICP (GPC and Scan Context), real relations, speed.

    \b
    Examples:
      gpc bench frontend --json
      gpc bench frontend --real carmen:intel --real-pairs 0 --json
      gpc bench frontend --weights my.pt --real none --pairs 10
      gpc bench frontend --adapted-weights none --json
    """
    import torch

    from frontend_model.train import load_weights
    from gpc_server.frontend.bench import BenchSettings, bench_frontend

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    torch.set_num_threads(1)
    try:
        cfg = load(config)
        model = load_weights(weights)[0]
        adapted = None
        if real.lower() != "none" and adapted_weights.lower() != "none":
            adapted = load_weights("adapted" if adapted_weights == "shipped" else adapted_weights)
        settings = BenchSettings(
            pairs_per_world=pairs,
            real=None if real.lower() == "none" else real,
            real_pairs=real_pairs,
            lidar3d_pairs=lidar3d_pairs,
            speed_threads=threads,
            seed=seed,
        )
        result = bench_frontend(model, cfg, settings, adapted).to_json()
    except (GPCError, ValueError) as exc:
        fail(exc)
    typer.echo(json.dumps(result) if as_json else json.dumps(result, indent=2))


@bench_app.command("fleet")
def fleet(
    spec: Annotated[str, typer.Option(help="sim options")] = "agents=6,steps=600,known_start=first",
    seeds: Annotated[str, typer.Option(help="comma-separated sim seeds")] = "3001,3002,3003,3004",
    methods: Annotated[str, typer.Option(help="comma-separated methods")] = (
        "odom-range,odom-range-icp,gpc"
    ),
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    config: ConfigOpt = None,
) -> None:
    """Whole simulated runs through methods: RMSE, agents merged, ms per packet (one thread).

    Each row also says how many agents the run's data can merge at all: `reachable` (linked to
    the known-start agent by shared views within 5.2 m or by UWB ranges that fix the frames: the
    graph's range-alignment test on the truth's positions), `reachable_scan` (shared views only)
    and `reachable_ranged` (any pair with >= 12 ranges counted as a link: too generous).

    \b
    Examples:
      gpc bench fleet --json
      gpc bench fleet --spec world=outdoor,agents=6,steps=600,known_start=first --methods gpc --json
      gpc bench fleet --spec sensor=radio,agents=6,steps=300 --seeds 3001 --methods gpc --json
    """
    import torch

    from gpc_server.frontend.bench import bench_fleet

    torch.set_num_threads(1)
    try:
        try:
            seed_list = tuple(int(s) for s in seeds.split(","))
        except ValueError:
            msg = f"--seeds {seeds!r}: comma-separated integers, e.g. 3001,3002"
            raise ValueError(msg) from None
        rows = bench_fleet(
            load(config),
            spec,
            seed_list,
            tuple(m.strip() for m in methods.split(",")),
        )
    except (GPCError, ValueError) as exc:
        fail(exc)
    out = {"spec": spec, "runs": rows}
    typer.echo(json.dumps(out) if as_json else json.dumps(out, indent=2))


@bench_app.command("placement")
def placement(
    agent: Annotated[str, typer.Option(help="the agent to place, e.g. a4")],
    spec: Annotated[str, typer.Option(help="sim options")] = "agents=6,steps=300,known_start=first",
    seed: Annotated[int, typer.Option(help="sim seed")] = 3001,
    to: Annotated[
        str, typer.Option(help="comma-separated agents it ranges to (default: the known starts)")
    ] = "",
    range_interval_s: Annotated[
        float | None,
        typer.Option(help="keep one range per pair per this many s (default: the graph's)"),
    ] = None,
    until_s: Annotated[float | None, typer.Option(help="only packets up to this stamp")] = None,
    graph_fit: Annotated[
        bool,
        typer.Option(
            "--graph-fit",
            help="also run gpc (up to --until-s) and fit the agent's frame, if still unmerged, "
            "on the graph's own ranges and estimates: rigid, drift-aware, and drift-aware "
            "relative to the world side's median keyframe (under graph_fit; "
            "--to and --range-interval-s do not apply to it: the graph's ranges are its own)",
        ),
    ] = False,
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    config: ConfigOpt = None,
) -> None:
    """The best an agent's ranges and odometry can place it (the others at their truth).

    Position error and sigma over the agent's poses, against the graph's range-merge gate
    (`gpc_server/bench/placement.py`); with --graph-fit, what the graph's own data say of the
    agent's frame at the run's end (`graph_frame_fit`).

    \b
    Examples:
      gpc bench placement --agent a4 --seed 10001 \\
        --spec world=mixed,sensor=radio,agents=6,steps=300,known_start=first --json
      gpc bench placement --agent a1 --to a0,a2 --range-interval-s 0.5 --json
      gpc bench placement --agent a4 --seed 10001 --graph-fit \\
        --spec world=mixed,sensor=radio,agents=6,steps=300,known_start=first --json
    """
    from gpc_server.bench.placement import graph_frame_fit, placement_bound
    from gpc_server.datasets import load_dataset

    try:
        cfg = load(config)
        run = load_dataset(f"sim:{spec},seed={seed}" if spec else f"sim:seed={seed}", cfg)
        ranged_to = tuple(a.strip() for a in to.split(",") if a.strip()) or None
        result = placement_bound(
            run,
            agent,
            cfg,
            ranged_to=ranged_to,
            range_interval_s=range_interval_s,
            until_s=until_s,
        ).to_json()
        if graph_fit:
            result["graph_fit"] = graph_frame_fit(run, agent, cfg, until_s=until_s)
    except (GPCError, ValueError) as exc:
        fail(exc)
    out = {"spec": spec, "seed": seed, **result}
    typer.echo(json.dumps(out) if as_json else json.dumps(out, indent=2))
