"""Configuration of the learned front-end (`model` section of the one config tree).

Every length is in metres (`_m`), every angle in radians (`_rad`), every RSSI in dBm (`_dbm`).
A checkpoint stores `ModelConfig.model_dump()`, so a model always rebuilds with the settings it
was trained with.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

Variant = Literal["gpc", "no_perceiver", "no_gumbel", "no_gestalt"]


class AdaptSettings(BaseModel):
    """`gpc train --adapt LOG`: the main weights fine-tuned on a real laser log, self-supervised
    from its odometry (issue 4 allows the log's odometry, never its relations).

    Pairs are scan i and scan j = i + 1..`max_gap_scans` of the first `until_frac` of the log,
    labelled with the odometry between them where it moved at most `max_dist_m` (over a few
    seconds odometry is good to centimetres); every other step is a simulated batch, so the
    model keeps what it learned there. The temperature stays at the end of the main training's
    (`gumbel_tau_end`) and the learning rate is a tenth of it: a fine-tune, not a restart.
    """

    model_config = ConfigDict(extra="forbid")

    steps: int = Field(1500, gt=0, description="optimizer steps of the fine-tune")
    lr: float = Field(1e-4, gt=0)
    until_frac: float = Field(
        0.6, gt=0, lt=1, description="the fine-tune uses scans before this fraction of the log"
    )
    pairs: int = Field(12000, gt=0, description="odometry pairs drawn (before the distance cut)")
    max_gap_scans: int = Field(60, gt=0, description="j - i of a pair, at most")
    max_dist_m: float = Field(1.5, gt=0, description="odometry distance of a pair, at most")
    sim_runs: int = Field(2, ge=0, description="simulated lidar2d runs per world mixed in")


class TrainSettings(BaseModel):
    """Settings of `frontend_model.train.train` (the loop; data come from the caller)."""

    model_config = ConfigDict(extra="forbid")

    seed: int = 0
    steps: int = Field(3000, gt=0, description="optimizer steps of a full run")
    quick_steps: int = Field(4, gt=0, description="optimizer steps in quick mode (tests)")
    batch_size: int = Field(16, gt=0, description="scan pairs per step")
    lr: float = Field(1e-3, gt=0)
    weight_decay: float = Field(1e-4, ge=0)
    grad_clip: float = Field(1.0, gt=0)
    translation_candidates: int = Field(
        8, ge=1, description="wrong translation hypotheses per pair, besides the true one"
    )
    translation_jitter_m: float = Field(
        1.0, gt=0, description="std of the wrong translation hypotheses around the truth"
    )
    pose_loss_weight: float = Field(0.2, ge=0, description="weight of the relaxed-pose loss")
    descriptor_loss_weight: float = Field(0.2, ge=0, description="weight of the InfoNCE loss")
    descriptor_temperature: float = Field(0.1, gt=0)
    log_every: int = Field(10, gt=0)
    adapt: AdaptSettings = AdaptSettings()


class ModelConfig(BaseModel):
    """Perceiver encoder and gestalt calibrator settings (paper section 4.1-4.2).

    Defaults are sized for the CPU: M = A = 90 (one latent per 4-degree polar bin, so every yaw
    bin is a roll of the latents and the yaw search costs no encoding; a parabola through the
    neighbouring rolls gives sub-bin yaw), E = 32, T = 2. On one core an encoding takes about
    0.5 ms and a pair search (25 moves, then 2 levels of up to 4 x 9) tens of ms; `gpc bench
    frontend` measures it.
    """

    model_config = ConfigDict(extra="forbid")

    variant: Variant = Field(
        "gpc",
        description="gpc, or an ablation: no_perceiver (CNN encoder), no_gumbel (greedy "
        "argmax), no_gestalt (random candidate matching)",
    )
    # --- encoder, eq. (5)-(7)
    num_latents: int = Field(90, gt=0, description="M, latent queries = azimuth sectors (eq. 5)")
    latent_dim: int = Field(32, gt=0, description="E = D, latent and byte width (eq. 5)")
    num_iterations: int = Field(2, gt=0, description="T, cross+self attention repeats (eq. 7)")
    num_heads: int = Field(2, gt=0, description="heads of the latent self-attention (eq. 6)")
    ffn_mult: int = Field(2, gt=0, description="FFN hidden width / E (eq. 6)")
    fourier_bands: int = Field(8, gt=0, description="frequencies of the relative-angle features")
    polar_bins: int = Field(90, gt=0, description="A, azimuth bins a lidar scan is binned into")
    lidar3d_rows: int = Field(16, gt=0, description="rows of a 3D range image (Lidar3DParams)")
    range_scale_m: float = Field(30.0, gt=0, description="range that maps to 1 in byte features")
    rssi_floor_dbm: float = Field(-100.0, description="RSSI at or below this is no reception")
    rssi_ref_dbm: float = Field(-40.0, description="RSSI that maps to 1 in byte features")
    beacon_scale_m: float = Field(50.0, gt=0, description="length scale of beacon embeddings")
    descriptor_dim: int = Field(64, gt=0, description="width of the place-recognition descriptor")
    # --- gestalt similarity, eq. (8)-(13)
    alpha_init: tuple[float, float, float, float, float] = Field(
        (0.3, 0.7, 0.3, 0.4, 0.2),
        description="proximity, similarity, continuity, closure, symmetry (paper sect. 5.5)",
    )
    score_scale_init: float = Field(30.0, gt=0, description="initial logit scale on g (eq. 14)")
    # --- calibrator, eq. (14)
    gumbel_tau_start: float = Field(1.0, gt=0, description="Gumbel-softmax temperature, step 0")
    gumbel_tau_end: float = Field(0.1, gt=0, description="temperature at the last train step")
    search_radius_m: float = Field(3.0, gt=0, description="half-width of the translation search")
    search_step_m: float = Field(1.5, gt=0, description="coarse translation grid step")
    search_levels: int = Field(3, ge=1, description="coarse-to-fine levels; step halves each")
    search_top_k: int = Field(4, ge=1, description="hypotheses refined at each finer level")
    min_sigma_xy_m: float = Field(0.05, gt=0, description="floor of the translation sigma")
    min_sigma_rad: float = Field(math.radians(1.0), gt=0, description="floor of the yaw sigma")
    radio_yaw_sigma_rad: float = Field(math.pi, gt=0, description="yaw sigma of a radio pair")
    radio_grid_step_m: float = Field(0.5, gt=0, description="position grid step, radio search")
    place_threshold: float = Field(0.8, ge=-1, le=1, description="descriptor cosine for a match")
    # --- consensus, eq. (15)
    consensus_max_iters: int = Field(100, gt=0)
    consensus_tol: float = Field(1e-6, gt=0, description="stop when no pose moves more (m, rad)")
    train: TrainSettings = TrainSettings()

    @model_validator(mode="after")
    def _sectors_fit_bins(self) -> ModelConfig:
        if self.polar_bins % self.num_latents:
            raise ValueError(
                f"polar_bins={self.polar_bins} is not a multiple of num_latents="
                f"{self.num_latents}: rotation by one sector must be a whole number of bins"
            )
        if self.latent_dim % self.num_heads:
            raise ValueError(f"latent_dim={self.latent_dim} must be a multiple of num_heads")
        if self.num_latents < 2:
            raise ValueError("num_latents must be at least 2 (eq. 11-13 need neighbours)")
        return self

    @property
    def bins_per_sector(self) -> int:
        return self.polar_bins // self.num_latents
