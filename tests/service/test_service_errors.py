"""The 4xx paths, through the real app (FastAPI TestClient): status, a message that says how to
fix the request, and nothing accepted before is changed."""

from __future__ import annotations

import json

import msgpack
import pytest
from fastapi.testclient import TestClient

from api.schemas import MeasurementPacket
from gpc_server.runlog import RunLog
from gpc_server.service.wire import MSGPACK, encode_batch

Fleet = tuple[str, dict[str, str]]


def _post(c: TestClient, fleet: Fleet, body: bytes, ctype: str, agent: str | None = None):
    fid, headers = fleet
    url = (
        f"/v1/fleets/{fid}/measurements"
        if agent is None
        else (f"/v1/fleets/{fid}/agents/{agent}/measurements")
    )
    return c.post(url, content=body, headers={**headers, "Content-Type": ctype})


def _json_packet(run: RunLog, i: int = 0) -> dict:
    return run.packets[i].model_dump(mode="json", exclude_none=True)


@pytest.fixture
def accepted(app_client: TestClient, fleet: Fleet, three_agent_fleet: RunLog) -> int:
    """Six packets accepted before every bad request; returns the fleet's stored count."""
    r = _post(app_client, fleet, encode_batch(three_agent_fleet.packets[:6]), MSGPACK)
    assert r.status_code == 200 and r.json()["accepted"] == 6
    return app_client.get(f"/v1/fleets/{fleet[0]}", headers=fleet[1]).json()["stored"]


def _unchanged(c: TestClient, fleet: Fleet, stored: int) -> None:
    assert c.get(f"/v1/fleets/{fleet[0]}", headers=fleet[1]).json()["stored"] == stored


def test_non_finite_numbers_are_refused_with_the_fix(
    app_client: TestClient, fleet: Fleet, three_agent_fleet: RunLog, accepted: int
) -> None:
    p = _json_packet(three_agent_fleet, 6)
    p["scan"]["ranges_m"][5] = float("nan")
    r = _post(app_client, fleet, json.dumps({"packets": [p]}).encode(), "application/json")
    assert r.status_code == 400 and "finite" in r.json()["detail"]
    p["scan"]["ranges_m"][5], p["stamp_s"] = 1.0, "INF"
    body = json.dumps({"packets": [p]}).replace('"INF"', "1e999").encode()  # parses as inf
    r = _post(app_client, fleet, body, "application/json")
    assert r.status_code in (400, 422) and "stamp_s" in r.json()["detail"]
    _unchanged(app_client, fleet, accepted)


def test_a_scan_of_the_wrong_length_names_the_expected_length(
    app_client: TestClient, fleet: Fleet, three_agent_fleet: RunLog, accepted: int
) -> None:
    p = _json_packet(three_agent_fleet, 6)
    p["scan"]["ranges_m"] = p["scan"]["ranges_m"][:10]
    r = _post(app_client, fleet, json.dumps({"packets": [p]}).encode(), "application/json")
    assert r.status_code == 422 and "expects 360 values" in r.json()["detail"]
    _unchanged(app_client, fleet, accepted)


def test_unknown_agents_are_refused_with_where_to_register(
    app_client: TestClient, fleet: Fleet, three_agent_fleet: RunLog, accepted: int
) -> None:
    p = _json_packet(three_agent_fleet, 6)
    r = _post(app_client, fleet, json.dumps({"packets": [p]}).encode(), "application/json", "zz")
    assert r.status_code == 404 and f"/v1/fleets/{fleet[0]}/agents" in r.json()["detail"]
    p["agent_id"] = "zz"
    r = _post(app_client, fleet, json.dumps({"packets": [p]}).encode(), "application/json")
    assert r.status_code == 404 and "not registered" in r.json()["detail"]
    p["agent_id"], p["ranges"] = "a0", [{"to_agent": "ghost", "range_m": 2.0}]
    r = _post(app_client, fleet, json.dumps({"packets": [p]}).encode(), "application/json")
    assert r.status_code == 422 and "ghost" in r.json()["detail"]
    _unchanged(app_client, fleet, accepted)


def test_a_body_over_the_limit_is_413_and_says_split(
    app_client: TestClient, fleet: Fleet, three_agent_fleet: RunLog, accepted: int
) -> None:
    body = encode_batch(three_agent_fleet.packets[6:60])  # ~80 kB > the 64 kB limit
    r = _post(app_client, fleet, body, MSGPACK)
    assert r.status_code == 413 and "split" in r.json()["detail"]
    _unchanged(app_client, fleet, accepted)


