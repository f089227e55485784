"""`gpc train`'s logic: simulator pairs -> `frontend_model.train.train` -> validated checkpoint.

After training, the place-recognition threshold is calibrated (best F1) on labelled pairs of
validation runs (`VALIDATION_SEEDS`, disjoint from the training runs and from the benchmark's),
and pose errors are measured there; both go into the checkpoint's config and metrics.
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
from gpc_server.frontend.evaluation import best_f1_threshold, precision_recall, score_poses
from gpc_server.frontend.training_data import (
    QUICK_PLAN,
    VALIDATION_SEEDS,
    WORLDS,
    DataPlan,
    LabelledPairs,
    sample_pairs,
    simulate_keyframes,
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
