"""The Python client of the GPC service (httpx).

>>> with GPCClient("http://127.0.0.1:8000", admin_token=ADMIN) as c:
...     fleet = c.create_fleet(meta=run.header.meta.model_dump(mode="json"))  # sets c.token
...     c.register_agents(fleet.fleet_id, run.header.agents)
...     c.post_packets(fleet.fleet_id, run.packets)
...     poses = c.poses(fleet.fleet_id)

Every request is retried with exponential backoff on 429 (honouring Retry-After), 5xx and
connection errors, within a bounded number of attempts and a deadline; retrying a measurement
post is safe because ingest is idempotent per (agent, seq), and retrying a fleet creation is safe
because each `create_fleet` sends one `Idempotency-Key` with all its attempts.
"""

from __future__ import annotations

import json
import logging
import random
import time
import uuid
from collections.abc import Iterable, Iterator, Sequence
from typing import Any

import httpx

from api.errors import GPCError
from api.models import (
    AgentPublic,
    BatchPublic,
    FleetCreated,
    FleetPublic,
    MeasurementsAck,
    PosesPublic,
    TrajectoryPublic,
)
from api.schemas import AgentSpec, MeasurementPacket
from gpc_server.service.wire import JSON, MSGPACK, encode_batch

log = logging.getLogger(__name__)
_RETRY_STATUS = {429, 500, 502, 503, 504}
_RETRY_EXC = (httpx.TransportError,)


class ClientError(GPCError):
    """The service refused a request (4xx), or it stayed unreachable through every retry."""

    def __init__(self, message: str, status_code: int | None = None) -> None:
        super().__init__(message)
        self.status_code = status_code


