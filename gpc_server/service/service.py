"""The fleet service: every fleet's session over one store, tokens, and restart rebuild.

Framework-free (no FastAPI here): `api/` calls these methods and maps the errors they raise.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

from api.errors import InputError
from gpc_server.config import GPCConfig
from gpc_server.methods import METHODS
from gpc_server.runlog import RunMeta
from gpc_server.service.errors import Forbidden, NotAuthenticated, UnknownFleet
from gpc_server.service.metrics import ServiceMetrics
from gpc_server.service.session import FleetSession
from gpc_server.service.store import FleetRow, Store
from gpc_server.service.tokens import new_fleet_id, new_token, token_digest, token_opens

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

    def create_fleet(
        self, *, method: str | None = None, meta: dict[str, Any] | None = None
    ) -> tuple[FleetSession, str]:
        """A new fleet and its bearer token (returned once, stored only as a digest)."""
        name = method or default_method(self.cfg)
        if name not in METHODS:
            raise InputError(f"unknown method {name!r}: choose one of {', '.join(sorted(METHODS))}")
        run_meta = RunMeta.model_validate({"dataset": "service", **(meta or {})})
        token = new_token()
        row = FleetRow(
            new_fleet_id(), token_digest(token), name, run_meta.model_dump_json(), time.time()
        )
        session = FleetSession(row, self.store, self.cfg, self.metrics)
        with self._lock:
            self.store.add_fleet(row)
            self._fleets[row.fleet_id] = session
        session.start()
        log.info("service: fleet %s created (method %s)", row.fleet_id, name)
        return session, token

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
