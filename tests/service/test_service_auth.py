"""The admin token, idempotent fleet creation and repeated seqs with other content, through the
real app (TestClient over a real SQLite file) and a real uvicorn on 127.0.0.1."""

from __future__ import annotations

import io

from fastapi.testclient import TestClient

from api.client import GPCClient
from api.server import ServerProcess
from gpc_server.runlog import RunLog, write_run_log
from gpc_server.service.wire import MSGPACK, encode_batch

Fleet = tuple[str, dict[str, str]]
BODY = {"method": "dead-reckoning"}


def test_creating_a_fleet_needs_the_admin_token(
    app_client: TestClient, fleet: Fleet, admin_headers: dict[str, str]
) -> None:
    r = app_client.post("/v1/fleets", json=BODY)
    assert r.status_code == 401 and "admin token" in r.json()["detail"]
    assert r.headers["WWW-Authenticate"] == "Bearer"
    r = app_client.post("/v1/fleets", json=BODY, headers=fleet[1])  # a fleet's token
    assert r.status_code == 403 and "admin token" in r.json()["detail"]
    r = app_client.post("/v1/fleets", json=BODY, headers={"Authorization": "Bearer gpca_wrong"})
    assert r.status_code == 403
    assert app_client.post("/v1/fleets", json=BODY, headers=admin_headers).status_code == 201


def test_the_admin_token_does_not_open_a_fleet(
    app_client: TestClient, fleet: Fleet, admin_headers: dict[str, str]
) -> None:
    r = app_client.get(f"/v1/fleets/{fleet[0]}/poses", headers=admin_headers)
    assert r.status_code == 403


def test_batch_needs_the_admin_token_or_a_fleet_token(
    app_client: TestClient, fleet: Fleet, admin_headers: dict[str, str], three_agent_fleet: RunLog
) -> None:
    buf = io.BytesIO()
    write_run_log(buf, three_agent_fleet)
    octet = {"Content-Type": "application/octet-stream"}
    url = "/v1/batch?method=dead-reckoning"
    r = app_client.post(url, content=buf.getvalue(), headers=octet)
    assert r.status_code == 401
    bad = {**octet, "Authorization": "Bearer gpct_not_a_fleet"}
    assert app_client.post(url, content=buf.getvalue(), headers=bad).status_code == 403
    for auth in (admin_headers, fleet[1]):
        r = app_client.post(url, content=buf.getvalue(), headers={**octet, **auth})
        assert r.status_code == 200, r.text
        assert set(r.json()["trajectories"]) == {"a0", "a1", "a2"}


def test_a_replayed_idempotency_key_answers_the_same_fleet_with_a_fresh_token(
    app_client: TestClient, admin_headers: dict[str, str]
) -> None:
    headers = {**admin_headers, "Idempotency-Key": "create-7f3a"}
    first = app_client.post("/v1/fleets", json=BODY, headers=headers)
    again = app_client.post("/v1/fleets", json=BODY, headers=headers)
    assert first.status_code == 201 and again.status_code == 200
    assert again.headers["Idempotent-Replayed"] == "true"
    assert again.json()["fleet_id"] == first.json()["fleet_id"]
    assert again.json()["token"] != first.json()["token"]
    fid = first.json()["fleet_id"]
    old = {"Authorization": f"Bearer {first.json()['token']}"}
    new = {"Authorization": f"Bearer {again.json()['token']}"}
    assert app_client.get(f"/v1/fleets/{fid}", headers=old).status_code == 403
    assert app_client.get(f"/v1/fleets/{fid}", headers=new).status_code == 200
    n_fleets = app_client.get("/healthz").json()["fleets"]
    other = {"method": "odom-range"}
    r = app_client.post("/v1/fleets", json=other, headers=headers)
    assert r.status_code == 422 and "new key" in r.json()["detail"]
    assert app_client.get("/healthz").json()["fleets"] == n_fleets


def test_a_repeated_seq_with_other_content_is_409_identical_repeats_are_acknowledged(
    app_client: TestClient, fleet: Fleet, three_agent_fleet: RunLog
) -> None:
    fid, headers = fleet
    url = f"/v1/fleets/{fid}/measurements"
    ctype = {**headers, "Content-Type": MSGPACK}
    p0, p1 = three_agent_fleet.packets[0], three_agent_fleet.packets[1]
    assert app_client.post(url, content=encode_batch([p0]), headers=ctype).status_code == 200
    r = app_client.post(url, content=encode_batch([p0, p1]), headers=ctype)
    assert r.status_code == 200 and r.json()["duplicates"] == 1 and r.json()["accepted"] == 1
    stored = app_client.get(f"/v1/fleets/{fid}", headers=headers).json()["stored"]
    changed = p0.model_copy(update={"stamp_s": p0.stamp_s + 0.05})
    p2 = three_agent_fleet.packets[2]
    r = app_client.post(url, content=encode_batch([p2, changed]), headers=ctype)
    assert r.status_code == 409, r.text
    assert f"seq {p0.seq} was already accepted with other content" in r.json()["detail"]
    assert app_client.get(f"/v1/fleets/{fid}", headers=headers).json()["stored"] == stored
    # the same seq twice in one request, the second one different: refused too
    twice = p2.model_copy(update={"stamp_s": p2.stamp_s + 0.05})
    r = app_client.post(url, content=encode_batch([p2, twice]), headers=ctype)
    assert r.status_code == 409
    # JSON and msgpack of the same packet are the same content
    doc = {"packets": [p1.model_dump(mode="json", exclude_none=True)]}
    r = app_client.post(url, json=doc, headers=headers)
    assert r.status_code == 200 and r.json()["duplicates"] == 1


def test_the_client_retries_fleet_creation_under_one_key(
    live_server: ServerProcess, three_agent_fleet: RunLog
) -> None:
    with GPCClient(live_server.url, admin_token=live_server.admin_token) as client:
        a = client.create_fleet(method="dead-reckoning", idempotency_key="k-retry-1")
        b = client.create_fleet(method="dead-reckoning", idempotency_key="k-retry-1")
        assert a.fleet_id == b.fleet_id and client.token == b.token
        client.register_agents(b.fleet_id, three_agent_fleet.header.agents)
        assert [x.agent_id for x in client.agents(b.fleet_id)] == ["a0", "a1", "a2"]
        c = client.create_fleet(method="dead-reckoning")  # a fresh key each call
        assert c.fleet_id != a.fleet_id