class GPCClient:
    def __init__(
        self,
        base_url: str,
        *,
        token: str | None = None,
        admin_token: str | None = None,
        timeout_s: float = 30.0,
        max_attempts: int = 50,
        retry_deadline_s: float = 60.0,
        backoff_s: float = 0.05,
        max_backoff_s: float = 2.0,
        seed: int | None = None,
    ) -> None:
        self.token, self.admin_token = token, admin_token
        try:
            url = httpx.URL(base_url)
        except httpx.InvalidURL as exc:
            raise ClientError(
                f"server URL {base_url!r}: {exc} (e.g. http://127.0.0.1:8000)"
            ) from exc
        if url.scheme not in ("http", "https") or not url.host:
            raise ClientError(
                f"server URL {base_url!r}: give it with its scheme and host, e.g. "
                "http://127.0.0.1:8000"
            )
        self._http = httpx.Client(base_url=base_url.rstrip("/"), timeout=timeout_s)
        self._max_attempts, self._deadline_s = max_attempts, retry_deadline_s
        self._backoff_s, self._max_backoff_s = backoff_s, max_backoff_s
        self._rng = random.Random(seed)
        self.bytes_sent = 0
        self.retries = 0

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> GPCClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- fleets and agents ----------------------------------------------------------------

    def create_fleet(
        self,
        *,
        method: str | None = None,
        meta: dict[str, Any] | None = None,
        idempotency_key: str | None = None,
    ) -> FleetCreated:
        """A new fleet (needs `admin_token`); its token is set on this client (and shown only in
        this answer). Every attempt carries the same `Idempotency-Key` (a fresh UUID unless
        given), so a retry after a lost answer gets the same fleet, not a second one."""
        body = {"method": method, "meta": meta or {}}
        headers = {
            **self._auth(self.admin_token),
            "Idempotency-Key": idempotency_key or str(uuid.uuid4()),
        }
        doc = self._json("POST", "/v1/fleets", json=body, headers=headers)
        created = FleetCreated.model_validate(doc)
        self.token = created.token
        return created

    def register_agents(self, fleet_id: str, specs: Iterable[AgentSpec]) -> list[AgentPublic]:
        url = f"/v1/fleets/{fleet_id}/agents"
        return [
            AgentPublic.model_validate(self._json("POST", url, json=s.model_dump(mode="json")))
            for s in specs
        ]

    def fleet(self, fleet_id: str) -> FleetPublic:
        return FleetPublic.model_validate(self._json("GET", f"/v1/fleets/{fleet_id}"))

    def agents(self, fleet_id: str) -> list[AgentPublic]:
        doc = self._json("GET", f"/v1/fleets/{fleet_id}/agents")
        return [AgentPublic.model_validate(a) for a in doc["agents"]]

    # --- measurements ---------------------------------------------------------------------

    def post_packets(
        self,
        fleet_id: str,
        packets: Sequence[MeasurementPacket],
        *,
        agent_id: str | None = None,
        batch_size: int = 200,
        binary: bool = True,
        float16: bool = False,
    ) -> list[MeasurementsAck]:
        """Post packets in order, `batch_size` per request; each ack means stored.

        With `agent_id`, the per-agent route (every packet must be that agent's); else the fleet
        route, which applies packets of many agents in the order given. `binary` sends
        msgpack with raw float32 (or `float16`) scans; else JSON.
        """
        url = (
            f"/v1/fleets/{fleet_id}/measurements"
            if agent_id is None
            else f"/v1/fleets/{fleet_id}/agents/{agent_id}/measurements"
        )
        acks = []
        for start in range(0, len(packets), batch_size):
            batch = list(packets[start : start + batch_size])
            if binary:
                content, ctype = encode_batch(batch, float16=float16), MSGPACK
            else:
                doc = {"packets": [p.model_dump(mode="json", exclude_none=True) for p in batch]}
                content, ctype = json.dumps(doc).encode(), JSON
            doc = self._json("POST", url, content=content, headers={"Content-Type": ctype})
            acks.append(MeasurementsAck.model_validate(doc))
        return acks

    # --- estimates ------------------------------------------------------------------------

    def poses(self, fleet_id: str) -> PosesPublic:
        return PosesPublic.model_validate(self._json("GET", f"/v1/fleets/{fleet_id}/poses"))

    def trajectory(self, fleet_id: str, agent_id: str) -> TrajectoryPublic:
        doc = self._json("GET", f"/v1/fleets/{fleet_id}/agents/{agent_id}/trajectory")
        return TrajectoryPublic.model_validate(doc)

    def wait_idle(self, fleet_id: str, *, timeout_s: float = 120.0) -> FleetPublic:
        """Poll until every acknowledged packet is applied (`in_flight == 0`, not rebuilding)."""
        deadline = time.monotonic() + timeout_s
        while True:
            f = self.fleet(fleet_id)
            if f.in_flight == 0 and not f.rebuilding and f.queue_depth == 0:
                return f
            if time.monotonic() > deadline:
                raise ClientError(f"fleet {fleet_id} still has {f.in_flight} packets in flight")
            time.sleep(0.02)

    def follow(
        self, fleet_id: str, *, max_events: int = 100, timeout_s: float = 60.0
    ) -> Iterator[PosesPublic]:
        """Pose updates from the server-sent-events stream, until max_events or timeout_s."""
        params = {"max_events": max_events, "timeout_s": timeout_s}
        with self._http.stream(
            "GET", f"/v1/fleets/{fleet_id}/stream", params=params, headers=self._auth()
        ) as resp:
            self._raise_for(resp, resp.read() if resp.status_code >= 400 else b"")
            data: list[str] = []
            for line in resp.iter_lines():
                if line.startswith("data:"):
                    data.append(line[5:].strip())
                elif not line and data:
                    yield PosesPublic.model_validate_json("\n".join(data))
                    data = []

    def batch(self, run_log: bytes, *, method: str | None = None) -> BatchPublic:
        """Replay a run log on the server (the `gpc replay` code path); sends the admin token if
        set, else the fleet token."""
        params = {"method": method} if method else {}
        headers = {
            **self._auth(self.admin_token or self.token),
            "Content-Type": "application/octet-stream",
        }
        doc = self._json("POST", "/v1/batch", content=run_log, headers=headers, params=params)
        return BatchPublic.model_validate(doc)

    # --- transport ------------------------------------------------------------------------

    def _auth(self, token: str | None = None) -> dict[str, str]:
        token = token or self.token
        return {"Authorization": f"Bearer {token}"} if token else {}

    def _json(self, method: str, url: str, **kw: Any) -> Any:
        return self.request(method, url, **kw).json()

    def request(self, method: str, url: str, **kw: Any) -> httpx.Response:
        """One request with retries on 429/5xx/connection errors; raises ClientError on 4xx."""
        headers = {**self._auth(), **kw.pop("headers", {})}
        deadline = time.monotonic() + self._deadline_s
        content = kw.get("content")
        for attempt in range(1, self._max_attempts + 1):
            delay = min(self._max_backoff_s, self._backoff_s * 2 ** (attempt - 1))
            delay *= 0.5 + self._rng.random()
            try:
                resp = self._http.request(method, url, headers=headers, **kw)
                self.bytes_sent += len(content) if isinstance(content, bytes) else 0
            except _RETRY_EXC as exc:
                why = f"{type(exc).__name__}: {exc}"
            else:
                if resp.status_code not in _RETRY_STATUS:
                    self._raise_for(resp, resp.content)
                    return resp
                why = f"HTTP {resp.status_code}"
                retry_after = resp.headers.get("retry-after", "")
                if retry_after.isdigit():
                    delay = max(delay, float(retry_after))
            if attempt == self._max_attempts or time.monotonic() + delay > deadline:
                raise ClientError(f"{method} {url} failed after {attempt} attempts ({why})")
            self.retries += 1
            log.debug("%s %s: %s; retry %d in %.2f s", method, url, why, attempt, delay)
            time.sleep(delay)
        raise AssertionError("unreachable")

    @staticmethod
    def _raise_for(resp: httpx.Response, body: bytes) -> None:
        if resp.status_code < 400:
            return
        try:
            detail = json.loads(body).get("detail", body.decode(errors="replace"))
        except (ValueError, AttributeError):
            detail = body.decode(errors="replace")
        raise ClientError(f"HTTP {resp.status_code}: {detail}", resp.status_code)
