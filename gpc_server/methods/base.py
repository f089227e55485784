"""What every localization method is: an online estimator fed packets in arrival order.

The same estimator object serves `gpc replay` (all packets of a run log, then `trajectories`)
and a live fleet in the service (packets as they arrive, `latest` after each batch), so a
replayed run and a streamed run reach the same estimates.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np

from api.schemas import AgentSpec, MeasurementPacket
from gpc_server.config import GPCConfig
from gpc_server.runlog import RunLog, RunMeta
from gpc_server.trajectory import Trajectory

MergeState = Literal["unmerged", "merged"]


@dataclass(frozen=True)
class AgentEstimate:
    """The latest pose of one agent: what `GET /v1/fleets/{id}/poses` returns per agent."""

    agent_id: str
    stamp_s: float
    xyt: np.ndarray  # (3,) x_m, y_m, theta_rad in `frame`
    cov_xyt: np.ndarray  # (3, 3) body-frame tangent covariance (GTSAM convention)
    frame: str  # "world", or the agent's own start frame while unmerged
    merge_state: MergeState


class Estimator(Protocol):
    """An online localization method."""

    def add_agent(self, spec: AgentSpec) -> None:
        """Register an agent before its first packet."""

    def ingest(self, packet: MeasurementPacket) -> None:
        """Apply one packet; packets of one agent arrive in `seq` order."""

    def latest(self) -> dict[str, AgentEstimate]:
        """The latest estimate of every agent that has sent a packet."""

    def trajectories(self) -> dict[str, Trajectory]:
        """The (smoothed) estimate at every packet stamp of every agent, with covariances."""

    def stats(self) -> dict[str, Any]:
        """Method-specific counters (factors added, rejected, merges ...), JSON-serialisable."""


EstimatorFactory = Callable[[RunMeta, GPCConfig], Estimator]


@dataclass
class MethodResult:
    """Per-agent estimates (one pose per packet stamp) and method-specific statistics."""

    estimates: dict[str, Trajectory]
    stats: dict[str, Any] = field(default_factory=dict)


def run_estimator(estimator: Estimator, run: RunLog) -> MethodResult:
    """Register the run's agents, feed every packet in arrival order, collect the result."""
    for spec in run.header.agents:
        estimator.add_agent(spec)
    for packet in run.packets:
        estimator.ingest(packet)
    return MethodResult(estimates=estimator.trajectories(), stats=estimator.stats())
