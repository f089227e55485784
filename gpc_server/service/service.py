"""The fleet service: every fleet's session over one store, tokens, and restart rebuild.

Framework-free (no FastAPI here): `api/` calls these methods and maps the errors they raise.

Two kinds of bearer token: the server's admin token (`server.admin_token`; creates fleets and
runs batches) and one token per fleet (opens that fleet only, shown once, stored as a digest).
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import threading
import time
from pathlib import Path
from typing import Any

from api.errors import InputError
from gpc_server.config import GPCConfig
from gpc_server.methods import METHODS
from gpc_server.runlog import RunMeta
from gpc_server.service.errors import (
    Forbidden,
    IdempotencyKeyReused,
    NotAuthenticated,
    UnknownFleet,
)
from gpc_server.service.metrics import ServiceMetrics
from gpc_server.service.session import FleetSession
from gpc_server.service.store import FleetRow, Store
from gpc_server.service.tokens import (
    new_admin_token,
    new_fleet_id,
    new_token,
    token_digest,
    token_opens,
)

log = logging.getLogger(__name__)
STORE_FILE = "gpc.sqlite3"


def default_method(cfg: GPCConfig) -> str:
    """`server.method` if set, else the first registered name of `server.method_preference`."""
    if cfg.server.method is not None:
        return cfg.server.method
    for name in cfg.server.method_preference:
        if name in METHODS:
            return name
    return sorted(METHODS)[0]


class FleetService:
    """Open with `start()` (rebuilds every stored fleet), close with `close()`."""

    def __init__(self, cfg: GPCConfig, data_dir: str | Path | None = None) -> None:
        self.cfg = cfg
        self.data_dir = Path(data_dir if data_dir is not None else cfg.server.store_dir)
        self.metrics = ServiceMetrics()
        self.store = Store(self.data_dir / STORE_FILE, synchronous=cfg.server.sqlite_synchronous)
        self._fleets: dict[str, FleetSession] = {}
        self._lock = threading.Lock()
        self.metrics.watch(lambda: list(self._fleets.values()))
        secret = cfg.server.admin_token
        self.admin_token = secret.get_secret_value() if secret is not None else new_admin_token()
        if secret is None:
            log.warning(
                "server.admin_token is not set: this process generated one (fleet creation and "
                "/v1/batch need it); set GPC_SERVER__ADMIN_TOKEN to keep one across restarts"
            )

    def start(self) -> None:
        t0 = time.perf_counter()
        for row in self.store.fleets():
            session = FleetSession(row, self.store, self.cfg, self.metrics)
            session.load()
            self._fleets[row.fleet_id] = session
            session.start()
        log.info("service: %d fleets loaded in %.2f s", len(self._fleets), time.perf_counter() - t0)

    def close(self) -> None:
        for session in list(self._fleets.values()):
            session.close()
        self.store.close()

    def ready(self) -> bool:
        return not any(s.rebuilding for s in self._fleets.values())

    def check_admin(self, token: str | None) -> None:
        """Refuse a request without the server's admin token (401 none, 403 another token)."""
        if not token:
            raise NotAuthenticated(
                "no bearer token: this route needs `Authorization: Bearer <admin token>` "
                "(server.admin_token, printed by `gpc serve`)"
            )
        if not hmac.compare_digest(token.encode(), self.admin_token.encode()):
            raise Forbidden(
                "this token is not the server's admin token: creating fleets needs "
                "server.admin_token (a fleet's token opens only its own fleet)"
            )

    def check_batch(self, token: str | None) -> None:
        """/v1/batch: the admin token, or the token of any fleet of this server."""
        if token:
            digest = token_digest(token)
            if any(hmac.compare_digest(digest, s.token_sha256) for s in self._fleets.values()):
                return
        self.check_admin(token)

    def create_fleet(
        self,
        *,
        method: str | None = None,
        meta: dict[str, Any] | None = None,
        idempotency_key: str | None = None,
    ) -> tuple[FleetSession, str, bool]:
        """A new fleet and its bearer token (returned once, stored only as a digest), and
        whether it was created now (False: a replay of `idempotency_key`).

        A replay of the same key with the same request answers the same fleet with a fresh
        token, which replaces the old one: the store keeps digests only, and a client retries
        because the first answer was lost. The same key with another request is refused.
        """
        name = method or default_method(self.cfg)
        if name not in METHODS:
            raise InputError(f"unknown method {name!r}: choose one of {', '.join(sorted(METHODS))}")
        run_meta = RunMeta.model_validate({"dataset": "service", **(meta or {})})
        request = hashlib.sha256(
            json.dumps(
                {"method": name, "meta": run_meta.model_dump(mode="json")}, sort_keys=True
            ).encode()
        ).hexdigest()
        token = new_token()
        with self._lock:
            if idempotency_key is not None:
                seen = self.store.fleet_request(idempotency_key)
                if seen is not None:
                    return self._replay_create(idempotency_key, request, *seen, token), token, False
            row = FleetRow(
                new_fleet_id(), token_digest(token), name, run_meta.model_dump_json(), time.time()
            )
            session = FleetSession(row, self.store, self.cfg, self.metrics)
            key = None if idempotency_key is None else (idempotency_key, request)
            self.store.add_fleet(row, key)
            self._fleets[row.fleet_id] = session
        session.start()
        log.info("service: fleet %s created (method %s)", row.fleet_id, name)
        return session, token, True

    def _replay_create(
        self, key: str, request: str, seen_request: str, fleet_id: str, token: str
    ) -> FleetSession:
        if seen_request != request:
            raise IdempotencyKeyReused(
                f"Idempotency-Key {key!r} was used for another fleet request (other method or "
                "meta): send a new key with each new fleet, the same key only to retry"
            )
        session = self._fleets[fleet_id]
        digest = token_digest(token)
        self.store.set_token(fleet_id, digest)
        session.token_sha256 = digest
        log.info("service: fleet %s create replayed (key %s): token replaced", fleet_id, key)
        return session

    def fleet(self, fleet_id: str, token: str | None) -> FleetSession:
        """The fleet a bearer token opens; refuses a missing token and every other fleet."""
        if not token:
            raise NotAuthenticated(
                "no bearer token: send `Authorization: Bearer <token>` with the token returned "
                "by POST /v1/fleets"
            )
        session = self._fleets.get(fleet_id)
        if session is None:
            raise UnknownFleet(f"fleet {fleet_id!r} does not exist: create it with POST /v1/fleets")
        if not token_opens(token, session.token_sha256):
            raise Forbidden(
                f"this token does not open fleet {fleet_id}: a token opens only the fleet it was "
                "created with"
            )
        return session

    def fleets(self) -> list[FleetSession]:
        return list(self._fleets.values())
