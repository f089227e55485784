"""Measurement packets in: per agent, or a fleet gateway's packets of many agents in order.

The body is read by hand (JSON or msgpack, `gpc_server.service.wire`), so the OpenAPI request
body is declared here for both content types.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query, Request

from api.deps import AgentId, FleetDep, MeasurementBody
from api.models import MeasurementsAck
from api.routers import errors
from gpc_server.service import FleetSession
from gpc_server.service.errors import MalformedBody
from gpc_server.service.wire import JSON, MSGPACK, parse_packets

router = APIRouter(prefix="/v1/fleets/{fleet_id}", tags=["measurements"])

_BODY: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "content": {
            JSON: {"schema": {"$ref": "#/components/schemas/MeasurementsCreate"}},
            MSGPACK: {
                "schema": {"type": "string", "format": "binary"},
                "description": "the same map in msgpack, scan arrays as raw bytes",
            },
        },
    }
}
_ERRORS = errors(400, 401, 403, 404, 409, 413, 415, 422, 429, 503)


WaitQuery = Annotated[
    bool,
    Query(description="answer only once these packets are applied (pose readable); max 10 s"),
]


def _ingest(
    fleet: FleetSession, request: Request, body: bytes, agent_id: str | None, wait: bool
) -> Any:
    packets = parse_packets(
        body,
        request.headers.get("content-type"),
        agent_id=agent_id,
        max_packets=fleet.max_packets_per_request,
    )
    if agent_id is not None:
        for i, p in enumerate(packets):
            if p.agent_id != agent_id:
                raise _wrong_agent(i, p.agent_id, agent_id)
    ack = fleet.accept(packets)
    applied = fleet.wait_applied(ack.released, 10.0) if wait else None
    return MeasurementsAck(
        accepted=ack.accepted,
        duplicates=ack.duplicates,
        queue_depth=ack.queue_depth,
        next_seq=ack.next_seq,
        applied=applied,
    )


def _wrong_agent(i: int, got: str, path: str) -> MalformedBody:
    return MalformedBody(
        f"packets[{i}] names agent {got!r} but was posted to agent {path!r}: post it to "
        f"its own agent, or to /v1/fleets/{{fleet_id}}/measurements"
    )


@router.post(
    "/agents/{agent_id}/measurements",
    response_model=MeasurementsAck,
    responses=_ERRORS,
    openapi_extra=_BODY,
)
def post_agent_measurements(
    agent_id: AgentId,
    fleet: FleetDep,
    request: Request,
    body: MeasurementBody,
    wait: WaitQuery = False,
) -> Any:
    """Packets of one agent (they may omit `agent_id`). All are stored before the answer, or
    none: a repeated seq is acknowledged as a duplicate; a seq older than the out-of-order window
    refuses the request (409); a full queue answers 429 with Retry-After."""
    if agent_id not in fleet.specs:
        raise fleet.unknown_agent(agent_id)
    return _ingest(fleet, request, body, agent_id, wait)


@router.post(
    "/measurements", response_model=MeasurementsAck, responses=_ERRORS, openapi_extra=_BODY
)
def post_fleet_measurements(
    fleet: FleetDep, request: Request, body: MeasurementBody, wait: WaitQuery = False
) -> Any:
    """Packets of any agents of the fleet, applied in the order sent (a gateway, a log push)."""
    return _ingest(fleet, request, body, None, wait)
