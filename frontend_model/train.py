"""Training loop and checkpoints of the GPC model. The data come from the caller (`PairBatch`):
this module never simulates; `gpc train` feeds it simulator pairs.

Per lidar pair (scan a, scan b, true T_a_b = (t, theta)) the loss has three parts:
- candidate cross-entropy: the true hypothesis (u* = R(theta)^T t, yaw* = theta in bins) against
  wrong translations around it (`translation_candidates`, std `translation_jitter_m`) times all M
  sector rotations plus two wrong in-sector yaws, all scored by s * g(Z_a, Z_b o x), eq. (14);
- relaxed pose loss (variant gpc only): the Gumbel-softmax sample over the same candidates at the
  annealed temperature tau_t = tau_start (tau_end / tau_start)^(t / (steps - 1)) gives an
  expected pose; its squared error to the truth (metres, and unit yaw vectors) back-propagates
  through the relaxation (no_gumbel, greedy, has no such gradient);
- place recognition InfoNCE between the descriptors of a and b over the batch (also radio).
Radio pairs train the shared encoder through the InfoNCE term only (no pose supervision: the
batch's radio T_a_b is not needed).
"""

from __future__ import annotations

import io
import logging
import math
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np
import torch
import torch.nn.functional as F

from api.errors import ModelError
from frontend_model.calibrator import (
    SensorParams,
    hypothesis_poses,
    observe,
    prepare_hypotheses,
)
from frontend_model.config import ModelConfig
from frontend_model.model import GPCModel, gumbel_softmax, roll_latents

log = logging.getLogger(__name__)
CHECKPOINT_FORMAT = 1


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


@dataclass
class TrainResult:
    model: GPCModel
    losses: list[dict[str, float]]
    metrics: dict[str, float]


def temperature(config: ModelConfig, step: int, steps: int) -> float:
    """Annealed Gumbel-softmax temperature (exponential from tau_start to tau_end)."""
    frac = step / max(steps - 1, 1)
    return config.gumbel_tau_start * (config.gumbel_tau_end / config.gumbel_tau_start) ** frac


