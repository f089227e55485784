"""Trials against a live server on 127.0.0.1: the crash trial and the latency/throughput load.

Shared by `tests/service/` and `gpc bench crash | service`; every loop is bounded in count and
in time.
"""

from __future__ import annotations

import logging
import random
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from api.client import GPCClient
from api.server import ServerProcess
from gpc_server.config import GPCConfig
from gpc_server.replay import replay
from gpc_server.runlog import RunLog
from gpc_server.service.tokens import new_admin_token

log = logging.getLogger(__name__)


@dataclass
class CrashResult:
    kills: int
    packets: int
    acked: int
    lost_acked: int  # acknowledged packets missing after a restart (must be 0)
    max_diff_m: float  # final estimates vs an uninterrupted run (must be <= 1e-6)
    missing_stamps: int  # packets of the run absent from the final trajectories
    client_retries: int
    wall_s: float
    restart_s: list[float] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        out = {k: v for k, v in self.__dict__.items() if k != "restart_s"}
        r = self.restart_s
        out["restart_s_mean"] = float(np.mean(r)) if r else None
        out["restart_s_max"] = float(np.max(r)) if r else None
        return out


def crash_trial(
    run: RunLog,
    data_dir: Path,
    *,
    kills: int,
    seed: int = 0,
    batch: int = 10,
    method: str | None = None,
    timeout_s: float = 600.0,
) -> CrashResult:
    """Stream `run` into a `gpc serve` subprocess, SIGKILL it `kills` times at random moments
    (random acknowledged-batch counts plus a random sub-request delay), restart it each time,
    and check after every restart that each acknowledged packet is still there."""
    rng = random.Random(seed)
    n_batches = -(-len(run.packets) // batch)
    at = sorted(rng.sample(range(1, max(n_batches, kills + 1)), kills))
    server = ServerProcess(data_dir)
    server.start()
    t0 = time.monotonic()
    acked: dict[str, int] = {}
    progress, fired = [0], [0]
    lost, restarts = [0], []
    stop = threading.Event()

    def killer(fleet_id: str, token: str) -> None:
        for target in at:
            while progress[0] < target and not stop.is_set():
                time.sleep(0.001)
            if stop.is_set():
                return
            time.sleep(rng.uniform(0.0, 0.01))
            before = dict(acked)
            server.kill()
            fired[0] += 1
            t = time.monotonic()
            server.start(rebuilt=False)
            restarts.append(time.monotonic() - t)
            with GPCClient(server.url, token=token) as check:
                after = {a.agent_id: a.next_seq for a in check.agents(fleet_id)}
            lost[0] += sum(max(0, s + 1 - after.get(a, 0)) for a, s in before.items())

    try:
        with GPCClient(
            server.url,
            retry_deadline_s=timeout_s,
            max_attempts=10_000,
            max_backoff_s=0.2,
            seed=seed,
            admin_token=server.admin_token,
        ) as client:
            fleet = client.create_fleet(method=method, meta=run.header.meta.model_dump(mode="json"))
            client.register_agents(fleet.fleet_id, run.header.agents)
            assert client.token is not None
            thread = threading.Thread(target=killer, args=(fleet.fleet_id, client.token))
            thread.start()
            try:
                for k in range(n_batches):
                    while fired[0] < sum(t < k for t in at) and thread.is_alive():
                        time.sleep(0.001)  # each kill lands inside its batch, never after
                    part = run.packets[k * batch : (k + 1) * batch]
                    client.post_packets(fleet.fleet_id, part, batch_size=batch)
                    for p in part:
                        acked[p.agent_id] = max(acked.get(p.agent_id, -1), p.seq)
                    progress[0] = k + 1
                    if time.monotonic() - t0 > timeout_s:
                        raise TimeoutError(f"crash trial over {timeout_s} s")
            finally:
                stop.set()
                thread.join(timeout_s)
            client.wait_idle(fleet.fleet_id, timeout_s=timeout_s)
            got = {a: client.trajectory(fleet.fleet_id, a) for a in run.agents}
            retries = client.retries
    finally:
        server.stop()
    expected = replay(run, fleet.method, GPCConfig()).result.estimates
    diff, missing = 0.0, 0
    for a, traj in expected.items():
        g = got[a]
        missing += len(traj) - len(g.stamps_s)
        if len(g.stamps_s) == len(traj):
            diff = max(diff, float(np.abs(np.asarray(g.xyt)[:, :2] - traj.xyt[:, :2]).max()))
        else:
            diff = float("inf")
    return CrashResult(
        kills=len(restarts),
        packets=len(run.packets),
        acked=sum(s + 1 for s in acked.values()),
        lost_acked=lost[0],
        max_diff_m=diff,
        missing_stamps=missing,
        client_retries=retries,
        wall_s=time.monotonic() - t0,
        restart_s=restarts,
    )


# --- restart: from the estimator snapshot, or replaying the whole log ---------------------


@dataclass
class RestartRun:
    snapshot_restore: bool
    ready_s: float  # start of the process to /readyz 200
    rebuild_s: float  # the fleet's own rebuild (restore + replay)
    restored_from: int | None
    max_diff_m: float  # final estimates vs the server that never stopped


@dataclass
class RestartResult:
    method: str
    events: int
    not_snapshotable: str | None
    runs: list[RestartRun]

    def to_json(self) -> dict[str, Any]:
        by = {("snapshot" if r.snapshot_restore else "full_replay"): r for r in self.runs}
        out: dict[str, Any] = {
            "method": self.method,
            "events": self.events,
            "not_snapshotable": self.not_snapshotable,
        }
        for name, r in by.items():
            out[f"rebuild_s_{name}"] = round(r.rebuild_s, 4)
            out[f"ready_s_{name}"] = round(r.ready_s, 3)
            out[f"restored_from_{name}"] = r.restored_from
            out[f"replayed_{name}"] = self.events - (r.restored_from or 0)
            out[f"max_diff_m_{name}"] = r.max_diff_m
        if len(by) == 2:
            out["rebuild_ratio_full_over_snapshot"] = round(
                by["full_replay"].rebuild_s / max(by["snapshot"].rebuild_s, 1e-9), 2
            )
            out["ready_ratio_full_over_snapshot"] = round(
                by["full_replay"].ready_s / max(by["snapshot"].ready_s, 1e-9), 2
            )
        return out


def restart_trial(
    run: RunLog,
    data_dir: Path,
    *,
    method: str,
    snapshot_every: int = 500,
    tail: int = 250,
    batch: int = 500,
    timeout_s: float = 600.0,
) -> RestartResult:
    """Stream `run` into `gpc serve`, read the final trajectories, SIGKILL it, then restart it
    twice on the same store: once from the estimator snapshot (`server.snapshot_restore`), once
    replaying the whole log; each time time the rebuild and compare the trajectories.

    The run is cut so that the last snapshot lies `tail` events before the end (a crash lands
    on average half a snapshot interval after one): the first part ends one event after a
    multiple of `snapshot_every` and is applied before the last `tail - 1` packets are sent."""
    admin = new_admin_token()
    env = {"GPC_SERVER__ADMIN_TOKEN": admin, "GPC_SERVER__SNAPSHOT_EVERY": str(snapshot_every)}
    n_agents = len(run.header.agents)
    m = (n_agents + len(run.packets) - tail) // snapshot_every
    head = m * snapshot_every + 1 - n_agents
    if m < 1 or head <= 0:
        raise ValueError(f"a run of {len(run.packets)} packets is too short for the trial")
    packets = run.packets[: head + tail - 1]
    first = ServerProcess(data_dir, env=env)
    try:
        first.start(timeout_s=timeout_s)
        with GPCClient(first.url, admin_token=admin, retry_deadline_s=timeout_s) as client:
            meta = run.header.meta.model_dump(mode="json")
            fleet = client.create_fleet(method=method, meta=meta)
            client.register_agents(fleet.fleet_id, run.header.agents)
            for part in (packets[:head], packets[head:]):
                client.post_packets(fleet.fleet_id, part, batch_size=batch)
                state = client.wait_idle(fleet.fleet_id, timeout_s=timeout_s)
            token = client.token
            before = {a: client.trajectory(fleet.fleet_id, a) for a in run.agents}
    finally:
        first.kill()
    runs = []
    for use in (True, False):
        flag = {"GPC_SERVER__SNAPSHOT_RESTORE": "true" if use else "false"}
        server = ServerProcess(data_dir, env={**env, **flag})
        t0 = time.monotonic()
        try:
            server.start(timeout_s=timeout_s)
            ready_s = time.monotonic() - t0
            with GPCClient(server.url, token=token) as client:
                f = client.fleet(fleet.fleet_id)
                diff = 0.0
                for a, t in before.items():
                    got = client.trajectory(fleet.fleet_id, a)
                    if len(got.stamps_s) != len(t.stamps_s):
                        diff = float("inf")
                        break
                    d = np.abs(np.asarray(got.xyt)[:, :2] - np.asarray(t.xyt)[:, :2])
                    diff = max(diff, float(d.max()))
        finally:
            server.kill()
        assert f.rebuild_s is not None
        runs.append(RestartRun(use, ready_s, f.rebuild_s, f.restored_from, diff))
    return RestartResult(method, state.applied, state.not_snapshotable, runs)


# --- latency and throughput --------------------------------------------------------------


@dataclass
class LoadResult:
    agents: int
    rate_hz: float
    seconds: float
    sent: int
    achieved_hz_per_agent: float
    latency_ms: list[float]

    @property
    def p50_ms(self) -> float:
        return float(np.percentile(self.latency_ms, 50)) if self.latency_ms else float("inf")

    @property
    def p95_ms(self) -> float:
        return float(np.percentile(self.latency_ms, 95)) if self.latency_ms else float("inf")

    def sustained(self) -> bool:
        """Kept up: at least 95 % of the packet rate, p95 latency under one period."""
        return (
            self.achieved_hz_per_agent >= 0.95 * self.rate_hz
            and self.p95_ms < 1000.0 / self.rate_hz
        )


def load_trial(
    url: str,
    run: RunLog,
    *,
    agents: int,
    rate_hz: float = 10.0,
    seconds: float = 3.0,
    method: str | None = None,
    admin_token: str,
) -> LoadResult:
    """`agents` threads, each posting its own agent's packets (one per request, msgpack) at
    `rate_hz` to the per-agent route with `?wait=true`, which answers once the packet is
    applied: latency = POST start to pose readable."""
    from gpc_server.service.wire import MSGPACK, encode_batch

    specs = run.header.agents[:agents]
    with GPCClient(url, admin_token=admin_token) as admin:
        fleet = admin.create_fleet(method=method, meta=run.header.meta.model_dump(mode="json"))
        admin.register_agents(fleet.fleet_id, specs)
        token = admin.token
    ids = {s.agent_id for s in specs}
    per_agent = {
        a: [  # ranges to agents outside the subset would be refused: drop them
            p.model_copy(update={"ranges": [r for r in p.ranges if r.to_agent in ids]})
            for p in run.packets
            if p.agent_id == a
        ]
        for a in ids
    }
    latencies: list[float] = []
    sent = [0]
    lock = threading.Lock()
    n_steps = int(seconds * rate_hz)
    start = time.monotonic() + 0.2

    def agent_loop(agent_id: str) -> None:
        headers = {"Authorization": f"Bearer {token}", "Content-Type": MSGPACK}
        base = f"{url}/v1/fleets/{fleet.fleet_id}"
        with httpx.Client(timeout=10.0) as http:
            for k, p in enumerate(per_agent[agent_id][:n_steps]):
                due = start + k / rate_hz
                time.sleep(max(0.0, due - time.monotonic()))
                t = time.perf_counter()
                url_k = f"{base}/agents/{agent_id}/measurements?wait=true"
                r = http.post(url_k, content=encode_batch([p]), headers=headers)
                if r.status_code == 200 and r.json()["applied"]:
                    with lock:
                        latencies.append(1000.0 * (time.perf_counter() - t))
                        sent[0] += 1
                else:
                    log.warning("load: %s seq %d: %s", agent_id, p.seq, r.text[:200])

    threads = [threading.Thread(target=agent_loop, args=(s.agent_id,)) for s in specs]
    for th in threads:
        th.start()
    for th in threads:
        th.join(seconds * 4 + 30)
    elapsed = max(time.monotonic() - start, 1e-9)
    return LoadResult(
        agents=len(specs),
        rate_hz=rate_hz,
        seconds=elapsed,
        sent=sent[0],
        achieved_hz_per_agent=sent[0] / len(specs) / elapsed,
        latency_ms=latencies,
    )


# --- fuzzing -------------------------------------------------------------------------------


@dataclass
class FuzzResult:
    cases: int
    operations: int
    by_status: dict[int, int]
    server_errors: list[str]
    wall_s: float

    def to_json(self) -> dict[str, Any]:
        return {
            "cases": self.cases,
            "operations": self.operations,
            "by_status": {str(k): v for k, v in sorted(self.by_status.items())},
            "server_errors": len(self.server_errors),
            "server_error_examples": self.server_errors[:5],
            "wall_s": round(self.wall_s, 3),
        }


def fuzz(
    url: str,
    run: RunLog,
    *,
    cases: int,
    admin_token: str,
    time_limit_s: float = 600.0,
    method: str | None = None,
) -> FuzzResult:
    """schemathesis against `/openapi.json`: positive and negative cases for every operation
    but the stream (it stays open), three in four aimed at a real fleet with its token (the
    admin token for the fleet-less routes) so they get past auth; counts every status, keeps
    the 5xx. Stops at `cases` or the limit."""
    try:
        import schemathesis
        from hypothesis import HealthCheck, Verbosity, given, settings
        from hypothesis.errors import Unsatisfiable
        from schemathesis.core.result import Ok
    except ImportError as exc:
        from api.errors import MissingDependencyError

        raise MissingDependencyError(
            "fuzzing needs schemathesis: pip install -e '.[dev]' (or pip install schemathesis)"
        ) from exc
    with GPCClient(url, admin_token=admin_token) as admin:
        fleet = admin.create_fleet(method=method, meta=run.header.meta.model_dump(mode="json"))
        admin.register_agents(fleet.fleet_id, run.header.agents)
        admin.post_packets(fleet.fleet_id, run.packets[:30])
        auth = {"Authorization": f"Bearer {admin.token}"}
        admin_auth = {"Authorization": f"Bearer {admin_token}"}
    schema = schemathesis.openapi.from_url(f"{url}/openapi.json")
    ops = [r.ok() for r in schema.get_all_operations() if isinstance(r, Ok)]
    ops = [op for op in ops if not op.path.endswith("/stream")]
    modes = list(schemathesis.GenerationMode)
    per_round = max(1, cases // (len(ops) * len(modes) * 4))
    by_status: dict[int, int] = {}
    errors: list[str] = []
    n = [0]
    t0 = time.monotonic()
    barren: set[tuple[str, str]] = set()  # (operation, mode) with nothing to generate

    def call(case: Any) -> None:
        n[0] += 1
        aim = n[0] % 4 != 0
        if aim and case.path_parameters and "fleet_id" in case.path_parameters:
            case.path_parameters["fleet_id"] = fleet.fleet_id
            if "agent_id" in case.path_parameters and n[0] % 2:
                case.path_parameters["agent_id"] = "a0"
        fleetless = case.path in ("/v1/fleets", "/v1/batch")
        headers = (admin_auth if fleetless else auth) if aim else None
        resp = case.call(base_url=url, headers=headers, timeout=30)
        by_status[resp.status_code] = by_status.get(resp.status_code, 0) + 1
        if resp.status_code >= 500:
            errors.append(f"{case.method} {case.formatted_path} -> {resp.status_code}")

    while n[0] < cases and time.monotonic() - t0 < time_limit_s:
        before = n[0]
        for op in ops:
            for mode in modes:
                if n[0] >= cases or time.monotonic() - t0 > time_limit_s:
                    break
                if (op.label, mode.value) in barren:
                    continue
                strategy = op.as_strategy(generation_mode=mode)
                test = settings(
                    max_examples=per_round,
                    deadline=None,
                    database=None,
                    suppress_health_check=list(HealthCheck),
                    verbosity=Verbosity.quiet,
                )(given(strategy)(call))
                try:
                    test()
                except Unsatisfiable:
                    barren.add((op.label, mode.value))
        if n[0] == before:
            break
    return FuzzResult(n[0], len(ops), by_status, errors, time.monotonic() - t0)
