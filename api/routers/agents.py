"""`/v1/fleets/{fleet_id}/agents`: register agents (sensor, parameters, known start pose)."""

from __future__ import annotations

from fastapi import APIRouter, Response, status

from api.deps import AgentId, FleetDep
from api.models import AgentCreate, AgentList, AgentPublic
from api.routers import errors
from gpc_server.service import FleetSession

router = APIRouter(prefix="/v1/fleets/{fleet_id}/agents", tags=["agents"])


def _public(fleet: FleetSession, agent_id: str) -> AgentPublic:
    spec = fleet.specs.get(agent_id)
    if spec is None:
        raise fleet.unknown_agent(agent_id)
    return AgentPublic(agent_id=agent_id, spec=spec, next_seq=fleet.next_seq(agent_id))


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=AgentPublic,
    responses=errors(400, 401, 403, 404, 409, 415, 422),
)
def register_agent(body: AgentCreate, fleet: FleetDep, response: Response) -> AgentPublic:
    """Register an agent before its first packet. Registering the same spec again answers 200;
    a different spec under the same id is refused (409)."""
    if not fleet.register(body):
        response.status_code = status.HTTP_200_OK
    return _public(fleet, body.agent_id)


@router.get("", response_model=AgentList, responses=errors(401, 403, 404))
def list_agents(fleet: FleetDep) -> AgentList:
    return AgentList(agents=[_public(fleet, a) for a in fleet.specs])


@router.get("/{agent_id}", response_model=AgentPublic, responses=errors(401, 403, 404))
def read_agent(agent_id: AgentId, fleet: FleetDep) -> AgentPublic:
    return _public(fleet, agent_id)
