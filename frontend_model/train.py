"""Training loop and checkpoints of the GPC model. The data come from the caller (`PairBatch`):
this module never simulates; `gpc train` feeds it simulator pairs.

Per lidar pair (scan a, scan b, true T_a_b = (t, theta)) the loss has three parts:
- candidate cross-entropy: the true hypothesis (u* = R(theta)^T t, yaw* = theta in bins) against
  wrong translations around it (`translation_candidates`, at scales from 0.25 to 2 times
  `translation_jitter_m`) and two wrong in-sector yaws (when A / M > 1), each move times all M
  sector rotations, all scored by s * g(Z_a, Z_b o x), eq. (14), through `ring_logits`;
- relaxed pose loss (variant gpc only): the Gumbel-softmax sample over the same candidates at the
  annealed temperature tau_t = tau_start (tau_end / tau_start)^(t / (steps - 1)) gives an
  expected pose; its squared error to the truth (metres, and unit yaw vectors) back-propagates
  through the relaxation (no_gumbel, greedy, has no such gradient);
- place recognition InfoNCE between the descriptors of a and b over the batch (also radio).
Radio pairs train the shared encoder through InfoNCE and, when the batch carries the receivers'
positions in the beacon frame (`PairBatch.xy_a_m`), through the radio form of eq. (14): the real
scan against scans re-synthesised at the true and at wrong positions (`scans.synth_rssi`),
cross-entropy on s * g, the search `Calibrator.locate_radio` runs at inference.
"""

from __future__ import annotations

import io
import logging
import math
import pickle  # for its error type only: checkpoints load with weights_only=True
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np
import torch
import torch.nn.functional as F

from api.errors import ModelError
from api.schemas import RadioParams
from frontend_model import scans
from frontend_model.calibrator import (
    SensorParams,
    candidate_hypotheses,
    hypothesis_poses,
    move_grids,
    observe,
)
from frontend_model.config import ModelConfig
from frontend_model.model import GPCModel, gumbel_softmax

log = logging.getLogger(__name__)
CHECKPOINT_FORMAT = 1
DEFAULT_WEIGHTS = Path(__file__).parent / "weights" / "gpc.pt"
# the main weights fine-tuned on the first 60 % of the Intel lab log, self-supervised from its
# odometry (`gpc train --adapt carmen:intel`): for real 180-degree lasers
ADAPTED_WEIGHTS = DEFAULT_WEIGHTS.with_name("gpc_carmen.pt")


@dataclass(frozen=True)
class PairBatch:
    """B scan pairs of one sensor with their true relative pose.

    `scans_a`, `scans_b`: (B, K) wire values (lidar ranges in metres, 0.0 = no return; radio
    RSSI in dBm), as in `api.schemas.Scan.values()`. `T_a_b`: (B, 3) pose of b's scan frame in
    a's, (x_m, y_m, theta_rad).
    """

    sensor: SensorParams
    scans_a: np.ndarray
    scans_b: np.ndarray
    T_a_b: np.ndarray
    xy_a_m: np.ndarray | None = None  # (B, 2) radio: receiver positions in the beacon frame
    xy_b_m: np.ndarray | None = None


@dataclass
class TrainResult:
    model: GPCModel
    losses: list[dict[str, float]]
    metrics: dict[str, float]


def temperature(config: ModelConfig, step: int, steps: int) -> float:
    """Annealed Gumbel-softmax temperature (exponential from tau_start to tau_end)."""
    frac = step / max(steps - 1, 1)
    return config.gumbel_tau_start * (config.gumbel_tau_end / config.gumbel_tau_start) ** frac


JITTER_SCALES = (0.25, 0.5, 1.0, 2.0)  # times translation_jitter_m: near and far negatives


