"""Plain results of the front-end, the only things `gpc_server` needs to read from it.

No torch tensors cross this boundary: numpy arrays and floats only, so `graph/` can turn them into
relative-pose factors without importing torch.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class RelativePose:
    """The pose of agent b's scan frame in agent a's scan frame, eq. (14): `aTb`.

    `T_a_b` is (x_m, y_m, theta_rad): a point p_b in b's frame is `R(theta) p_b + (x, y)` in a's
    frame. `cov_xyt` is its 3x3 covariance in the same (x, y, theta) order. `confidence` is in
    [0, 1] (the gestalt similarity g of the chosen alignment). `provenance` names the method and
    the sensor, e.g. "gpc:lidar2d"; for radio it is "gpc:radio:world_xy": x, y are the
    displacement in the beacon (world) frame, theta is 0 with sigma `radio_yaw_sigma_rad`.
    """

    agent_a: str
    agent_b: str
    stamp_a_s: float
    stamp_b_s: float
    T_a_b: np.ndarray
    cov_xyt: np.ndarray
    confidence: float
    provenance: str
    extras: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if np.shape(self.T_a_b) != (3,) or np.shape(self.cov_xyt) != (3, 3):
            raise ValueError("T_a_b must be (3,) and cov_xyt (3, 3)")


@dataclass(frozen=True)
class ConsensusResult:
    """Eq. (15): agent poses in the anchor agent's frame and the mutually consistent pairs."""

    T_anchor_agent: dict[str, np.ndarray]
    relative: list[RelativePose]
    iterations: int
    converged: bool
