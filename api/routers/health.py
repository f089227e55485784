"""Liveness, readiness (every fleet rebuilt from its log) and Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse, Response

from api.deps import ServiceDep
from api.models import HealthPublic
from gpc_server.service.metrics import CONTENT_TYPE

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=HealthPublic)
def healthz(service: ServiceDep) -> HealthPublic:
    """The process answers."""
    return HealthPublic(status="ok", fleets=len(service.fleets()))


@router.get("/readyz", response_model=HealthPublic, responses={503: {"model": HealthPublic}})
def readyz(service: ServiceDep) -> HealthPublic | JSONResponse:
    """200 once every stored fleet is rebuilt from its log; 503 meanwhile."""
    body = HealthPublic(
        status="ok" if service.ready() else "rebuilding", fleets=len(service.fleets())
    )
    if body.status == "ok":
        return body
    return JSONResponse(body.model_dump(), status_code=503)


@router.get("/metrics", response_class=Response, responses={200: {"content": {CONTENT_TYPE: {}}}})
def metrics(service: ServiceDep) -> Response:
    """Prometheus text: ingest, duplicates, refusals, queue depth, update latency, estimator
    statistics (rejected factors, merges) per fleet."""
    return Response(service.metrics.render(), media_type=CONTENT_TYPE)
