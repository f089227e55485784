"""One live fleet: its estimator, fed by one worker thread behind a bounded queue.

Accepting a request (any HTTP thread, under the fleet's accept lock): validate every packet
against the registered agents, ask the sequencer for each verdict, refuse the whole request if
a packet is too old (409) or the queue is full (429), else write the new packets to the store
in one transaction, then queue what the sequencer releases. Only then is the request
acknowledged. The worker is the only thread that touches the estimator while it runs; reads
take the same lock (iSAM2 is not thread-safe) or use the estimates the worker last published.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from api.errors import GPCError, InputError
from api.schemas import AgentSpec, MeasurementPacket
from gpc_server.config import GPCConfig
from gpc_server.methods import AgentEstimate, make_estimator
from gpc_server.runlog import RunMeta
from gpc_server.service.errors import (
    AgentConflict,
    Busy,
    NotReady,
    SeqConflict,
    SeqTooOld,
    UnknownAgent,
)
from gpc_server.service.metrics import ServiceMetrics
from gpc_server.service.sequencer import Sequencer
from gpc_server.service.snapshot import NotSnapshotable, capture, fingerprint, restore
from gpc_server.service.store import (
    EstimatorSnapshot,
    EventKind,
    FleetRow,
    Snapshot,
    Store,
    body_digest,
)
from gpc_server.service.wire import decode_packet, encode_packet
from gpc_server.trajectory import Trajectory
from graph.fleet_graph import FleetGraph

log = logging.getLogger(__name__)
_DRAIN = 256  # jobs applied per estimator lock / published estimate


@dataclass
class _Job:
    idx: int
    kind: EventKind
    payload: AgentSpec | MeasurementPacket | None  # None: read it from the store (rebuild)
    accepted_s: float | None = None


@dataclass(frozen=True)
class Ack:
    accepted: int
    duplicates: int
    queue_depth: int
    next_seq: dict[str, int]
    released: int  # events released to the worker so far, this request's included


class FleetSession:
    def __init__(self, row: FleetRow, store: Store, cfg: GPCConfig, metrics: ServiceMetrics):
        self.fleet_id, self.method, self.token_sha256 = row.fleet_id, row.method, row.token_sha256
        self.created_s = row.created_s
        self.meta = RunMeta.model_validate_json(row.meta_json)
        self._fingerprint = fingerprint(row.method, row.meta_json, cfg)
        self._store, self._cfg, self._metrics = store, cfg, metrics
        self._estimator = make_estimator(self.method, self.meta, cfg)
        self._specs: dict[str, AgentSpec] = {}
        # the estimator's world-anchor decision at the fleet's first packet (None before it),
        # taken here in store order so a registration it refuses is refused before it is stored
        self._anchored: bool | None = None
        self._seq: Sequencer[_Job] = Sequencer(cfg.server.reorder_window)
        self._accept_lock, self._est_lock = threading.Lock(), threading.Lock()
        self._queue: queue.Queue[_Job] = queue.Queue()
        self._replay: list[int] = []
        self._latest: dict[str, AgentEstimate] = {}
        self._stats: dict[str, Any] = {}
        self._snapshot: Snapshot | None = None
        self.version = self.n_stored = self.n_applied = self.apply_errors = 0
        self.rebuilding = False
        self.rebuild_s: float | None = None  # the last rebuild's wall time
        self._rebuilt = False  # the whole log was applied (a snapshot is consistent)
        self._snapshot_n = 0  # n_applied of the last estimator snapshot written or loaded
        self.restored_from: int | None = None  # events the estimator snapshot skipped
        self.not_snapshotable: str | None = None  # why this method's state is not captured
        self.graph_rebase: dict[str, Any] | None = _graph_rebase(self._estimator)
        try:  # a fresh estimator already shows most reasons (an iSAM2 graph ...)
            capture(self._estimator)
        except NotSnapshotable as exc:
            self.not_snapshotable = str(exc)
        self._n_released = 0
        self._applied = threading.Condition()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"gpc-{self.fleet_id}", daemon=True)

    # --- life cycle -----------------------------------------------------------------------

    def load(self) -> None:
        """Rebuild specs and sequencer from the store; the worker then replays the estimator."""
        for body in self._store.agent_bodies(self.fleet_id):
            spec = AgentSpec.model_validate_json(body)
            self._specs[spec.agent_id] = spec
        registered: list[str] = []  # in store order, for the first packet's anchor decision
        for idx, kind, agent_id, seq in self._store.event_keys(self.fleet_id):
            self.n_stored += 1
            if kind == "agent":
                registered.append(agent_id)
            else:
                self._note_first_packet(self._specs[a] for a in registered)
            if kind == "agent" or seq is None:
                self._replay.append(idx)
            else:
                released = self._seq.offer(agent_id, seq, _Job(idx, kind, None))
                self._replay.extend(j.idx for j in released)
        self._snapshot = self._store.snapshot(self.fleet_id)
        if self._snapshot is not None:
            self._latest = _estimates_from_json(self._snapshot.latest_json)
        self.rebuilding = bool(self._replay)
        self._n_released = len(self._replay)

    def start(self) -> None:
        self._thread.start()

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop the worker; after a clean stop, snapshot what was applied since the last one
        (a graceful restart then replays nothing)."""
        with self._accept_lock:
            self._stop.set()
        self._thread.join(timeout_s)
        if self._rebuilt and not self._thread.is_alive() and self.n_applied > self._snapshot_n:
            self._write_snapshots(self._latest)

    # --- writes ---------------------------------------------------------------------------

    def register(self, spec: AgentSpec) -> bool:
        """Register an agent; False if it already is, with the same spec."""
        with self._accept_lock:
            self._check_open()
            old = self._specs.get(spec.agent_id)
            if old is not None:
                if old == spec:
                    return False
                raise AgentConflict(
                    f"agent {spec.agent_id!r} is already registered in fleet {self.fleet_id} "
                    "with a different spec: register it under a new agent_id"
                )
            refusal = _start_pose_refusal(self._estimator, spec, bool(self._anchored))
            if refusal is not None:
                raise AgentConflict(f"fleet {self.fleet_id}: {refusal}")
            body = spec.model_dump_json().encode()
            [idx] = self._store.append(self.fleet_id, [("agent", spec.agent_id, None, body)])
            self._specs[spec.agent_id] = spec
            self.n_stored += 1
            self._put(_Job(idx, "agent", spec))
        return True

    def _note_first_packet(self, registered: Iterable[AgentSpec]) -> None:
        """At the first stored packet: is the fleet anchored at its first agent's start
        (`GraphEstimator.world_anchored_by`; methods without the rule never are)?"""
        if self._anchored is not None:
            return
        anchored_by = getattr(self._estimator, "world_anchored_by", None)
        self._anchored = bool(anchored_by(list(registered))) if anchored_by else False

    def accept(self, packets: list[MeasurementPacket]) -> Ack:
        """Store and queue a batch of packets, all or none; repeats are acknowledged only."""
        for i, p in enumerate(packets):
            self._check_packet(i, p)
        with self._accept_lock:
            self._check_open()
            verdicts = self._seq.plan([(p.agent_id, p.seq) for p in packets])
            old = [p for p, v in zip(packets, verdicts, strict=True) if v == "too_old"]
            if old:
                raise self._too_old(old)
            new = [p for p, v in zip(packets, verdicts, strict=True) if v == "new"]
            bodies = {(p.agent_id, p.seq): encode_packet(p) for p in new}
            repeats = [p for p, v in zip(packets, verdicts, strict=True) if v == "duplicate"]
            if repeats:
                self._check_repeats(repeats, bodies)
            depth = self._queue.qsize()
            if depth + len(new) > self._cfg.server.queue_max_packets:
                raise Busy(
                    f"fleet {self.fleet_id} has {depth} packets queued (limit "
                    f"{self._cfg.server.queue_max_packets}): retry after the Retry-After delay",
                    self._cfg.server.retry_after_s,
                )
            if new:
                rows = [("packet", p.agent_id, p.seq, bodies[(p.agent_id, p.seq)]) for p in new]
                idx = self._store.append(self.fleet_id, rows)  # type: ignore[arg-type]
                self._note_first_packet(self._specs.values())
                now = time.perf_counter()
                for p, i in zip(new, idx, strict=True):
                    for job in self._seq.offer(p.agent_id, p.seq, _Job(i, "packet", p, now)):
                        self._put(job)
                self.n_stored += len(new)
            next_seq = {a: self._seq.next_seq(a) for a in {p.agent_id for p in packets}}
            released = self._n_released
        self._metrics.packets_accepted.labels(self.fleet_id).inc(len(new))
        self._metrics.packets_duplicate.labels(self.fleet_id).inc(len(packets) - len(new))
        return Ack(len(new), len(packets) - len(new), self._queue.qsize(), next_seq, released)

    def _check_repeats(
        self, repeats: list[MeasurementPacket], bodies: dict[tuple[str, int], bytes]
    ) -> None:
        """A repeated seq is acknowledged only if its content is the stored packet's (SHA-256 of
        the stored bytes); else the request is refused, nothing stored."""
        earlier = {k: body_digest(b) for k, b in bodies.items()}  # repeats within this request
        keys = [(p.agent_id, p.seq) for p in repeats if (p.agent_id, p.seq) not in earlier]
        stored = {**self._store.packet_digests(self.fleet_id, keys), **earlier}
        for p in repeats:
            digest = body_digest(encode_packet(p))
            first = stored.get((p.agent_id, p.seq))
            if first is not None and first != digest:
                raise SeqConflict(
                    f"agent {p.agent_id!r} seq {p.seq} was already accepted with other content "
                    f"(sha256 {first[:12]}..., this one {digest[:12]}...): a seq names one "
                    "packet; resend the original, or send new data under the next seq "
                    f"({self._seq.next_seq(p.agent_id)} is the next to apply)"
                )

    def _put(self, job: _Job) -> None:
        self._n_released += 1
        self._queue.put(job)

    def wait_applied(self, released: int, timeout_s: float) -> bool:
        """Block until the first `released` events are applied (read-your-writes), or timeout."""
        with self._applied:
            return self._applied.wait_for(lambda: self.n_applied >= released, timeout_s)

    def _check_open(self) -> None:
        if self._stop.is_set():
            raise NotReady(f"fleet {self.fleet_id} is shutting down: retry against the new server")

    def _check_packet(self, i: int, p: MeasurementPacket) -> None:
        spec = self._specs.get(p.agent_id)
        if spec is None:
            raise UnknownAgent(
                f"packets[{i}]: agent {p.agent_id!r} is not registered in fleet {self.fleet_id}: "
                f"POST /v1/fleets/{self.fleet_id}/agents first"
            )
        if p.scan is not None:
            try:
                spec.check_scan(p.scan)
            except ValueError as exc:
                raise InputError(f"packets[{i}].scan: {exc}") from None
        targets = [r.to_agent for r in p.ranges] + [
            r.to_agent for r in p.range_bearings if r.to_agent is not None
        ]
        for t in targets:
            if t not in self._specs or t == p.agent_id:
                raise InputError(
                    f"packets[{i}]: a range to {t!r}, which is not another registered agent of "
                    f"fleet {self.fleet_id}: register it first or drop the measurement"
                )
        known = self.meta.landmarks_xy_m or {}
        landmarks = [r.landmark_id for r in p.range_bearings if r.landmark_id is not None]
        for lm in landmarks + [r.landmark_id for r in getattr(p, "landmark_ranges", [])]:
            if lm not in known:
                raise InputError(
                    f"packets[{i}]: landmark {lm!r} is not in the fleet's map: "
                    "create the fleet with meta.landmarks_xy_m or drop the measurement"
                )

    def _too_old(self, old: list[MeasurementPacket]) -> SeqTooOld:
        p = old[0]
        seqs = sorted(q.seq for q in old if q.agent_id == p.agent_id)
        return SeqTooOld(
            f"agent {p.agent_id!r}: seq {seqs[:10]} are older than the out-of-order window "
            f"({self._cfg.server.reorder_window}); seq {self._seq.next_seq(p.agent_id)} and later "
            "were already applied: drop these packets and resend the rest"
        )

    # --- the worker -----------------------------------------------------------------------

    def _run(self) -> None:
        try:
            self._apply_replay()
        except Exception:
            log.exception("fleet %s: rebuild failed; serving what was rebuilt", self.fleet_id)
        self.rebuilding = False
        while not self._stop.is_set():
            try:
                jobs = [self._queue.get(timeout=0.1)]
            except queue.Empty:
                continue
            while len(jobs) < _DRAIN:
                try:
                    jobs.append(self._queue.get_nowait())
                except queue.Empty:
                    break
            self._apply(jobs)

    def _restore(self, todo: list[int]) -> list[int]:
        """Load the estimator snapshot if there is a usable one; the events still to replay."""
        snap = self._store.estimator_snapshot(self.fleet_id)
        if snap is None or not self._cfg.server.snapshot_restore:
            return todo
        if snap.fingerprint != self._fingerprint or snap.n_applied > len(todo):
            log.warning(
                "fleet %s: estimator snapshot at %d not usable (method, meta, config or GPC "
                "version changed): replaying the whole log",
                self.fleet_id,
                snap.n_applied,
            )
            return todo
        try:
            fresh = make_estimator(self.method, self.meta, self._cfg)
            self._estimator = restore(fresh, snap.state)
        except NotSnapshotable as exc:
            log.warning("fleet %s: %s: replaying the whole log", self.fleet_id, exc)
            self._estimator = make_estimator(self.method, self.meta, self._cfg)
            return todo
        self.n_applied, self.apply_errors = snap.n_applied, snap.apply_errors
        self.restored_from = self._snapshot_n = snap.n_applied
        with self._est_lock:
            self._latest, self._stats = self._estimator.latest(), self._estimator.stats()
            self.graph_rebase = _graph_rebase(self._estimator)
        log.info("fleet %s: estimator restored at event %d", self.fleet_id, snap.n_applied)
        return todo[snap.n_applied :]

    def _write_snapshots(self, latest: dict[str, AgentEstimate]) -> None:
        """The estimates (served during a rebuild) and, where the method's state is plain data,
        the estimator itself (a restart then replays only what follows)."""
        now, self._snapshot_n = time.time(), self.n_applied
        self._store.write_snapshot(
            self.fleet_id, Snapshot(self.n_applied, _estimates_to_json(latest), now)
        )
        if self.not_snapshotable is not None:
            return
        try:
            with self._est_lock:
                state = capture(self._estimator)
        except NotSnapshotable as exc:
            self.not_snapshotable = str(exc)
            log.info(
                "fleet %s: method %s is not snapshot-able (%s): a restart replays its whole log",
                self.fleet_id,
                self.method,
                exc,
            )
            return
        snap = EstimatorSnapshot(self.n_applied, self._fingerprint, self.apply_errors, state, now)
        self._store.write_estimator_snapshot(self.fleet_id, snap)

    def _apply_replay(self) -> None:
        t0 = time.perf_counter()
        todo, snap = self._restore(self._replay), self._snapshot
        skipped = len(self._replay) - len(todo)
        cut = (
            snap.n_applied - skipped
            if snap is not None and skipped < snap.n_applied <= len(self._replay)
            else None
        )
        start = 0
        while start < len(todo) and not self._stop.is_set():
            end = min(start + _DRAIN, len(todo))
            if cut is not None and start < cut < end:
                end = cut
            self._apply([_Job(i, "packet", None) for i in todo[start:end]])
            if cut is not None and end == cut and snap is not None:
                self._verify(snap)
            start = end
        self._rebuilt = start >= len(todo)
        self._replay = []
        self.rebuild_s = time.perf_counter() - t0
        log.info(
            "fleet %s: rebuilt in %.2f s (%d events from a snapshot, %d replayed)",
            self.fleet_id,
            self.rebuild_s,
            skipped,
            len(todo),
        )

    def _apply(self, jobs: list[_Job]) -> None:
        missing = [j.idx for j in jobs if j.payload is None]
        loaded = {e.idx: e for e in self._store.events(self.fleet_id, missing)}
        n_packets = 0
        with self._est_lock:
            for job in jobs:
                payload = job.payload
                if payload is None:
                    e = loaded[job.idx]
                    payload = (
                        AgentSpec.model_validate_json(e.body)
                        if e.kind == "agent"
                        else decode_packet(e.body)
                    )
                self._feed(payload)
                n_packets += isinstance(payload, MeasurementPacket)
            latest, stats = self._estimator.latest(), self._estimator.stats()
            self.graph_rebase = _graph_rebase(self._estimator)
        n_before, self.n_applied = self.n_applied, self.n_applied + len(jobs)
        if (
            not self.rebuilding
            or self._snapshot is None
            or self.n_applied >= self._snapshot.n_applied
        ):
            self._latest, self._stats = latest, stats
        self.version += 1
        with self._applied:
            self._applied.notify_all()
        now = time.perf_counter()
        for job in jobs:
            if job.accepted_s is not None:
                self._metrics.update_latency.observe(now - job.accepted_s)
        self._metrics.packets_applied.labels(self.fleet_id).inc(n_packets)
        every = self._cfg.server.snapshot_every
        if not self.rebuilding and self.n_applied // every > n_before // every:
            self._write_snapshots(latest)

    def _feed(self, payload: AgentSpec | MeasurementPacket) -> None:
        try:
            if isinstance(payload, AgentSpec):
                self._estimator.add_agent(payload)
            else:
                self._estimator.ingest(payload)
        except GPCError as exc:  # deterministic, so a rebuild skips the same packets
            self.apply_errors += 1
            log.warning("fleet %s: %s not applied: %s", self.fleet_id, type(payload).__name__, exc)

    def _verify(self, snap: Snapshot) -> None:
        with self._est_lock:
            now = self._estimator.latest()
        then = _estimates_from_json(snap.latest_json)
        worst = max(
            (float(np.abs(now[a].xyt - e.xyt).max()) for a, e in then.items() if a in now),
            default=0.0,
        )
        if set(now) != set(then) or worst > 1e-9:
            log.warning("fleet %s: rebuild differs from the snapshot by %.3g", self.fleet_id, worst)
        else:
            log.info("fleet %s: rebuild matches the snapshot at %d", self.fleet_id, snap.n_applied)

    # --- reads ----------------------------------------------------------------------------

    @property
    def specs(self) -> dict[str, AgentSpec]:
        return dict(self._specs)

    @property
    def max_packets_per_request(self) -> int:
        return self._cfg.server.max_packets_per_request

    def next_seq(self, agent_id: str) -> int:
        with self._accept_lock:
            return self._seq.next_seq(agent_id)

    def latest(self) -> dict[str, AgentEstimate]:
        return self._latest

    def trajectories(self) -> dict[str, Trajectory]:
        if self.rebuilding:
            raise NotReady(
                f"fleet {self.fleet_id} is rebuilding from its log: retry in a few seconds "
                "(GET /v1/fleets/{id}/poses serves the last snapshot meanwhile)"
            )
        with self._est_lock:
            return self._estimator.trajectories()

    def trajectory(self, agent_id: str) -> Trajectory:
        if agent_id not in self._specs:
            raise self.unknown_agent(agent_id)
        traj = self.trajectories().get(agent_id)
        if traj is None:
            raise UnknownAgent(f"agent {agent_id!r} has sent no packet yet: nothing to estimate")
        return traj

    def unknown_agent(self, agent_id: str) -> UnknownAgent:
        return UnknownAgent(
            f"agent {agent_id!r} is not registered in fleet {self.fleet_id}: "
            f"POST /v1/fleets/{self.fleet_id}/agents first"
        )

    def status(self) -> dict[str, Any]:
        with self._accept_lock:
            depth, buffered, stored = self._queue.qsize(), self._seq.buffered(), self.n_stored
        return {
            "queue_depth": depth,
            "buffered": buffered,
            "stored": stored,
            "applied": self.n_applied,
            "in_flight": stored - self.n_applied - buffered,
            "apply_errors": self.apply_errors,
            "rebuilding": self.rebuilding,
            "rebuild_s": self.rebuild_s,
            "restored_from": self.restored_from,
            "not_snapshotable": self.not_snapshotable,
            "graph_rebase": self.graph_rebase,
        }

    def gauges(self) -> dict[str, Any]:
        return {**self.status(), "stats": self._stats}

    def stats(self) -> dict[str, Any]:
        return self._stats


