"""A fleet whose agents registered no start pose is anchored at its first packet
(`fusion.world_anchor`): the service refuses a later start pose when it is registered, with a
409 that says why, stores nothing, and still refuses it after a restart from its log."""

from __future__ import annotations

from pathlib import Path

from fastapi.testclient import TestClient

from api.app import create_app
from api.schemas import AgentSpec, MeasurementPacket, Pose2D
from gpc_server.config import GPCConfig
from gpc_server.runlog import RunLog
from gpc_server.service.wire import MSGPACK, encode_batch


def _without_a2(p: MeasurementPacket) -> MeasurementPacket:
    """a0's and a1's packets before a2 registers: their ranges to a2 left out."""
    return p.model_copy(update={"ranges": [r for r in p.ranges if r.to_agent != "a2"]})


def _odom_range_fleet(c: TestClient, run: RunLog) -> tuple[str, dict[str, str]]:
    """A new odom-range fleet on `run`'s meta: (fleet_id, its auth headers)."""
    admin = {"Authorization": f"Bearer {c.app.state.service.admin_token}"}  # type: ignore[attr-defined]
    meta = run.header.meta.model_dump(mode="json")
    r = c.post("/v1/fleets", json={"method": "odom-range", "meta": meta}, headers=admin)
    assert r.status_code == 201, r.text
    return r.json()["fleet_id"], {"Authorization": f"Bearer {r.json()['token']}"}


def _specs(run: RunLog) -> tuple[list[AgentSpec], AgentSpec]:
    """The run's agents without start poses, and a2 with one."""
    unknown = [a.without_start() for a in run.header.agents]
    return unknown, unknown[2].model_copy(update={"start_pose": Pose2D(x=1.0, y=2.0, theta=0.0)})


def _push(c: TestClient, fid: str, headers: dict[str, str], packets: list[MeasurementPacket]):  # type: ignore[no-untyped-def]
    url, ctype = f"/v1/fleets/{fid}/measurements", {"Content-Type": MSGPACK}
    return c.post(url, content=encode_batch(packets), headers={**headers, **ctype})


def _register(c: TestClient, fid: str, headers: dict[str, str], spec):  # type: ignore[no-untyped-def]
    return c.post(f"/v1/fleets/{fid}/agents", json=spec.model_dump(mode="json"), headers=headers)


def test_a_start_pose_after_an_anchored_fleets_first_packet_is_refused_before_it_is_stored(
    tmp_path: Path, three_agent_fleet: RunLog
) -> None:
    run = three_agent_fleet
    unknown, late = _specs(run)
    packets = [_without_a2(p) for p in run.packets if p.agent_id in ("a0", "a1")]
    cfg = GPCConfig()
    with TestClient(create_app(cfg, data_dir=tmp_path)) as c:
        fid, headers = _odom_range_fleet(c, run)
        for spec in unknown[:2]:
            assert _register(c, fid, headers, spec).status_code == 201
        r = _push(c, fid, headers, packets[:10])
        assert r.status_code == 200 and r.json()["accepted"] == 10
        stored = c.get(f"/v1/fleets/{fid}", headers=headers).json()["stored"]
        r = _register(c, fid, headers, late)
        assert r.status_code == 409
        assert "after the fleet's first packet" in r.json()["detail"]
        assert "without a start pose" in r.json()["detail"]
        assert c.get(f"/v1/fleets/{fid}", headers=headers).json()["stored"] == stored
    # restarted from its log: still anchored, still refused; without a start pose it joins
    with TestClient(create_app(cfg, data_dir=tmp_path)) as c:
        r = _register(c, fid, headers, late)
        assert r.status_code == 409, r.text
        assert _register(c, fid, headers, unknown[2]).status_code == 201
        status = c.get(f"/v1/fleets/{fid}", headers=headers).json()
        assert status["stored"] == stored + 1


def test_a_start_pose_registered_before_the_first_packet_is_the_world_reference(
    tmp_path: Path, three_agent_fleet: RunLog
) -> None:
    """The same late agent, registered before any packet: accepted, and so are the packets
    (the estimator's side, nothing anchored, is `tests/test_world_anchor.py`'s)."""
    run = three_agent_fleet
    unknown, late = _specs(run)
    with TestClient(create_app(GPCConfig(), data_dir=tmp_path)) as c:
        fid, headers = _odom_range_fleet(c, run)
        for spec in [*unknown[:2], late]:
            assert _register(c, fid, headers, spec).status_code == 201
        r = _push(c, fid, headers, run.packets[:10])
        assert r.status_code == 200 and r.json()["accepted"] == 10
