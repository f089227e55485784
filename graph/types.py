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


@dataclass(frozen=True, slots=True)
class StepPackets:
    """One stamp of a fleet's odometry and ranges, packed for `FleetGraph.add_step` (build it
    with `FleetGraph.step_packets`; agents are the graph's indices, the order of add_agent).

    Packed because every array a compiled call takes costs dispatch time (graph/agent_state.py):
    `odometry` (k, 12) holds each row's body-frame delta (3,) and its covariance Q (3, 3) row
    by row, `agents` the k rows' agents and then each range's two. The graph's journal keeps
    the object by reference: do not change its arrays after the call.
    """

    stamp_s: float
    odometry: np.ndarray  # (k, 12) float64
    agents: np.ndarray  # (k + 2 r,) int64
    range_m: np.ndarray  # (r,) float64
    range_sigma_m: np.ndarray  # (r,) float64
    # what the range-merge fits read (`FleetGraph.add_range`'s `fit`); None: the ranges' own
    fit_range_m: np.ndarray | None = None  # (r,) float64
    fit_range_sigma_m: np.ndarray | None = None  # (r,) float64

    def __post_init__(self) -> None:
        """Checks the shapes and keeps read-only C-ordered copies: `add_step` hands these
        arrays to compiled code without checking them again."""
        odometry = np.array(self.odometry, dtype=np.float64, order="C")
        agents = np.array(self.agents, dtype=np.int64, order="C")
        range_m = np.array(self.range_m, dtype=np.float64, order="C")
        sigma = np.array(self.range_sigma_m, dtype=np.float64, order="C")
        # getattr: a snapshot written before the fit fields existed restores without them
        # (`gpc_server.service.snapshot` sets the stored fields, then calls this)
        fit_m, fit_sigma = (getattr(self, f, None) for f in ("fit_range_m", "fit_range_sigma_m"))
        # without fit values the fits read the ranges: the same arrays, not copies
        fit_m = range_m if fit_m is None else np.array(fit_m, dtype=np.float64, order="C")
        fit_sigma = sigma if fit_sigma is None else np.array(fit_sigma, dtype=np.float64, order="C")
        if odometry.size == 0:
            odometry = odometry.reshape(0, 12)
        k, r = len(odometry), len(range_m)
        if odometry.ndim != 2 or odometry.shape[1] != 12:
            raise ValueError(
                f"odometry must be (k, 12): delta and Q row by row, got {odometry.shape}"
            )
        if agents.shape != (k + 2 * r,) or sigma.shape != (r,) or range_m.ndim != 1:
            raise ValueError(
                f"agents must be (k + 2 r,) = ({k + 2 * r},) for {k} odometry rows and {r} "
                f"ranges, got {agents.shape}; range_sigma_m ({r},), got {sigma.shape}"
            )
        if not np.isfinite(odometry).all() or not np.isfinite(range_m).all():
            raise ValueError("odometry and ranges must be finite numbers")
        if not (sigma > 0).all() or not np.isfinite(sigma).all():
            raise ValueError("range_sigma_m must be positive and finite")
        if fit_m.shape != range_m.shape or fit_sigma.shape != range_m.shape:
            raise ValueError(f"fit_range_m and fit_range_sigma_m must be ({r},) as range_m")
        if (
            not np.isfinite(fit_m).all()
            or not (fit_sigma > 0).all()
            or not np.isfinite(fit_sigma).all()
        ):
            raise ValueError("fit ranges must be finite, their sigmas positive and finite")
        for name, value in (
            ("stamp_s", float(self.stamp_s)),
            ("odometry", odometry),
            ("agents", agents),
            ("range_m", range_m),
            ("range_sigma_m", sigma),
            ("fit_range_m", fit_m),
            ("fit_range_sigma_m", fit_sigma),
        ):
            if isinstance(value, np.ndarray):
                value.flags.writeable = False
            object.__setattr__(self, name, value)

    @property
    def odometry_agents(self) -> np.ndarray:
        return self.agents[: len(self.odometry)]

    @property
    def range_agents(self) -> np.ndarray:
        return self.agents[len(self.odometry) :].reshape(-1, 2)

    @property
    def delta_xyt(self) -> np.ndarray:
        return self.odometry[:, :3]

    @property
    def cov_xyt(self) -> np.ndarray:
        return self.odometry[:, 3:].reshape(-1, 3, 3)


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
class LatestPose:
    """Latest pose of one agent in `frame`, without its covariance (`FleetGraph.latest_poses`)."""

    agent_id: str
    stamp_s: float
    xyt: np.ndarray
    frame: str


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
