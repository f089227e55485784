"""HTTP request and response schemas (`XCreate` in, `XPublic` out).

The measurement packets themselves are the wire contract of `api/schemas.py`; these models only
wrap them for the routes.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from api.schemas import AgentSpec, MeasurementPacket, Pose2D


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class FleetCreate(_Model):
    """A new fleet. `meta` is the run meta of the estimator (known map walls, landmarks, dt_s);
    `method` a name of the method registry, default the server's best registered method."""

    method: str | None = Field(None, min_length=1, max_length=64)
    meta: dict[str, Any] = Field(default_factory=dict)


class FleetCreated(_Model):
    fleet_id: str
    token: str = Field(description="bearer token of this fleet only; shown once, stored hashed")
    method: str


class GraphRebase(_Model):
    rebases: bool = Field(
        description="rebases are on (`graph.rebase_every_factors`) and have not stopped"
    )
    rebase_blocked: str | None = Field(
        description="why the graph stopped rebasing (the factor without a plain form); a "
        "restart then replays the whole journal since its last rebase; null: it did not stop"
    )
    base_records: int = Field(description="factors in the last rebase's state; 0: none yet")


class FleetPublic(_Model):
    fleet_id: str
    method: str
    created_s: float
    agents: list[str]
    queue_depth: int
    buffered: int = Field(description="packets held for a missing seq")
    stored: int = Field(description="events (registrations and packets) in the store")
    applied: int = Field(description="events fed to the estimator")
    in_flight: int = Field(description="stored, released, not yet applied; 0 when idle")
    apply_errors: int
    rebuilding: bool
    rebuild_s: float | None = Field(description="wall time of the last rebuild from the store")
    restored_from: int | None = Field(
        description="events the last rebuild took from the estimator snapshot instead of "
        "replaying them; null: no snapshot used (whole log replayed)"
    )
    not_snapshotable: str | None = Field(
        description="why this method's estimator state cannot be snapshotted (a restart then "
        "replays the whole log); null: it can, or no snapshot was due yet"
    )
    graph_rebase: GraphRebase | None = Field(
        default=None,
        description="the iSAM2 graph methods: whether the graph still rebases (a restart then "
        "replays only the calls since the last rebase) and, if it stopped, why; null: the "
        "method has no such graph",
    )
    stats: dict[str, Any]


AgentCreate = AgentSpec


class AgentPublic(_Model):
    agent_id: str
    spec: AgentSpec
    next_seq: int = Field(description="the next sequence number the fleet will apply")


class AgentList(_Model):
    agents: list[AgentPublic]


class MeasurementsCreate(_Model):
    """Many packets per request, in `seq` order per agent. On the per-agent route, packets may
    omit `agent_id`. Also accepted as `application/x-msgpack` (docs/service.md)."""

    packets: list[MeasurementPacket] = Field(min_length=1)


class MeasurementsAck(_Model):
    accepted: int = Field(description="new packets, stored before this answer")
    duplicates: int = Field(description="repeated seqs: acknowledged, not applied twice")
    queue_depth: int
    next_seq: dict[str, int]
    applied: bool | None = Field(
        None, description="with ?wait=true: whether they were applied before the answer"
    )


class PosePublic(_Model):
    pose: Pose2D
    covariance: list[list[float]] = Field(description="3x3, body-frame tangent (x, y, theta)")
    merge_state: Literal["unmerged", "merged"]
    frame: str
    stamp: float


class PosesPublic(_Model):
    agents: dict[str, PosePublic]
    applied: int
    rebuilding: bool


class TrajectoryPublic(_Model):
    agent_id: str
    frame: str
    stamps_s: list[float]
    xyt: list[tuple[float, float, float]]
    cov_xyt: list[list[list[float]]] | None


class BatchPublic(_Model):
    """What `gpc replay --json` prints, plus the re-optimised trajectories."""

    metrics: dict[str, Any]
    trajectories: dict[str, TrajectoryPublic]


class HealthPublic(_Model):
    status: Literal["ok", "rebuilding"]
    fleets: int


class ErrorPublic(_Model):
    detail: str
    error: str
