"""Configuration of the back-end (`graph` section of the one config tree in gpc_server/config.py).

Kept here, as plain pydantic, so that `graph/` needs nothing above it.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class GraphConfig(BaseModel):
    """iSAM2 back-end settings. Sigmas are 1-sigma, in metres and radians."""

    model_config = ConfigDict(extra="forbid")

    prior_sigma_xy_m: float = Field(0.01, gt=0)
    prior_sigma_theta_rad: float = Field(0.01, gt=0)
