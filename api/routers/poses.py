"""Estimates out: latest poses of the fleet, an agent's trajectory (JSON or TUM), the estimate
at a time, and a server-sent-events stream of pose updates."""

from __future__ import annotations

import asyncio
import io
import time
from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, Query
from fastapi.responses import PlainTextResponse, StreamingResponse

from api.deps import AgentId, FleetDep
from api.models import PosePublic, PosesPublic, TrajectoryPublic
from api.routers import errors
from api.schemas import Pose2D
from gpc_server.methods import AgentEstimate
from gpc_server.methods.base import MergeState
from gpc_server.service import FleetSession
from gpc_server.service.errors import UnknownAgent
from gpc_server.trajectory import write_tum

router = APIRouter(prefix="/v1/fleets/{fleet_id}", tags=["poses"])
_ERRORS = errors(401, 403, 404, 503)


def pose_public(e: AgentEstimate) -> PosePublic:
    x, y, theta = (float(v) for v in e.xyt)
    return PosePublic(
        pose=Pose2D(x=x, y=y, theta=theta),
        covariance=np.asarray(e.cov_xyt, dtype=float).tolist(),
        merge_state=e.merge_state,
        frame=e.frame,
        stamp=float(e.stamp_s),
    )


def poses_public(fleet: FleetSession) -> PosesPublic:
    latest = fleet.latest()
    return PosesPublic(
        agents={a: pose_public(e) for a, e in latest.items()},
        applied=fleet.n_applied,
        rebuilding=fleet.rebuilding,
    )


@router.get("/poses", response_model=PosesPublic, responses=_ERRORS)
def read_poses(fleet: FleetDep) -> PosesPublic:
    """The latest pose of every agent that has sent a packet (during a rebuild: the snapshot's)."""
    return poses_public(fleet)


@router.get(
    "/agents/{agent_id}/trajectory",
    response_model=TrajectoryPublic,
    responses={**_ERRORS, 200: {"content": {"text/plain": {}}}},
)
def read_trajectory(
    agent_id: AgentId,
    fleet: FleetDep,
    format: Annotated[Literal["json", "tum"], Query(description="json or tum")] = "json",
) -> TrajectoryPublic | PlainTextResponse:
    """The smoothed estimate at every packet stamp; `format=tum` gives TUM lines."""
    traj = fleet.trajectory(agent_id)
    if format == "tum":
        buf = io.StringIO()
        write_tum(buf, traj)
        return PlainTextResponse(buf.getvalue())
    return TrajectoryPublic(
        agent_id=agent_id,
        frame=traj.frame,
        stamps_s=traj.stamps_s.tolist(),
        xyt=[(float(x), float(y), float(t)) for x, y, t in traj.xyt],
        cov_xyt=None if traj.cov_xyt is None else traj.cov_xyt.tolist(),
    )


@router.get("/agents/{agent_id}/pose", response_model=PosePublic, responses=_ERRORS)
def read_pose_at(
    agent_id: AgentId,
    fleet: FleetDep,
    stamp_s: Annotated[
        float,
        Query(description="a time, seconds; latest estimate at or before", allow_inf_nan=False),
    ],
) -> PosePublic:
    """The smoothed estimate at the last packet stamp at or before `stamp_s`."""
    traj = fleet.trajectory(agent_id)
    k = int(np.searchsorted(traj.stamps_s, stamp_s, side="right")) - 1
    if k < 0 or not np.isfinite(stamp_s):
        raise UnknownAgent(
            f"agent {agent_id!r} has no estimate at or before {stamp_s} s: its first packet is at "
            f"{traj.stamps_s[0]} s"
        )
    cov = traj.cov_xyt[k] if traj.cov_xyt is not None else np.full((3, 3), np.nan)
    merged: MergeState = "merged" if traj.frame == "world" else "unmerged"
    return pose_public(
        AgentEstimate(agent_id, float(traj.stamps_s[k]), traj.xyt[k], cov, traj.frame, merged)
    )


@router.get(
    "/stream",
    responses={**_ERRORS, 200: {"content": {"text/event-stream": {}}}},
    response_class=StreamingResponse,
)
async def stream_poses(
    fleet: FleetDep,
    max_events: Annotated[int, Query(ge=1, le=100_000)] = 1000,
    timeout_s: Annotated[float, Query(gt=0, le=3600)] = 300.0,
) -> StreamingResponse:
    """Server-sent events: `event: poses`, `data:` the body of GET /poses, each time the fleet's
    estimates change (checked every 50 ms); ends after `max_events` or `timeout_s`."""

    async def events() -> object:
        last, sent, deadline, beat = -1, 0, time.monotonic() + timeout_s, time.monotonic()
        while sent < max_events and time.monotonic() < deadline:
            if fleet.version != last:
                last = fleet.version
                yield f"event: poses\nid: {last}\ndata: {poses_public(fleet).model_dump_json()}\n\n"
                sent += 1
            elif time.monotonic() - beat > 10.0:
                beat = time.monotonic()
                yield ": keep-alive\n\n"
            await asyncio.sleep(0.05)

    return StreamingResponse(
        events(),  # type: ignore[arg-type]
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache"},
    )
