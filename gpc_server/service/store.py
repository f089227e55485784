"""The durable store: one SQLite file in WAL mode, written before anything is acknowledged.

Tables:
- `fleets`: id, SHA-256 of the token, method, run meta (JSON), creation time;
- `events`: every accepted agent registration and packet of every fleet, in arrival order
  (`idx`), the packet as msgpack bytes (`wire.encode_packet`), unique per (fleet, agent, seq);
- `snapshots`: per fleet, how many events were applied and the latest estimates then (JSON).

Rebuilding a fleet replays its events in `idx` order through the same sequencer and
estimator, so it reaches the estimates it had; nothing here is ever unpickled.
"""

from __future__ import annotations

import sqlite3
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

EventKind = Literal["agent", "packet"]

_SCHEMA = """
CREATE TABLE IF NOT EXISTS fleets (
    fleet_id TEXT PRIMARY KEY, token_sha256 TEXT NOT NULL, method TEXT NOT NULL,
    meta_json TEXT NOT NULL, created_s REAL NOT NULL);
CREATE TABLE IF NOT EXISTS events (
    idx INTEGER PRIMARY KEY AUTOINCREMENT, fleet_id TEXT NOT NULL, kind TEXT NOT NULL,
    agent_id TEXT NOT NULL, seq INTEGER, body BLOB NOT NULL);
CREATE UNIQUE INDEX IF NOT EXISTS events_packet_seq ON events(fleet_id, agent_id, seq)
    WHERE kind = 'packet';
CREATE INDEX IF NOT EXISTS events_fleet_idx ON events(fleet_id, idx);
CREATE TABLE IF NOT EXISTS snapshots (
    fleet_id TEXT PRIMARY KEY, n_applied INTEGER NOT NULL, latest_json TEXT NOT NULL,
    written_s REAL NOT NULL);
"""


@dataclass(frozen=True)
class FleetRow:
    fleet_id: str
    token_sha256: str
    method: str
    meta_json: str
    created_s: float


@dataclass(frozen=True)
class Event:
    idx: int
    kind: EventKind
    agent_id: str
    seq: int | None
    body: bytes


@dataclass(frozen=True)
class Snapshot:
    n_applied: int
    latest_json: str
    written_s: float


class Store:
    """Thread-safe access to the SQLite file; every write is one committed transaction."""

    def __init__(self, path: str | Path, *, synchronous: str = "FULL") -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute(f"PRAGMA synchronous={'FULL' if synchronous == 'FULL' else 'NORMAL'}")
        self._db.executescript(_SCHEMA)

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def add_fleet(self, row: FleetRow) -> None:
        with self._lock, self._db:
            self._db.execute(
                "INSERT INTO fleets VALUES (?, ?, ?, ?, ?)",
                (row.fleet_id, row.token_sha256, row.method, row.meta_json, row.created_s),
            )

    def fleets(self) -> list[FleetRow]:
        with self._lock:
            rows = self._db.execute("SELECT * FROM fleets ORDER BY created_s").fetchall()
        return [FleetRow(*r) for r in rows]

    def append(
        self, fleet_id: str, events: list[tuple[EventKind, str, int | None, bytes]]
    ) -> list[int]:
        """Write events in one transaction (all or none) and return their `idx`."""
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                idx = [
                    self._db.execute(
                        "INSERT INTO events (fleet_id, kind, agent_id, seq, body) "
                        "VALUES (?, ?, ?, ?, ?)",
                        (fleet_id, kind, agent_id, seq, body),
                    ).lastrowid
                    for kind, agent_id, seq, body in events
                ]
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
        return [int(i) for i in idx if i is not None]

    def event_keys(self, fleet_id: str) -> list[tuple[int, EventKind, str, int | None]]:
        """(idx, kind, agent_id, seq) of every event of a fleet, in arrival order."""
        with self._lock:
            return self._db.execute(
                "SELECT idx, kind, agent_id, seq FROM events WHERE fleet_id = ? ORDER BY idx",
                (fleet_id,),
            ).fetchall()

    def events(self, fleet_id: str, idx: list[int], chunk: int = 500) -> Iterator[Event]:
        """The events with the given `idx`, in the order given."""
        for start in range(0, len(idx), chunk):
            part = idx[start : start + chunk]
            marks = ",".join("?" * len(part))
            with self._lock:
                rows = self._db.execute(
                    f"SELECT idx, kind, agent_id, seq, body FROM events "
                    f"WHERE fleet_id = ? AND idx IN ({marks})",
                    (fleet_id, *part),
                ).fetchall()
            by_idx = {r[0]: Event(*r) for r in rows}
            yield from (by_idx[i] for i in part)

    def agent_bodies(self, fleet_id: str) -> list[bytes]:
        with self._lock:
            rows = self._db.execute(
                "SELECT body FROM events WHERE fleet_id = ? AND kind = 'agent' ORDER BY idx",
                (fleet_id,),
            ).fetchall()
        return [r[0] for r in rows]

    def write_snapshot(self, fleet_id: str, snap: Snapshot) -> None:
        with self._lock, self._db:
            self._db.execute(
                "INSERT OR REPLACE INTO snapshots VALUES (?, ?, ?, ?)",
                (fleet_id, snap.n_applied, snap.latest_json, snap.written_s),
            )

    def snapshot(self, fleet_id: str) -> Snapshot | None:
        with self._lock:
            row = self._db.execute(
                "SELECT n_applied, latest_json, written_s FROM snapshots WHERE fleet_id = ?",
                (fleet_id,),
            ).fetchone()
        return None if row is None else Snapshot(*row)