def training_hypotheses(
    T_a_b: np.ndarray, config: ModelConfig, rng: np.random.Generator
) -> np.ndarray:
    """(C, 3) hypotheses (u_x, u_y, yaw_bins) for one pair; row 0 is the truth."""
    tr, bins, per = config.train, config.polar_bins, config.bins_per_sector
    x, y, th = T_a_b
    c, s = math.cos(th), math.sin(th)
    u_true = np.array([c * x + s * y, -s * x + c * y])  # R(theta)^T t
    jitter = rng.normal(0.0, tr.translation_jitter_m, (tr.translation_candidates, 2))
    norm = np.linalg.norm(jitter, axis=1, keepdims=True).clip(min=1e-9)
    jitter *= np.maximum(norm, 0.2) / norm  # wrong hypotheses at least 0.2 m off the truth
    us = np.concatenate([u_true[None], u_true + jitter])  # (1 + J, 2)
    yaw_true = round(th * bins / (2 * math.pi))
    inner = rng.choice(np.r_[-(per // 2) : 0, 1 : per // 2 + 1], size=2, replace=False)
    yaws = np.r_[yaw_true + per * np.arange(config.num_latents), yaw_true + inner]  # (M + 2,)
    uu = np.repeat(us, len(yaws), axis=0)
    return np.concatenate([uu, np.tile(yaws, len(us))[:, None]], axis=1).astype(np.float64)


def _lidar_losses(
    model: GPCModel, batch: PairBatch, rng: np.random.Generator, tau: float, gen: torch.Generator
) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
    cfg = model.config
    bins, per = cfg.polar_bins, cfg.bins_per_sector
    obs_a = [observe(s, batch.sensor, bins=bins) for s in batch.scans_a]
    obs_b = [observe(s, batch.sensor, bins=bins) for s in batch.scans_b]
    kind = obs_a[0].kind
    hyps = [training_hypotheses(T, cfg, rng) for T in batch.T_a_b]
    prepared = [
        prepare_hypotheses(o, h, bins=bins, per_sector=per)
        for o, h in zip(obs_b, hyps, strict=True)
    ]
    grids = [o.polar for o in obs_a] + [o.polar for o in obs_b] + [p[0] for p in prepared]
    sizes = [len(p[0]) for p in prepared]
    z = model.encode_lidar(
        torch.from_numpy(np.concatenate([g.reshape(-1, *g.shape[-2:]) for g in grids])), kind
    )
    n = len(obs_a)
    za, zb, zmoved = z[:n], z[n : 2 * n], torch.split(z[2 * n :], sizes)
    ce, pose, top1 = [], [], []
    for i, (moved_z, (_, inverse, k)) in enumerate(zip(zmoved, prepared, strict=True)):
        zc = roll_latents(moved_z[torch.from_numpy(inverse)], torch.from_numpy(k))  # (C, M, E)
        logits = model.candidate_logits(za[i : i + 1], zc[None])[0]  # (C,)
        ce.append(F.cross_entropy(logits[None], torch.zeros(1, dtype=torch.long)))
        top1.append((logits.argmax() == 0).float())
        if cfg.variant == "gpc" and cfg.train.pose_loss_weight > 0:
            poses = torch.from_numpy(hypothesis_poses(hyps[i], bins)).float()  # (C, 3)
            w = gumbel_softmax(logits, tau=tau, hard=False, generator=gen)  # (C,)
            t_hat = w @ poses[:, :2]
            yaw_hat = w @ torch.stack([poses[:, 2].cos(), poses[:, 2].sin()], 1)
            truth = torch.from_numpy(batch.T_a_b[i]).float()
            yaw_true = torch.stack([truth[2].cos(), truth[2].sin()])
            pose.append(((t_hat - truth[:2]) ** 2).sum() + ((yaw_hat - yaw_true) ** 2).sum())
    losses = {"ce": torch.stack(ce).mean()}
    if pose:
        losses["pose"] = torch.stack(pose).mean()
    losses["top1"] = torch.stack(top1).mean().detach()
    return losses, za, zb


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
) -> TrainResult:
    """Train from an iterable of PairBatch (one per step; a list is cycled), seeded by
    `config.train.seed`. Logs losses; writes a checkpoint with config and metrics if asked."""
    tr = config.train
    steps = tr.quick_steps if quick else tr.steps
    torch.manual_seed(tr.seed)
    rng = np.random.default_rng(tr.seed)
    gen = torch.Generator().manual_seed(tr.seed)
    model = GPCModel(config=config).train()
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
        else:
            parts, za, zb = _lidar_losses(model, batch, rng, tau, gen)
        if len(za) > 1:
            parts["nce"] = info_nce(za, zb, model, tr.descriptor_temperature)
        total = (
            parts.get("ce", torch.zeros(()))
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
    model.eval()
    tail = history[-10:]
    metrics = {
        "steps": float(len(history)),
        "seconds": time.perf_counter() - started,
        "final_loss": float(np.mean([h["loss"] for h in tail])) if tail else float("nan"),
        "final_top1": float(np.mean([h.get("top1", np.nan) for h in tail])) if tail else 0.0,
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
) -> None:
    """A checkpoint of plain types only, so `torch.load(weights_only=True)` reads it."""
    payload = {
        "format": CHECKPOINT_FORMAT,
        "config": model.config.model_dump(mode="json"),
        "state_dict": model.state_dict(),
        "metrics": dict(metrics),
        "losses": [float(h["loss"]) for h in losses or []],
    }
    torch.save(payload, target)


def load_checkpoint(source: str | Path | BinaryIO) -> tuple[GPCModel, dict]:
    """Rebuild the model with the config it was trained with; returns (model, payload)."""
    try:
        payload = torch.load(source, weights_only=True, map_location="cpu")
    except (OSError, RuntimeError, io.UnsupportedOperation) as exc:
        raise ModelError(f"cannot read checkpoint {source!r}: {exc}") from exc
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise ModelError(f"{source!r} is not a GPC checkpoint of format {CHECKPOINT_FORMAT}")
    model = GPCModel(config=ModelConfig(**payload["config"]))
    model.load_state_dict(payload["state_dict"])
    return model.eval(), payload
