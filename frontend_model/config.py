"""Configuration of the learned front-end (`model` section of the one config tree)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class ModelConfig(BaseModel):
    """Perceiver encoder and gestalt calibrator settings (paper section 4.1-4.2)."""

    model_config = ConfigDict(extra="forbid")

    num_latents: int = Field(32, gt=0, description="M, latent queries (eq. 5)")
    latent_dim: int = Field(64, gt=0, description="E, latent width (eq. 5)")
    num_iterations: int = Field(2, gt=0, description="T, cross+self attention repeats (eq. 7)")
