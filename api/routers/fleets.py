"""`/v1/fleets`: create a fleet (its token is shown once) and read its state."""

from __future__ import annotations

from fastapi import APIRouter, Response, status

from api.deps import AdminDep, FleetDep, IdempotencyKey, ServiceDep
from api.models import FleetCreate, FleetCreated, FleetPublic
from api.routers import errors

router = APIRouter(prefix="/v1/fleets", tags=["fleets"])


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=FleetCreated,
    responses={
        **errors(400, 401, 403, 415, 422),
        200: {"model": FleetCreated, "description": "replayed"},
    },
)
def create_fleet(
    body: FleetCreate,
    service: ServiceDep,
    response: Response,
    _admin: AdminDep,
    idempotency_key: IdempotencyKey = None,
) -> FleetCreated:
    """Create a fleet (needs the server's admin token). The bearer token in the answer opens
    this fleet only; keep it, it is stored hashed and never shown again.

    With an `Idempotency-Key`, a retry with the same key and body answers 200 with the same
    fleet and a fresh token that replaces the first (header `Idempotent-Replayed: true`); the
    same key with another body is refused (422)."""
    session, token, created = service.create_fleet(
        method=body.method, meta=body.meta, idempotency_key=idempotency_key
    )
    if not created:
        response.status_code = status.HTTP_200_OK
        response.headers["Idempotent-Replayed"] = "true"
    return FleetCreated(fleet_id=session.fleet_id, token=token, method=session.method)


@router.get("/{fleet_id}", response_model=FleetPublic, responses=errors(401, 403, 404))
def read_fleet(fleet: FleetDep) -> FleetPublic:
    """Counters of the fleet; `in_flight == 0` once every acknowledged packet is applied."""
    return FleetPublic(
        fleet_id=fleet.fleet_id,
        method=fleet.method,
        created_s=fleet.created_s,
        agents=list(fleet.specs),
        stats=fleet.stats(),
        **fleet.status(),
    )
