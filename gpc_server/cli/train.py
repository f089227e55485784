"""`gpc train`: train the GPC front-end on simulator pairs and write a checkpoint."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Annotated

import typer

from api.errors import GPCError
from gpc_server.cli import ConfigOpt, app, fail, load


@app.command()
def train(
    out: Annotated[Path, typer.Option(help="checkpoint to write (.pt)")] = Path("gpc.pt"),
    quick: Annotated[bool, typer.Option(help="a few steps on a tiny data set (tests)")] = False,
    seed: Annotated[int | None, typer.Option(help="seed (default: model.train.seed)")] = None,
    steps: Annotated[int | None, typer.Option(help="optimizer steps (model.train.steps)")] = None,
    threads: Annotated[int, typer.Option(help="torch CPU threads")] = 2,
    variant: Annotated[
        str | None,
        typer.Option(
            help="gpc, or an ablation: no_perceiver, no_gumbel, no_gestalt (model.variant)"
        ),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print the metrics as JSON")] = False,
    config: ConfigOpt = None,
) -> None:
    """Train the front-end on pairs simulated from all three worlds (lidar2d, lidar3d, radio).

    Reproducible by seed; logs the losses; the checkpoint carries the config (with the
    calibrated place-recognition threshold) and the training and validation metrics, and
    loads with `frontend_model.train.load_checkpoint` (`torch.load(weights_only=True)`).

    \b
    Examples:
      gpc train --out frontend_model/weights/gpc.pt --seed 0 --threads 2
      gpc train --quick --out /tmp/quick.pt --json
      gpc train --variant no_perceiver --out frontend_model/weights/gpc_no_perceiver.pt
      GPC_MODEL__TRAIN__STEPS=500 gpc train --out small.pt
    """
    from gpc_server.frontend.trainer import fit

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    try:
        cfg = load(config)
        train_cfg = cfg.model.train.model_copy(
            update={k: v for k, v in {"seed": seed, "steps": steps}.items() if v is not None}
        )
        update: dict[str, object] = {"train": train_cfg}
        if variant is not None:
            update["variant"] = variant
        # validate, so an unknown variant is an error that names the choices
        model_cfg = type(cfg.model).model_validate(cfg.model.model_dump() | update)
        result = fit(model_cfg, quick=quick, checkpoint=out, threads=threads)
    except (GPCError, ValueError) as exc:
        fail(exc)
    if as_json:
        typer.echo(json.dumps(result.metrics, indent=2))
    else:
        typer.echo(f"wrote {out}: " + " ".join(f"{k}={v:.4g}" for k, v in result.metrics.items()))
