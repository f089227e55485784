"""`/v1/batch`: upload a run log, get the re-optimised trajectories and metrics back.

The same code path as `gpc replay` (`gpc_server.replay.replay`).
"""

from __future__ import annotations

import io
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request

from api.deps import BatchAuthDep, ConfigDep, RunLogBody
from api.models import BatchPublic, TrajectoryPublic
from api.routers import errors
from gpc_server.replay import replay
from gpc_server.runlog import read_run_log
from gpc_server.service import default_method
from gpc_server.service.errors import UnsupportedMediaType

router = APIRouter(prefix="/v1/batch", tags=["batch"])
OCTET = "application/octet-stream"
_BODY: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "content": {OCTET: {"schema": {"type": "string", "format": "binary"}}},
    }
}


@router.post(
    "",
    response_model=BatchPublic,
    responses=errors(400, 401, 403, 413, 415, 422),
    openapi_extra=_BODY,
)
def run_batch(
    request: Request,
    _auth: BatchAuthDep,
    body: RunLogBody,
    cfg: ConfigDep,
    method: Annotated[str | None, Query(max_length=64, description="default: the server's")] = None,
) -> BatchPublic:
    """Replay an uploaded run log (`.gpclog`, docs/run-log.md) through a method; the answer
    holds what `gpc replay --json` prints (`metrics`) and every agent's trajectory. Needs the
    admin token or the token of any fleet of this server (it reads no fleet's state)."""
    media = (request.headers.get("content-type") or "").split(";")[0].strip().lower()
    if media != OCTET:
        raise UnsupportedMediaType(
            f"Content-Type {media or '(none)'!r}: upload the run log as {OCTET}"
        )
    res = replay(read_run_log(io.BytesIO(body)), method or default_method(cfg), cfg)
    return BatchPublic(
        metrics=res.to_json(),
        trajectories={
            a: TrajectoryPublic(
                agent_id=a,
                frame=t.frame,
                stamps_s=t.stamps_s.tolist(),
                xyt=[(float(x), float(y), float(th)) for x, y, th in t.xyt],
                cov_xyt=None if t.cov_xyt is None else t.cov_xyt.tolist(),
            )
            for a, t in res.result.estimates.items()
        },
    )
