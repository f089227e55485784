"""`gpc train`'s logic: simulator pairs -> `frontend_model.train.train` -> validated checkpoint.

After training, the place-recognition threshold is calibrated (best F1) on labelled pairs of
validation runs (`VALIDATION_SEEDS`, disjoint from the training runs and from the benchmark's),
and pose errors are measured there; both go into the checkpoint's config and metrics.

`adapt` fine-tunes trained weights on a real laser log (`gpc train --adapt carmen:NAME`),
self-supervised from the log's odometry (`training_data.odometry_pairs`), and validates on the
same simulated validation runs: the log's relations are never read here.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from frontend_model.calibrator import Calibrator, observe
from frontend_model.config import ModelConfig
from frontend_model.model import GPCModel
from frontend_model.train import TrainResult, save_checkpoint, train
from gpc_server.config import GPCConfig
from gpc_server.frontend.evaluation import best_f1_threshold, precision_recall, score_poses
from gpc_server.frontend.training_data import (
    QUICK_PLAN,
    VALIDATION_SEEDS,
    WORLDS,
    DataPlan,
    LabelledPairs,
    odometry_pairs,
    sample_pairs,
    simulate_keyframes,
    to_batches,
    training_batches,
)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FitResult:
    model: GPCModel
    metrics: dict[str, float]
    losses: list[dict[str, float]]


def validation_pairs(*, quick: bool, seed: int = 0) -> list[LabelledPairs]:
    """Labelled lidar2d pairs (half overlapping) from one validation run per world (quick: one
    small indoor run)."""
    rng = np.random.default_rng(seed)
    count, agents, steps = (3, 4, 200) if quick else (40, 8, 600)
    out = []
    for k, world in enumerate(("indoor",) if quick else WORLDS):
        kf = simulate_keyframes(
            world, "lidar2d", VALIDATION_SEEDS.start + k, agents=agents, steps=steps
        )
        out.append(sample_pairs(kf, rng, positives=count, negatives=count))
    return out


def validate(model: GPCModel, pairs: list[LabelledPairs]) -> tuple[float, dict[str, float]]:
    """(place threshold, metrics) of a model on labelled pairs."""
    cal = Calibrator(model=model)
    scores, labels, T_hat, T_true = [], [], [], []
    for p in pairs:
        bins = model.config.polar_bins
        da = cal.descriptors([observe(s, p.sensor, bins=bins) for s in p.scans_a])
        db = cal.descriptors([observe(s, p.sensor, bins=bins) for s in p.scans_b])
        scores.append((da * db).sum(-1))
        labels.append(p.overlap)
        for i in np.flatnonzero(p.overlap):
            T_hat.append(cal.calibrate(p.scans_a[i], p.scans_b[i], p.sensor).T_a_b)
            T_true.append(p.T_a_b[i])
    s, lab = np.concatenate(scores), np.concatenate(labels)
    threshold = best_f1_threshold(s, lab)
    precision, recall = precision_recall(s, lab, threshold)
    pose = score_poses(np.array(T_hat), np.array(T_true))
    metrics = {
        "val_place_threshold": threshold,
        "val_precision": precision,
        "val_recall": recall,
        "val_yaw_err_median_deg": pose.yaw_err_median_deg,
        "val_yaw_err_p95_deg": pose.yaw_err_p95_deg,
        "val_trans_err_median_m": pose.trans_err_median_m,
        "val_pairs": float(pose.pairs),
    }
    return threshold, metrics


def fit(
    config: ModelConfig,
    *,
    quick: bool = False,
    checkpoint: str | Path | None = None,
    threads: int = 2,
    plan: DataPlan | None = None,
) -> FitResult:
    """Train on simulator pairs (seeded by config.train.seed), validate, write the checkpoint."""
    torch.set_num_threads(threads)
    started = time.perf_counter()
    plan = plan or (QUICK_PLAN if quick else DataPlan())
    tr = config.train
    batches = training_batches(seed=tr.seed, batch_size=tr.batch_size, plan=plan)
    log.info("%d training batches in %.1f s", len(batches), time.perf_counter() - started)
    snapshot = None if checkpoint is None else Path(str(checkpoint) + ".snapshot")
    result: TrainResult = train(batches, config=config, quick=quick, snapshot=snapshot)
    threshold, val = validate(result.model, validation_pairs(quick=quick, seed=tr.seed))
    model = result.model
    model.config = model.config.model_copy(
        update={"place_threshold": float(np.clip(threshold, -1, 1))}
    )
    metrics = result.metrics | val | {"total_seconds": time.perf_counter() - started}
    log.info("validation %s", " ".join(f"{k}={v:.3f}" for k, v in val.items()))
    if checkpoint is not None:
        save_checkpoint(checkpoint, model=model, metrics=metrics, losses=result.losses)
    return FitResult(model=model, metrics=metrics, losses=result.losses)


def adapt(
    init: GPCModel,
    log_name: str,
    cfg: GPCConfig,
    *,
    quick: bool = False,
    checkpoint: str | Path | None = None,
    threads: int = 2,
) -> FitResult:
    """Fine-tune `init` on the laser log `carmen:NAME` (`model.train.adapt`), validate on the
    simulated validation runs, recalibrate the place threshold, write the checkpoint.

    The checkpoint's provenance names the log and the last scan the fine-tune used
    (`until_index`), so `gpc bench frontend` can score it on the relations after that scan.
    """
    from gpc_server.datasets.carmen import load_carmen_log

    torch.set_num_threads(threads)
    started = time.perf_counter()
    name = log_name.partition(":")[2] or log_name
    settings = cfg.model.train.adapt
    tr = cfg.model.train.model_copy(update={"steps": settings.steps, "lr": settings.lr})
    # a fine-tune: the temperature stays where the main training ended (`AdaptSettings`)
    config = init.config.model_copy(
        update={"train": tr, "gumbel_tau_start": init.config.gumbel_tau_end}
    )
    log_ = load_carmen_log(name, cfg)
    until = int(settings.until_frac * len(log_.scan_stamps_s))
    rng = np.random.default_rng(tr.seed)
    real = to_batches(
        odometry_pairs(
            log_,
            rng,
            count=64 if quick else settings.pairs,
            until_index=until,
            max_gap_scans=settings.max_gap_scans,
            max_dist_m=settings.max_dist_m,
        ),
        tr.batch_size,
    )
    plan = QUICK_PLAN
    if not quick:
        plan = DataPlan(
            lidar2d_runs=settings.sim_runs, radio_runs=1, lidar3d_runs=0, batches_per_run=20
        )
    sim = training_batches(seed=tr.seed + 1, batch_size=tr.batch_size, plan=plan)
    if not real or not sim:
        raise ValueError(f"carmen:{name} gave {len(real)} odometry batches: too few scans")
    steps = tr.quick_steps if quick else tr.steps
    # real and simulated batches in turn
    batches = [
        real[k // 2 % len(real)] if k % 2 == 0 else sim[k // 2 % len(sim)] for k in range(steps)
    ]
    log.info(
        "%d real and %d simulated batches in %.1f s",
        len(real),
        len(sim),
        time.perf_counter() - started,
    )
    result = train(batches, config=config, quick=quick, init=init)
    threshold, val = validate(result.model, validation_pairs(quick=quick, seed=tr.seed))
    model = result.model
    model.config = model.config.model_copy(
        update={"place_threshold": float(np.clip(threshold, -1, 1))}
    )
    metrics = result.metrics | val | {"total_seconds": time.perf_counter() - started}
    provenance: dict[str, str | int | float] = {
        "adapted_on": f"carmen:{name}",
        "until_index": until,
        "until_stamp_s": float(log_.scan_stamps_s[until - 1]),
        "real_pairs": int(sum(len(b.T_a_b) for b in real)),
    }
    log.info("validation %s", " ".join(f"{k}={v:.3f}" for k, v in val.items()))
    if checkpoint is not None:
        save_checkpoint(
            checkpoint, model=model, metrics=metrics, losses=result.losses, provenance=provenance
        )
    return FitResult(model=model, metrics=metrics, losses=result.losses)
