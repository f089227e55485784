"""The durable store: one SQLite file in WAL mode, written before anything is acknowledged.

Tables:
- `fleets`: id, SHA-256 of the token, method, run meta (JSON), creation time;
- `events`: every accepted agent registration and packet of every fleet, in arrival order
  (`idx`), the packet as msgpack bytes (`wire.encode_packet`) and their SHA-256, unique per
  (fleet, agent, seq);
- `snapshots`: per fleet, how many events were applied and the latest estimates then (JSON);
- `estimator_snapshots`: per fleet, the estimator's state after `n_applied` events (msgpack of
  plain data, `service/snapshot.py`), for the methods whose state is plain data;
- `fleet_requests`: the `Idempotency-Key` of each POST /v1/fleets, its request digest, its fleet.

Rebuilding a fleet replays its events in release order through the same sequencer and
estimator (from the estimator snapshot on, where there is one), so it reaches the estimates it
had; nothing here is ever unpickled.
"""

from __future__ import annotations

import hashlib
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
CREATE TABLE IF NOT EXISTS estimator_snapshots (
    fleet_id TEXT PRIMARY KEY, n_applied INTEGER NOT NULL, fingerprint TEXT NOT NULL,
    apply_errors INTEGER NOT NULL, state BLOB NOT NULL, written_s REAL NOT NULL);
CREATE TABLE IF NOT EXISTS fleet_requests (
    idempotency_key TEXT PRIMARY KEY, request_sha256 TEXT NOT NULL, fleet_id TEXT NOT NULL,
    created_s REAL NOT NULL);
"""


def body_digest(body: bytes) -> str:
    """SHA-256 of a stored packet's bytes: a repeated seq must carry the same digest."""
    return hashlib.sha256(body).hexdigest()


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


@dataclass(frozen=True)
class EstimatorSnapshot:
    n_applied: int  # events of the release order the state includes
    fingerprint: str  # method, meta and estimator config it was taken under
    apply_errors: int
    state: bytes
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
        columns = {r[1] for r in self._db.execute("PRAGMA table_info(events)")}
        if "body_sha256" not in columns:  # a store written before content digests
            self._db.execute("ALTER TABLE events ADD COLUMN body_sha256 TEXT")

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def add_fleet(self, row: FleetRow, request: tuple[str, str] | None = None) -> None:
        """Store a fleet; with `request` = (idempotency key, request digest) in one transaction."""
        with self._lock, self._db:
            self._db.execute(
                "INSERT INTO fleets VALUES (?, ?, ?, ?, ?)",
                (row.fleet_id, row.token_sha256, row.method, row.meta_json, row.created_s),
            )
            if request is not None:
                self._db.execute(
                    "INSERT INTO fleet_requests VALUES (?, ?, ?, ?)",
                    (*request, row.fleet_id, row.created_s),
                )

    def fleet_request(self, key: str) -> tuple[str, str] | None:
        """(request digest, fleet id) of an idempotency key already used."""
        with self._lock:
            row = self._db.execute(
                "SELECT request_sha256, fleet_id FROM fleet_requests WHERE idempotency_key = ?",
                (key,),
            ).fetchone()
        return None if row is None else (row[0], row[1])

    def set_token(self, fleet_id: str, token_sha256: str) -> None:
        with self._lock, self._db:
            self._db.execute(
                "UPDATE fleets SET token_sha256 = ? WHERE fleet_id = ?", (token_sha256, fleet_id)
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
                        "INSERT INTO events (fleet_id, kind, agent_id, seq, body, body_sha256) "
                        "VALUES (?, ?, ?, ?, ?, ?)",
                        (fleet_id, kind, agent_id, seq, body, body_digest(body)),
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

    def packet_digests(
        self, fleet_id: str, keys: list[tuple[str, int]]
    ) -> dict[tuple[str, int], str]:
        """SHA-256 of the stored bodies of these (agent_id, seq), where stored."""
        out: dict[tuple[str, int], str] = {}
        with self._lock:
            for agent_id, seq in keys:
                row = self._db.execute(
                    "SELECT body_sha256, body FROM events WHERE fleet_id = ? AND kind = 'packet' "
                    "AND agent_id = ? AND seq = ?",
                    (fleet_id, agent_id, seq),
                ).fetchone()
                if row is not None:
                    out[(agent_id, seq)] = row[0] or body_digest(row[1])
        return out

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

    def write_estimator_snapshot(self, fleet_id: str, snap: EstimatorSnapshot) -> None:
        with self._lock, self._db:
            self._db.execute(
                "INSERT OR REPLACE INTO estimator_snapshots VALUES (?, ?, ?, ?, ?, ?)",
                (
                    fleet_id,
                    snap.n_applied,
                    snap.fingerprint,
                    snap.apply_errors,
                    snap.state,
                    snap.written_s,
                ),
            )

    def estimator_snapshot(self, fleet_id: str) -> EstimatorSnapshot | None:
        with self._lock:
            row = self._db.execute(
                "SELECT n_applied, fingerprint, apply_errors, state, written_s "
                "FROM estimator_snapshots WHERE fleet_id = ?",
                (fleet_id,),
            ).fetchone()
        return None if row is None else EstimatorSnapshot(*row)
