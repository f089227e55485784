"""Tiny named fixtures for the front-end: seeded polygon rooms ray-cast analytically (numpy)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from synthetic_scans import random_room

from api.schemas import Lidar2DParams, Lidar3DParams
from frontend_model.config import ModelConfig, TrainSettings


@pytest.fixture(autouse=True)
def one_thread() -> None:
    torch.set_num_threads(1)


@pytest.fixture
def lidar2d_params() -> Lidar2DParams:
    return Lidar2DParams()


@pytest.fixture
def lidar3d_params() -> Lidar3DParams:
    return Lidar3DParams()


@pytest.fixture
def tiny_model_config() -> ModelConfig:
    """Small and fast: M = 12 sectors of 30 bins, E = 32, one repeat."""
    return ModelConfig(
        num_latents=12,
        polar_bins=360,
        latent_dim=32,
        num_iterations=1,
        num_heads=2,
        fourier_bands=6,
        search_radius_m=1.0,
        search_step_m=0.5,
        search_levels=2,
        search_top_k=2,
        train=TrainSettings(batch_size=4, translation_candidates=3, quick_steps=3, log_every=1),
    )


@pytest.fixture
def room(request) -> np.ndarray:
    return random_room(np.random.default_rng(7))
