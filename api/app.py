"""The HTTP app: `create_app(config)` builds a FastAPI app over one `FleetService`.

One uvicorn worker per process (the fleets live in memory); scale out by sharding fleets across
processes by fleet id (deploy/README.md). Routes are versioned under `/v1`; OpenAPI at
`/openapi.json`.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from api.errors import GPCError, InputError, RunLogError
from api.models import MeasurementsCreate
from api.routers.agents import router as agents_router
from api.routers.batch import router as batch_router
from api.routers.fleets import router as fleets_router
from api.routers.health import router as health_router
from api.routers.measurements import router as measurements_router
from api.routers.poses import router as poses_router
from gpc_server.config import GPCConfig
from gpc_server.service import FleetService
from gpc_server.service.errors import (
    AgentConflict,
    BodyTooLarge,
    Busy,
    Forbidden,
    IdempotencyKeyReused,
    MalformedBody,
    NotAuthenticated,
    NotReady,
    SeqConflict,
    SeqTooOld,
    UnknownAgent,
    UnknownFleet,
    UnsupportedMediaType,
)

log = logging.getLogger(__name__)

# first match wins: subclasses before their parents
STATUS: list[tuple[type[Exception], int]] = [
    (NotAuthenticated, 401),
    (Forbidden, 403),
    (UnknownFleet, 404),
    (UnknownAgent, 404),
    (AgentConflict, 409),
    (SeqTooOld, 409),
    (SeqConflict, 409),
    (IdempotencyKeyReused, 422),
    (BodyTooLarge, 413),
    (UnsupportedMediaType, 415),
    (Busy, 429),
    (NotReady, 503),
    (MalformedBody, 400),
    (RunLogError, 400),
    (InputError, 422),
    (GPCError, 500),
]


def status_of(exc: Exception) -> int:
    return next((code for cls, code in STATUS if isinstance(exc, cls)), 500)


async def gpc_error_handler(request: Request, exc: Exception) -> JSONResponse:
    """The one mapping from domain errors to HTTP: status, a message that says how to fix it."""
    code = status_of(exc)
    headers: dict[str, str] = {}
    if isinstance(exc, Busy):
        headers["Retry-After"] = str(exc.retry_after_s)
    elif isinstance(exc, NotReady):
        headers["Retry-After"] = "1"
    elif isinstance(exc, NotAuthenticated):
        headers["WWW-Authenticate"] = "Bearer"
    if code >= 500:
        log.error("%s %s: %s", request.method, request.url.path, exc)
    service = getattr(request.app.state, "service", None)
    if service is not None:
        service.metrics.requests_refused.labels(type(exc).__name__).inc()
    return JSONResponse(
        {"detail": str(exc), "error": type(exc).__name__}, status_code=code, headers=headers
    )


async def http_error_handler(request: Request, exc: Exception) -> JSONResponse:
    """Starlette's own refusals (no such route: 404, a method the route lacks: 405) in the one
    error body, `error` naming the status."""
    assert isinstance(exc, StarletteHTTPException)
    names = {404: "NotFound", 405: "MethodNotAllowed"}
    return JSONResponse(
        {"detail": str(exc.detail), "error": names.get(exc.status_code, "HTTPException")},
        status_code=exc.status_code,
        headers=getattr(exc, "headers", None),
    )


def _where(problem: dict[str, Any]) -> str:
    """A problem's place: `body.agents.0.sensor`, or `body (char 12)` in a body that is not JSON."""
    loc = [str(part) for part in problem.get("loc", ())]
    if problem.get("type") == "json_invalid" and len(loc) == 2:
        return f"{loc[0]} (char {loc[1]})"
    return ".".join(loc)


async def validation_error_handler(request: Request, exc: Exception) -> JSONResponse:
    """FastAPI's own checks of a request (path, query, a JSON body it parses itself) in the same
    error body as every other refusal: 400 for a body that is not JSON (as the measurement
    routes answer it), else 422; `detail` names each bad field and says what was wrong."""
    assert isinstance(exc, RequestValidationError)
    problems = exc.errors()
    content_type = request.headers.get("content-type")
    main, _, sub = (content_type or "").split(";")[0].strip().lower().partition("/")
    json_media = main == "application" and (sub == "json" or sub.endswith("+json"))  # FastAPI's
    if not json_media and any(
        p.get("loc", ())[:1] == ("body",) and p.get("type") != "missing" for p in problems
    ):
        # FastAPI reads a body it does not take for JSON as text, and then finds no object in
        # it: say what the measurement routes say (415), not "Input should be a valid dictionary"
        return await gpc_error_handler(
            request,
            UnsupportedMediaType(
                f"Content-Type {content_type or '(none)'!r} is not read here: send "
                "application/json (the request schema: /openapi.json)"
            ),
        )
    code = 400 if any(p.get("type") == "json_invalid" for p in problems) else 422
    detail = "; ".join(f"{_where(p)}: {p.get('msg', 'invalid')}" for p in problems)
    service = getattr(request.app.state, "service", None)
    if service is not None:
        service.metrics.requests_refused.labels("RequestValidationError").inc()
    return JSONResponse(
        {
            "detail": f"{detail} (the request schema: /openapi.json)",
            "error": "RequestValidationError",
        },
        status_code=code,
    )


def create_app(config: GPCConfig | None = None, *, data_dir: str | Path | None = None) -> FastAPI:
    """The app; its lifespan opens the store and rebuilds every fleet before serving."""
    cfg = config if config is not None else GPCConfig()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        service = FleetService(cfg, data_dir)
        service.start()
        app.state.service = service
        try:
            yield
        finally:
            service.close()

    app = FastAPI(
        title="GPC",
        version="1",
        summary="Localize fleets of robots together: push measurements, read poses.",
        lifespan=lifespan,
    )
    app.add_exception_handler(GPCError, gpc_error_handler)
    app.add_exception_handler(RequestValidationError, validation_error_handler)
    app.add_exception_handler(StarletteHTTPException, http_error_handler)
    for router in (
        fleets_router,
        agents_router,
        measurements_router,
        poses_router,
        batch_router,
        health_router,
    ):
        app.include_router(router)
    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]
    return app


def _openapi(app: FastAPI) -> dict[str, Any]:
    """FastAPI's schema, plus the measurement body the routes read by hand (two content types)."""
    if app.openapi_schema is None:
        schema = get_openapi(title=app.title, version=app.version, routes=app.routes)
        body = MeasurementsCreate.model_json_schema(ref_template="#/components/schemas/{model}")
        components = schema.setdefault("components", {}).setdefault("schemas", {})
        components.update(body.pop("$defs", {}))
        components["MeasurementsCreate"] = body
        # a 422 of FastAPI's own checks answers ErrorPublic too (`validation_error_handler`)
        error_ref = {"$ref": "#/components/schemas/ErrorPublic"}
        for operations in schema.get("paths", {}).values():
            for operation in operations.values():
                refused = operation.get("responses", {}).get("422")
                if refused is not None:
                    refused["content"] = {"application/json": {"schema": error_ref}}
        for name in ("HTTPValidationError", "ValidationError"):
            components.pop(name, None)
        app.openapi_schema = schema
    return app.openapi_schema
