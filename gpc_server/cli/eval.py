"""`gpc eval`: the paper's experiments (sect. 5) into self-describing result folders."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

from api.errors import GPCError
from gpc_server.cli import ConfigOpt, app, fail, load

_CHOICES = (
    "table1",
    "table2",
    "ablation",
    "gestalt-weights",
    "estimator-params",
    "qualitative",
    "all",
    "relations",
)


@app.command("eval")
def eval_cmd(
    experiment: Annotated[str, typer.Argument(help=f"one of: {', '.join(_CHOICES)}")],
    runs: Annotated[int, typer.Option(min=1, help="Monte-Carlo runs per world and sensor")] = 3,
    out: Annotated[Path, typer.Option(help="result folder (one sub-folder per experiment)")] = Path(
        "results/eval"
    ),
    quick: Annotated[bool, typer.Option(help="small CI version (about a minute)")] = False,
    dataset: Annotated[
        str, typer.Option(help="relations only: the CARMEN log, carmen:NAME")
    ] = "carmen:intel",
    split: Annotated[int, typer.Option(min=1, help="relations only: agents to split into")] = 1,
    method: Annotated[str, typer.Option(help="relations only: the method")] = "odom-range-icp",
    as_json: Annotated[
        bool, typer.Option("--json", help="print the written folders as JSON")
    ] = False,
    threads: Annotated[
        int, typer.Option(min=1, help="torch CPU threads (one scan pair at a time: 1 is fastest)")
    ] = 1,
    grid: Annotated[
        str | None,
        typer.Option(
            help="sweeps only: comma-separated values in [0, 1] replacing 0, 0.1, ..., 1 "
            "(a reduced Fig. 3 / Fig. 4; the folder's metrics.json records the grid)"
        ),
    ] = None,
    config: ConfigOpt = None,
) -> None:
    """Run an experiment of the paper on simulated episodes; write config.yaml, metrics.json,
    Markdown tables, PNG figures and TUM trajectories.

    Methods that are not registered (the GPC variants until their module lands) get a row
    "not available (method not registered)"; everything else runs. `ablation` and
    `gestalt-weights` run on unknown start frames (`eval.frontend_known_start`, default one
    anchored agent) of `eval.frontend_steps` packets (default 600) and add the merged
    fractions, the mean time to merge and the all-agents RMSE; `table1`/`table2` keep known
    starts (docs/evaluation.md says why).

    \b
    Examples:
      gpc eval table1 --runs 3 --out /tmp/eval_table1
      gpc eval all --quick --out /tmp/eval_quick
      gpc eval estimator-params --runs 2 --out results/fig4
      gpc eval gestalt-weights --runs 1 --grid 0,0.2,0.5,0.8,1 --out results/fig3
      gpc eval relations --dataset carmen:intel --split 4 --method gpc --json
    """
    import logging

    import torch

    from gpc_server.evaluation import iter_experiments, save_experiment

    # The front-end encodes a few scans at a time: torch's intra-op threads only add spin-wait
    # on such tiny tensors (measured: `gpc eval all --quick` 13 s CPU with 1 thread, 40 s with
    # the default on 2 cores), and they would make the per-episode times of Table 2 depend on
    # the machine's load.
    torch.set_num_threads(threads)

    if experiment not in _CHOICES:
        fail(ValueError(f"unknown experiment {experiment!r}: choose one of {', '.join(_CHOICES)}"))
    logging.basicConfig(level=logging.WARNING)
    values = _grid(grid) if grid is not None else None
    cfg = load(config)
    if experiment == "relations":
        _relations(dataset, split, method, cfg, as_json)
        return
    try:
        results, folders = [], []
        for res in iter_experiments(experiment, cfg, runs, quick, values):
            results.append(res)
            folders.append(save_experiment(res, out, cfg))  # saved as each one ends
    except GPCError as exc:
        fail(exc)
    if as_json:
        typer.echo(json.dumps({"folders": [str(f) for f in folders]}))
        return
    for res, folder in zip(results, folders, strict=True):
        typer.echo(f"{res.name}: {folder}")
        for stem, md in res.tables.items():
            typer.echo(f"\n{stem}\n{md}")


def _grid(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        fail(ValueError(f"--grid takes comma-separated numbers such as 0,0.2,0.5,1, got {text!r}"))
    if not values or any(not 0.0 <= v <= 1.0 for v in values):
        fail(
            ValueError(f"--grid values must lie in [0, 1] (the paper's sweep range), got {text!r}")
        )
    return values


def _relations(dataset: str, split: int, method: str, cfg: Any, as_json: bool) -> None:
    """Kummerle 2009 relation errors of a CARMEN log replayed through a method."""
    from gpc_server.evaluation.relations import evaluate_relations

    prefix, _, name = dataset.partition(":")
    if prefix != "carmen" or not name:
        fail(ValueError(f"relations need a CARMEN log, carmen:NAME, not {dataset!r}"))
    try:
        result = evaluate_relations(name, method, split, cfg)
    except GPCError as exc:
        fail(exc)
    typer.echo(json.dumps(result) if as_json else json.dumps(result, indent=2))