def _graph_rebase(estimator: Any) -> dict[str, Any] | None:
    """Whether the estimator's iSAM2 graph rebases, and why it stopped (`FleetGraph.
    rebase_status`); None for a method without one. Read in the worker, after each apply."""
    graph = getattr(estimator, "graph", None)  # GraphEstimator.graph
    return graph.rebase_status() if isinstance(graph, FleetGraph) else None


def _estimates_to_json(latest: dict[str, AgentEstimate]) -> str:
    return json.dumps(
        {
            a: {
                "stamp_s": e.stamp_s,
                "xyt": np.asarray(e.xyt, dtype=float).tolist(),
                "cov_xyt": np.asarray(e.cov_xyt, dtype=float).tolist(),
                "frame": e.frame,
                "merge_state": e.merge_state,
            }
            for a, e in latest.items()
        }
    )


def _estimates_from_json(text: str) -> dict[str, AgentEstimate]:
    return {
        a: AgentEstimate(
            a,
            e["stamp_s"],
            np.array(e["xyt"]),
            np.array(e["cov_xyt"]),
            e["frame"],
            e["merge_state"],
        )
        for a, e in json.loads(text).items()
    }


def _start_pose_refusal(estimator: Any, spec: AgentSpec, anchored: bool) -> str | None:
    """The estimator's reason to refuse `spec` (`GraphEstimator.start_pose_refusal`), if it has
    the rule."""
    refusal = getattr(estimator, "start_pose_refusal", None)
    return None if refusal is None else refusal(spec, anchored)