def test_malformed_binary_bodies_say_what_the_format_needs(
    app_client: TestClient, fleet: Fleet, three_agent_fleet: RunLog, accepted: int
) -> None:
    r = _post(app_client, fleet, b"\xc1\x00garbage", MSGPACK)
    assert r.status_code == 400 and "MessagePack" in r.json()["detail"]
    doc = msgpack.unpackb(encode_batch(three_agent_fleet.packets[6:7]))
    doc["packets"][0]["scan"]["ranges_m"]["data"] = b"\x00" * 10
    r = _post(app_client, fleet, msgpack.packb(doc), MSGPACK)
    assert r.status_code == 400 and "needs 1440 bytes" in r.json()["detail"]
    doc["packets"][0]["scan"]["ranges_m"] = {"__nd__": "|O", "shape": [1], "data": b"x"}
    r = _post(app_client, fleet, msgpack.packb(doc), MSGPACK)
    assert r.status_code == 400 and "<f4" in r.json()["detail"]
    r = _post(app_client, fleet, msgpack.packb(msgpack.ExtType(1, b"x")), MSGPACK)
    assert r.status_code == 400 and "extension" in r.json()["detail"]
    _unchanged(app_client, fleet, accepted)


def test_a_wrong_content_type_is_415_and_names_the_accepted_ones(
    app_client: TestClient, fleet: Fleet, accepted: int, admin_headers: dict[str, str]
) -> None:
    r = _post(app_client, fleet, b"a0,1,0.0", "text/csv")
    assert r.status_code == 415
    assert "application/json" in r.json()["detail"] and MSGPACK in r.json()["detail"]
    headers = {**admin_headers, "Content-Type": "application/json"}
    r = app_client.post("/v1/batch", content=b"{}", headers=headers)
    assert r.status_code == 415 and "application/octet-stream" in r.json()["detail"]
    _unchanged(app_client, fleet, accepted)


def test_a_seq_older_than_the_window_is_409_repeats_are_acknowledged(
    app_client: TestClient, fleet: Fleet, three_agent_fleet: RunLog, accepted: int
) -> None:
    a0 = [p for p in three_agent_fleet.packets if p.agent_id == "a0"]  # a0 seq 0, 1 accepted
    r = _post(app_client, fleet, encode_batch([a0[9]]), MSGPACK)  # window 4: gap 2..8 given up
    assert r.status_code == 200 and r.json()["next_seq"]["a0"] == 10
    r = _post(app_client, fleet, encode_batch([a0[5], a0[1]]), MSGPACK)
    assert r.status_code == 409
    assert "[5]" in r.json()["detail"] and "drop these packets" in r.json()["detail"]
    r = _post(app_client, fleet, encode_batch([a0[1], a0[9]]), MSGPACK)
    assert r.status_code == 200 and r.json()["duplicates"] == 2
    _unchanged(app_client, fleet, accepted + 1)


def test_a_full_queue_answers_429_with_retry_after(
    app_client: TestClient, fleet: Fleet, three_agent_fleet: RunLog, accepted: int
) -> None:
    packets = [
        MeasurementPacket(agent_id="a1", seq=s, stamp_s=0.1 * s) for s in range(2, 53)
    ]  # 51 new packets > queue_max_packets 50
    r = _post(app_client, fleet, encode_batch(packets), MSGPACK)
    assert r.status_code == 429 and r.headers["Retry-After"] == "1"
    assert "retry" in r.json()["detail"]
    _unchanged(app_client, fleet, accepted)


def test_a_token_opens_its_own_fleet_only(
    app_client: TestClient, fleet: Fleet, three_agent_fleet: RunLog, admin_headers: dict[str, str]
) -> None:
    body = {"method": "dead-reckoning"}
    other = app_client.post("/v1/fleets", json=body, headers=admin_headers).json()
    mine, headers = fleet
    other_headers = {"Authorization": f"Bearer {other['token']}"}
    for method, url in [
        ("GET", f"/v1/fleets/{mine}"),
        ("GET", f"/v1/fleets/{mine}/poses"),
        ("GET", f"/v1/fleets/{mine}/agents/a0/trajectory"),
        ("POST", f"/v1/fleets/{mine}/measurements"),
        ("POST", f"/v1/fleets/{mine}/agents"),
    ]:
        r = app_client.request(method, url, headers=other_headers, json={})
        assert r.status_code == 403, (url, r.text)
        assert "only the fleet it was created with" in r.json()["detail"]
        r = app_client.request(method, url, json={})
        assert r.status_code == 401 and r.headers["WWW-Authenticate"] == "Bearer"
    assert app_client.get(f"/v1/fleets/{other['fleet_id']}", headers=headers).status_code == 403
    assert app_client.get("/v1/fleets/fl_nope", headers=headers).status_code == 404


