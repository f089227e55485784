"""`gpc replay`: run a method over a run and print its metrics."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from api.errors import GPCError
from gpc_server.cli import ConfigOpt, app, fail, load


@app.command()
def replay(
    run: Annotated[Path | None, typer.Argument(help="run log (.gpclog); or use --dataset")] = None,
    dataset: Annotated[
        str | None, typer.Option(help="a registry name instead of a file, e.g. sim:seed=3")
    ] = None,
    method: Annotated[str, typer.Option(help="a name from the method registry")] = "dead-reckoning",
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    out: Annotated[Path | None, typer.Option(help="write TUM files, metrics.json, config")] = None,
    batch: Annotated[bool, typer.Option(help="final solve with batch LM instead of iSAM2")] = False,
    inject_false_factors: Annotated[
        float, typer.Option(help="fraction of false inter-agent relative poses to add")
    ] = 0.0,
    seed: Annotated[int, typer.Option(help="seed of the injected false factors")] = 0,
    g2o: Annotated[Path | None, typer.Option(help="solve a g2o pose graph instead")] = None,
    config: ConfigOpt = None,
) -> None:
    """Replay a run log through a method and print its metrics.

    NEES is eq. (21) of the paper, not divided by the dimension: a consistent 3-DoF estimator
    scores 3.

    \b
    Examples:
      gpc replay run.gpclog --method dead-reckoning --json
      gpc replay --dataset sim:world=mixed,agents=4 --method dead-reckoning --out results/
      gpc replay run.gpclog --method odom-range-icp --inject-false-factors 0.3 --seed 1 --json
      gpc replay run.gpclog --method odom-range --batch --json
      gpc replay --g2o ../shared/data/pose_graphs/M3500.g2o.gz --json
    """
    from gpc_server.datasets import load_dataset
    from gpc_server.replay import replay as do_replay
    from gpc_server.replay import save_replay

    if g2o is not None:
        _solve_g2o(g2o)
        return
    if (run is None) == (dataset is None):
        fail(ValueError("give either a run log path or --dataset NAME, not both or neither"))
    try:
        fusion: dict[str, Any] = {
            "false_factor_fraction": inject_false_factors,
            "false_factor_seed": seed,
        }
        if batch:
            fusion["batch"] = "lm"
        base = load(config)
        cfg = base.model_copy(
            update={"fusion": base.fusion.model_validate({**base.fusion.model_dump(), **fusion})}
        )
        log = load_dataset(dataset if dataset is not None else f"gpclog:{run}", cfg)
        res = do_replay(log, method, cfg)
        if out is not None:
            save_replay(res, out, cfg)
    except GPCError as exc:
        fail(exc)
    if as_json:
        typer.echo(json.dumps(res.to_json()))
    else:
        print_metrics(res.to_json())


def _solve_g2o(path: Path) -> None:
    """Batch LM on a g2o pose graph; prints `chi2`, `iterations`, `wall_s` as JSON."""
    from graph.batch import solve_lm
    from graph.g2o import is_3d_g2o, load_g2o

    if not path.is_file():
        fail(FileNotFoundError(f"g2o file {path} does not exist"))
    try:
        problem = load_g2o(path, is_3d=is_3d_g2o(path))
    except (GPCError, RuntimeError) as exc:
        fail(exc)
    res = solve_lm(problem)
    typer.echo(
        json.dumps(
            {
                "file": str(path),
                "initial_chi2": res.initial_chi2,
                "chi2": res.chi2,
                "iterations": res.iterations,
                "wall_s": round(res.wall_s, 6),
            }
        )
    )


def print_metrics(
    m: dict[str, Any], *, title: str | None = None, merge: dict[str, str] | None = None
) -> None:
    """Per-agent and fleet metrics as a table; with `merge`, a merge-state column too."""
    from rich.console import Console
    from rich.table import Table

    def f(x: float | None, nd: int = 3) -> str:
        return "-" if x is None else f"{x:.{nd}f}"

    head = title or f"method {m['method']}"
    table = Table(title=f"{head}  (NEES: eq. 21, consistent 3-DoF scores 3)")
    columns = ["agent", "poses", "RMSE m", "NEES", "inside 7.815"]
    for col in columns + (["merge state"] if merge is not None else []):
        table.add_column(col, justify="right")
    for agent, a in sorted(m["per_agent"].items()):
        extra = [merge.get(agent, "-")] if merge is not None else []
        table.add_row(
            agent,
            str(a["n_poses"]),
            f(a["rmse_m"]),
            f(a["nees_mean"], 2),
            f(a["inside_7815_frac"], 2),
            *extra,
        )
    merged = sum(s == "merged" for s in merge.values()) if merge is not None else 0
    extra = [f"{merged}/{len(m['per_agent'])}"] if merge is not None else []
    table.add_row(
        "fleet",
        str(m["n_poses"]),
        f(m["rmse_m"]),
        f(m["nees_mean"], 2),
        f(m["inside_7815_frac"], 2),
        *extra,
        style="bold",
    )
    console = Console(file=sys.stdout, width=110)
    console.print(table)
    bounds = m.get("anees_bounds_95")
    if bounds:
        wall = f"; wall time {m['wall_s']:.3f} s" if "wall_s" in m else ""
        console.print(f"ANEES 95 % bounds [{bounds[0]:.2f}, {bounds[1]:.2f}]{wall}")
