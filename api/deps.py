"""Every dependency of the routes, as `Annotated` aliases."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Header, Path, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from gpc_server.config import GPCConfig
from gpc_server.service import FleetService, FleetSession
from gpc_server.service.errors import BodyTooLarge

ID_PATTERN = r"^[A-Za-z0-9_.\-]+$"
_bearer = HTTPBearer(
    auto_error=False,
    description="a fleet's token (returned by POST /v1/fleets), or the server's admin token",
)


def get_service(request: Request) -> FleetService:
    service: FleetService = request.app.state.service
    return service


ServiceDep = Annotated[FleetService, Depends(get_service)]


def get_config(service: ServiceDep) -> GPCConfig:
    return service.cfg


ConfigDep = Annotated[GPCConfig, Depends(get_config)]
FleetId = Annotated[str, Path(min_length=1, max_length=64, pattern=ID_PATTERN)]
AgentId = Annotated[str, Path(min_length=1, max_length=64, pattern=ID_PATTERN)]


def get_bearer(
    creds: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> str | None:
    return creds.credentials if creds is not None else None


BearerDep = Annotated[str | None, Depends(get_bearer)]


def get_fleet(fleet_id: FleetId, service: ServiceDep, token: BearerDep) -> FleetSession:
    """The fleet of the path, if the bearer token opens it (401 without one, 403 another's)."""
    return service.fleet(fleet_id, token)


FleetDep = Annotated[FleetSession, Depends(get_fleet)]


def require_admin(service: ServiceDep, token: BearerDep) -> None:
    """The server's admin token (`server.admin_token`): 401 without a token, 403 another."""
    service.check_admin(token)


def require_batch(service: ServiceDep, token: BearerDep) -> None:
    """The admin token or any fleet's token of this server."""
    service.check_batch(token)


AdminDep = Annotated[None, Depends(require_admin)]
BatchAuthDep = Annotated[None, Depends(require_batch)]
IdempotencyKey = Annotated[
    str | None,
    Header(
        min_length=1,
        max_length=128,
        pattern=r"^[\x21-\x7e]+$",
        description="a fresh random key per new fleet (e.g. a UUID); a retry with the same key "
        "answers the same fleet (200) instead of creating another",
    ),
]


async def _read_limited(request: Request, limit: int, what: str) -> bytes:
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise _too_large(int(declared), limit, what)
    body = bytearray()
    async for chunk in request.stream():
        body += chunk
        if len(body) > limit:
            raise _too_large(len(body), limit, what)
    return bytes(body)


def _too_large(n: int, limit: int, what: str) -> BodyTooLarge:
    return BodyTooLarge(f"{what} of {n} bytes is over the {limit}-byte limit: split it")


async def measurement_body(request: Request) -> bytes:
    limit = request.app.state.service.cfg.server.max_body_bytes
    return await _read_limited(request, limit, "a measurement request")


async def run_log_body(request: Request) -> bytes:
    limit = request.app.state.service.cfg.server.max_batch_bytes
    return await _read_limited(request, limit, "a run log")


MeasurementBody = Annotated[bytes, Depends(measurement_body)]
RunLogBody = Annotated[bytes, Depends(run_log_body)]