def test_re_registering_an_agent_is_idempotent_but_a_different_spec_conflicts(
    app_client: TestClient, fleet: Fleet, three_agent_fleet: RunLog
) -> None:
    fid, headers = fleet
    spec = three_agent_fleet.header.agents[0].model_dump(mode="json")
    assert (
        app_client.post(f"/v1/fleets/{fid}/agents", json=spec, headers=headers).status_code == 200
    )
    spec["range_sigma_m"] = 9.0
    r = app_client.post(f"/v1/fleets/{fid}/agents", json=spec, headers=headers)
    assert r.status_code == 409 and "new agent_id" in r.json()["detail"]


def test_health_readiness_and_metrics(app_client: TestClient, fleet: Fleet, accepted: int) -> None:
    assert app_client.get("/healthz").json()["status"] == "ok"
    assert app_client.get("/readyz").status_code == 200
    text = app_client.get("/metrics").text
    assert f'gpc_packets_accepted_total{{fleet="{fleet[0]}"}} 6.0' in text
    assert "gpc_queue_depth" in text and "gpc_update_latency_seconds_bucket" in text


def test_fastapis_own_checks_answer_the_one_error_body(
    app_client: TestClient, fleet: Fleet, admin_headers: dict[str, str], accepted: int
) -> None:
    """Bodies, queries and fields FastAPI validates itself come back as {"detail", "error"} too,
    with the field named; a body that is not JSON is 400, as on the measurement routes."""
    headers = {**admin_headers, "Content-Type": "application/json"}
    r = app_client.post("/v1/fleets", content=b"{x", headers=headers)
    assert r.status_code == 400
    assert r.json()["error"] == "RequestValidationError" and "JSON" in r.json()["detail"]
    r = app_client.post("/v1/fleets", json={"method": 7}, headers=admin_headers)
    assert r.status_code == 422 and r.json()["error"] == "RequestValidationError"
    assert "body.method" in r.json()["detail"]
    # JSON sent as another type (or none) is refused for its type, as the measurement routes do
    for content_type in ("text/plain", None):
        sent = {**admin_headers, **({"Content-Type": content_type} if content_type else {})}
        r = app_client.post("/v1/fleets", content=b'{"method": "gpc"}', headers=sent)
        assert r.status_code == 415 and r.json()["error"] == "UnsupportedMediaType", r.text
        assert "application/json" in r.json()["detail"]
    for content_type in ("application/merge-patch+json", "application/json; charset=utf-8"):
        sent = {**admin_headers, "Content-Type": content_type}  # JSON to FastAPI: 422, not 415
        r = app_client.post("/v1/fleets", content=b'{"method": 7}', headers=sent)
        assert r.status_code == 422 and r.json()["error"] == "RequestValidationError", r.text
    r = app_client.post("/v1/fleets", headers=admin_headers)  # no body at all: the field named
    assert r.status_code == 422 and r.json()["error"] == "RequestValidationError", r.text
    fid, token = fleet
    agent = app_client.get(f"/v1/fleets/{fid}/agents", headers=token).json()["agents"][0]
    agent_id = agent["agent_id"] if isinstance(agent, dict) else agent
    for bad in ("nan", "inf", "x"):
        r = app_client.get(
            f"/v1/fleets/{fid}/agents/{agent_id}/pose", params={"stamp_s": bad}, headers=token
        )
        assert r.status_code == 422, (bad, r.text)
        assert r.json()["error"] == "RequestValidationError" and "stamp_s" in r.json()["detail"]
    _unchanged(app_client, fleet, accepted)
    schema = app_client.get("/openapi.json").json()
    assert "HTTPValidationError" not in schema["components"]["schemas"]
    pose = schema["paths"]["/v1/fleets/{fleet_id}/agents/{agent_id}/pose"]["get"]
    assert pose["responses"]["422"]["content"]["application/json"]["schema"] == {
        "$ref": "#/components/schemas/ErrorPublic"
    }


def test_an_unknown_route_or_method_answers_the_one_error_body(
    app_client: TestClient, fleet: Fleet
) -> None:
    r = app_client.get("/v1/nowhere")
    assert r.status_code == 404 and r.json()["error"] == "NotFound" and r.json()["detail"]
    r = app_client.delete(f"/v1/fleets/{fleet[0]}/poses", headers=fleet[1])
    assert r.status_code == 405 and r.json()["error"] == "MethodNotAllowed"
    assert "GET" in r.headers["allow"]
