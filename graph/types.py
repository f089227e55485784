"""Plain dataclasses where the graph meets the rest of GPC (no GTSAM types cross this line).

Poses are `(x, y, theta)` arrays. Covariances `cov_xyt` are 3x3 in the body (tangent) frame of
the pose they belong to, GTSAM's right-perturbation convention:
T_true = T_est * Exp(e), e ~ N(0, cov).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

MergeState = Literal["unmerged", "merged"]
WORLD_FRAME = "world"


def to_stamp_us(stamp_s: float) -> int:
    """Stamps are matched to the microsecond: agents send the same float stamps."""
    return round(stamp_s * 1e6)


def own_frame(agent_id: str) -> str:
    """Frame label of an unmerged component rooted at `agent_id` (its start pose is the origin)."""
    return f"start:{agent_id}"


@dataclass(frozen=True)
class RelativePoseMeasurement:
    """T_a_b: pose of agent b at stamp_b_s in the body frame of agent a at stamp_a_s.

    Filled by the learned front-end (eq. (18)'s x_ij^*) or by scan matching; agent_a == agent_b is
    an intra-agent loop closure. `confidence` in [0, 1]; `provenance` says who made it.
    """

    agent_a: str
    agent_b: str
    stamp_a_s: float
    stamp_b_s: float
    T_a_b_xyt: np.ndarray
    cov_xyt: np.ndarray
    confidence: float = 1.0
    provenance: str = "unknown"


@dataclass(frozen=True)
class PoseEstimate:
    """Latest estimate of one agent, in `frame` (WORLD_FRAME once merged, else its own frame)."""

    agent_id: str
    stamp_s: float
    xyt: np.ndarray
    cov_xyt: np.ndarray
    frame: str
    merge_state: MergeState


@dataclass(frozen=True)
class Trajectory:
    """Keyframe poses of one agent: stamps_s (N,), xyt (N, 3), in `frame`."""

    agent_id: str
    stamps_s: np.ndarray
    xyt: np.ndarray
    frame: str


@dataclass(frozen=True)
class Rejection:
    """An inter-agent or loop factor that was not committed, and why."""

    kind: str
    agent_a: str
    agent_b: str
    stamp_a_s: float
    stamp_b_s: float
    reason: str
    mahalanobis_sq: float | None = None
    threshold: float | None = None
    provenance: str = ""


@dataclass
class MergeInfo:
    """Merge state of one agent, and the factors that merged its frame into another."""

    state: MergeState
    frame: str
    merged_by: list[str] = field(default_factory=list)