def training_moves(
    T_a_b: np.ndarray, config: ModelConfig, rng: np.random.Generator
) -> tuple[np.ndarray, int]:
    """(U, 3) moves (u_x, u_y, n) for one pair and the index of the true hypothesis among the
    U x M candidates `candidate_hypotheses(moves)`; move 0 is the true (u*, n*)."""
    tr, bins, per = config.train, config.polar_bins, config.bins_per_sector
    x, y, th = T_a_b
    c, s = math.cos(th), math.sin(th)
    u_true = np.array([c * x + s * y, -s * x + c * y])  # R(theta)^T t
    scale = rng.choice(JITTER_SCALES, size=(tr.translation_candidates, 1))
    jitter = rng.normal(0.0, 1.0, (tr.translation_candidates, 2)) * scale * tr.translation_jitter_m
    norm = np.linalg.norm(jitter, axis=1, keepdims=True).clip(min=1e-9)
    jitter *= np.maximum(norm, 0.1) / norm  # wrong hypotheses at least 0.1 m off the truth
    us = np.concatenate([u_true[None], u_true + jitter])  # (1 + J, 2)
    yaw_true = round(th * bins / (2 * math.pi)) % bins
    n_true, k_true = yaw_true % per, yaw_true // per
    ns = [n_true]
    if per > 1:
        inner = rng.choice(np.r_[-(per // 2) : 0, 1 : per // 2 + 1], size=2, replace=False)
        ns += [int((n_true + d) % per) for d in inner]
    moves = np.array([(ux, uy, n) for ux, uy in us for n in ns], dtype=np.float64)
    return moves, int(k_true)


def _lidar_losses(
    model: GPCModel, batch: PairBatch, rng: np.random.Generator, tau: float, gen: torch.Generator
) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
    cfg = model.config
    bins, per, m = cfg.polar_bins, cfg.bins_per_sector, cfg.num_latents
    obs_a = [observe(s, batch.sensor, bins=bins) for s in batch.scans_a]
    obs_b = [observe(s, batch.sensor, bins=bins) for s in batch.scans_b]
    kind, n = obs_a[0].kind, len(obs_a)
    prepared = [training_moves(T, cfg, rng) for T in batch.T_a_b]
    u = len(prepared[0][0])
    grids = [o.grid[None] for o in obs_a] + [o.grid[None] for o in obs_b]
    grids += [move_grids(o, mv, bins=bins) for o, (mv, _) in zip(obs_b, prepared, strict=True)]
    z = model.encode_lidar(torch.from_numpy(np.concatenate(grids)), kind)  # (2B + B U, M, E)
    za, zb = z[:n], z[n : 2 * n]
    zmoved = z[2 * n :].reshape(n, u, m, -1)  # (B, U, M, E)
    logits = model.ring_logits(za, zmoved).reshape(n, u * m)  # (B, U M)
    target = torch.tensor([k for _, k in prepared])  # move 0, roll k*
    losses = {"ce": F.cross_entropy(logits, target)}
    if cfg.variant == "gpc" and cfg.train.pose_loss_weight > 0:
        poses = np.stack(
            [hypothesis_poses(candidate_hypotheses(mv, per, m), bins) for mv, _ in prepared]
        )
        poses_t = torch.from_numpy(poses).float()  # (B, U M, 3)
        w = gumbel_softmax(logits, tau=tau, hard=False, generator=gen)  # (B, U M)
        t_hat = torch.einsum("bc,bcd->bd", w, poses_t[..., :2])
        unit = torch.stack([poses_t[..., 2].cos(), poses_t[..., 2].sin()], -1)
        yaw_hat = torch.einsum("bc,bcd->bd", w, unit)
        truth = torch.from_numpy(np.asarray(batch.T_a_b)).float()
        yaw_true = torch.stack([truth[:, 2].cos(), truth[:, 2].sin()], -1)
        err = ((t_hat - truth[:, :2]) ** 2).sum(-1) + ((yaw_hat - yaw_true) ** 2).sum(-1)
        losses["pose"] = err.mean()
    losses["top1"] = (logits.argmax(-1) == target).float().mean().detach()
    return losses, za, zb


def _radio_pose_loss(
    model: GPCModel, batch: PairBatch, za: torch.Tensor, rng: np.random.Generator
) -> torch.Tensor:
    """Eq. (14) for radio: the real scan against re-synthesised ones at the true (index 0) and
    at wrong receiver positions, cross-entropy on s * g."""
    assert isinstance(batch.sensor, RadioParams) and batch.xy_a_m is not None
    tr = model.config.train
    xy = np.asarray(batch.xy_a_m, dtype=np.float64)  # (B, 2)
    scale = rng.choice(JITTER_SCALES, size=(len(xy), tr.translation_candidates, 1))
    jitter = rng.normal(0.0, 1.0, (len(xy), tr.translation_candidates, 2)) * scale * 2.0
    cands = np.concatenate([xy[:, None], xy[:, None] + jitter], axis=1)  # (B, C, 2)
    rssi = scans.synth_rssi(cands.reshape(-1, 2), batch.sensor)  # (B C, K)
    beacons = torch.tensor(batch.sensor.beacon_xy_m, dtype=torch.float32)
    zc = model.encode_radio(torch.from_numpy(rssi), beacons).reshape(
        *cands.shape[:2], *za.shape[1:]
    )
    logits = model.candidate_logits(za, zc)  # (B, C)
    return F.cross_entropy(logits, torch.zeros(len(xy), dtype=torch.long))


def _radio_latents(model: GPCModel, batch: PairBatch) -> tuple[torch.Tensor, torch.Tensor]:
    obs = observe(batch.scans_a[0], batch.sensor, bins=model.config.polar_bins)
    xy = torch.from_numpy(obs.beacon_xy_m)
    za = model.encode_radio(torch.from_numpy(np.asarray(batch.scans_a, np.float32)), xy)
    zb = model.encode_radio(torch.from_numpy(np.asarray(batch.scans_b, np.float32)), xy)
    return za, zb


def info_nce(za: torch.Tensor, zb: torch.Tensor, model: GPCModel, temp: float) -> torch.Tensor:
    """Symmetric InfoNCE: pair i's descriptors match each other, not the other pairs'."""
    da, db = model.descriptor(za), model.descriptor(zb)
    logits = da @ db.T / temp  # (B, B)
    target = torch.arange(len(da))
    return (F.cross_entropy(logits, target) + F.cross_entropy(logits.T, target)) / 2


def train(
    batches: Iterable[PairBatch],
    *,
    config: ModelConfig,
    quick: bool = False,
    checkpoint: str | Path | BinaryIO | None = None,
    snapshot: str | Path | None = None,
    snapshot_every: int = 250,
    init: GPCModel | None = None,
) -> TrainResult:
    """Train from an iterable of PairBatch (one per step; a list is cycled), seeded by
    `config.train.seed`. Logs losses; writes a checkpoint with config and metrics if asked, and
    a snapshot of the weights every `snapshot_every` steps to `snapshot` (to watch a long run).
    `init`: start from these weights (a fine-tune, `gpc train --adapt`), not from random ones;
    `init` itself is left as it is."""
    tr = config.train
    steps = tr.quick_steps if quick else tr.steps
    torch.manual_seed(tr.seed)
    rng = np.random.default_rng(tr.seed)
    gen = torch.Generator().manual_seed(tr.seed)
    model = GPCModel(config=config).train()
    if init is not None:
        model.load_state_dict(init.state_dict())
    opt = torch.optim.AdamW(model.parameters(), lr=tr.lr, weight_decay=tr.weight_decay)
    history: list[dict[str, float]] = []
    started = time.perf_counter()
    source = iter(batches)
    for step in range(steps):
        batch = next(source, None)
        if batch is None and isinstance(batches, list | tuple):
            source = iter(batches)
            batch = next(source, None)
        if batch is None:
            log.info("batches exhausted after %d steps", step)
            break
        tau = temperature(config, step, steps)
        lr = tr.lr * 0.5 * (1 + math.cos(math.pi * step / steps))  # cosine decay
        for group in opt.param_groups:
            group["lr"] = lr
        if batch.sensor.kind == "radio":
            parts: dict[str, torch.Tensor] = {}
            za, zb = _radio_latents(model, batch)
            if batch.xy_a_m is not None:
                parts["radio_ce"] = _radio_pose_loss(model, batch, za, rng)
        else:
            parts, za, zb = _lidar_losses(model, batch, rng, tau, gen)
        if len(za) > 1:
            parts["nce"] = info_nce(za, zb, model, tr.descriptor_temperature)
        total = (
            parts.get("ce", torch.zeros(()))
            + parts.get("radio_ce", torch.zeros(()))
            + tr.pose_loss_weight * parts.get("pose", torch.zeros(()))
            + tr.descriptor_loss_weight * parts.get("nce", torch.zeros(()))
        )
        opt.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), tr.grad_clip)
        opt.step()
        row = {"step": float(step), "loss": float(total.detach()), "tau": tau, "lr": lr}
        row |= {k: float(v.detach()) for k, v in parts.items()}
        history.append(row)
        if step % tr.log_every == 0 or step == steps - 1:
            log.info("step %d %s", step, " ".join(f"{k}={v:.4f}" for k, v in row.items()))
        if snapshot is not None and step and step % snapshot_every == 0:
            save_checkpoint(snapshot, model=model, metrics={"steps": float(step)})
    model.eval()
    tail = history[-10:]
    metrics = {
        "steps": float(len(history)),
        "seconds": time.perf_counter() - started,
        "final_loss": float(np.mean([h["loss"] for h in tail])) if tail else float("nan"),
        "final_top1": float(np.mean(top1))
        if (top1 := [h["top1"] for h in tail if "top1" in h])
        else float("nan"),
        "score_scale": float(model.log_score_scale.detach().exp()),
    }
    metrics |= {f"alpha_{i}": float(a) for i, a in enumerate(model.gestalt.alpha.detach())}
    if checkpoint is not None:
        save_checkpoint(checkpoint, model=model, metrics=metrics, losses=history)
    return TrainResult(model=model, losses=history, metrics=metrics)


def save_checkpoint(
    target: str | Path | BinaryIO,
    *,
    model: GPCModel,
    metrics: dict[str, float],
    losses: list[dict[str, float]] | None = None,
    provenance: dict[str, str | int | float] | None = None,
) -> None:
    """A checkpoint of plain types only, so `torch.load(weights_only=True)` reads it.
    `provenance`: what else the weights were made from (`gpc train --adapt`: the real log and
    the last scan it used), read back by the benchmark to keep its held-out set apart."""
    payload = {
        "format": CHECKPOINT_FORMAT,
        "config": model.config.model_dump(mode="json"),
        "state_dict": model.state_dict(),
        "metrics": dict(metrics),
        "losses": [float(h["loss"]) for h in losses or []],
        "provenance": dict(provenance or {}),
    }
    torch.save(payload, target)


def load_checkpoint(source: str | Path | BinaryIO) -> tuple[GPCModel, dict]:
    """Rebuild the model with the config it was trained with; returns (model, payload)."""
    try:
        payload = torch.load(source, weights_only=True, map_location="cpu")
    except (
        OSError,
        RuntimeError,
        io.UnsupportedOperation,
        pickle.UnpicklingError,
        EOFError,
    ) as exc:
        raise ModelError(f"cannot read checkpoint {source!r}: {exc}") from exc
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise ModelError(f"{source!r} is not a GPC checkpoint of format {CHECKPOINT_FORMAT}")
    model = GPCModel(config=ModelConfig(**payload["config"]))
    model.load_state_dict(payload["state_dict"])
    return model.eval(), payload


def weights_path(variant: str = "gpc") -> Path:
    """Where the shipped weights of a variant live: `weights/gpc.pt`, and for the one ablation
    that needs its own training (a CNN encoder) `weights/gpc_no_perceiver.pt`. no_gumbel and
    no_gestalt change inference only and run on the main weights."""
    if variant == "no_perceiver":
        return DEFAULT_WEIGHTS.with_name("gpc_no_perceiver.pt")
    return DEFAULT_WEIGHTS


def load_default_model(variant: str = "gpc") -> GPCModel:
    """The weights shipped in the package (`frontend_model/weights/gpc.pt`, made by
    `gpc train`; `variant="no_perceiver"`: `gpc_no_perceiver.pt`, made by `gpc train --variant
    no_perceiver`), read with `torch.load(weights_only=True)`."""
    path = weights_path(variant)
    if not path.is_file():
        flag = "" if path == DEFAULT_WEIGHTS else f" --variant {variant}"
        raise ModelError(
            f"{path} is missing: reinstall gpc, or train with `gpc train{flag} --out {path}`"
        )
    model = load_checkpoint(path)[0]
    if path != DEFAULT_WEIGHTS and model.config.variant != variant:
        raise ModelError(f"{path} holds variant {model.config.variant!r}, not {variant!r}")
    return model


def load_adapted_model() -> tuple[GPCModel, dict]:
    """The main weights fine-tuned on a real laser log (`ADAPTED_WEIGHTS`, made by `gpc train
    --adapt carmen:intel`): (model, the checkpoint's provenance: log, last scan index used)."""
    if not ADAPTED_WEIGHTS.is_file():
        raise ModelError(
            f"{ADAPTED_WEIGHTS} is missing: reinstall gpc, or make it with `gpc train --adapt "
            f"carmen:intel --out {ADAPTED_WEIGHTS}`"
        )
    model, payload = load_checkpoint(ADAPTED_WEIGHTS)
    return model, dict(payload.get("provenance", {}))


def load_weights(name: str) -> tuple[GPCModel, dict]:
    """Weights by name: "main" (`load_default_model`), "adapted" (`load_adapted_model`) or the
    path of a checkpoint `gpc train` wrote -> (model, the checkpoint's provenance)."""
    if name == "main":
        return load_default_model(), {}
    if name == "adapted":
        return load_adapted_model()
    if not Path(name).is_file():
        raise ModelError(f"{name!r} is neither 'main', 'adapted' nor a checkpoint file")
    model, payload = load_checkpoint(name)
    return model, dict(payload.get("provenance", {}))
