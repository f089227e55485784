"""`gpc train`: train the GPC front-end on simulator pairs and write a checkpoint."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from api.errors import GPCError
from gpc_server.cli import ConfigOpt, app, fail, load

if TYPE_CHECKING:
    from gpc_server.config import GPCConfig
    from gpc_server.frontend.trainer import FitResult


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
    adapt: Annotated[
        str | None,
        typer.Option(
            help="fine-tune on a real laser log instead (carmen:NAME), self-supervised from its "
            "odometry (model.train.adapt)"
        ),
    ] = None,
    init: Annotated[
        str,
        typer.Option(
            help="--adapt: the weights to start from: 'main' (shipped), 'adapted' or a path"
        ),
    ] = "main",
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
      gpc train --adapt carmen:intel --out frontend_model/weights/gpc_carmen.pt

    With --adapt the shipped weights (or --init) are fine-tuned on the first 60 % of a real
    laser log, labelled by its odometry (never by its relations); --steps sets
    model.train.adapt.steps. The checkpoint names the log and the last scan it used.
    """
    from gpc_server.frontend.trainer import fit

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    try:
        cfg = load(config)
        if adapt is not None:
            if variant is not None:
                raise ValueError("--adapt fine-tunes --init's weights as they are: drop --variant")
            result = _adapt(cfg, adapt, init, seed, steps, quick=quick, out=out, threads=threads)
            _report(result.metrics, out, as_json)
            return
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
    _report(result.metrics, out, as_json)


def _adapt(
    cfg: GPCConfig,
    log_name: str,
    init: str,
    seed: int | None,
    steps: int | None,
    *,
    quick: bool,
    out: Path,
    threads: int,
) -> FitResult:
    """`gpc train --adapt`: the weights `init` names (`load_weights`) fine-tuned on `log_name`."""
    from frontend_model.train import load_weights
    from gpc_server.frontend.trainer import adapt

    if not log_name.startswith("carmen:"):
        raise ValueError(f"--adapt {log_name!r}: give a real laser log as carmen:NAME")
    model = load_weights(init)[0]
    tr = cfg.model.train
    adapt_cfg = tr.adapt.model_copy(update={} if steps is None else {"steps": steps})
    train_cfg = tr.model_copy(
        update={"adapt": adapt_cfg} | ({} if seed is None else {"seed": seed})
    )
    cfg = cfg.model_copy(update={"model": cfg.model.model_copy(update={"train": train_cfg})})
    return adapt(model, log_name, cfg, quick=quick, checkpoint=out, threads=threads)


def _report(metrics: dict[str, float], out: Path, as_json: bool) -> None:
    if as_json:
        typer.echo(json.dumps(metrics, indent=2))
    else:
        typer.echo(f"wrote {out}: " + " ".join(f"{k}={v:.4g}" for k, v in metrics.items()))
