"""`gpc bench service | crash | fuzz`: the HTTP service against a live `gpc serve` subprocess on
127.0.0.1 (store in a temporary folder). Every loop is bounded in count and time."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Annotated, Any

import typer

from api.errors import GPCError
from gpc_server.cli import ConfigOpt, load
from gpc_server.cli.bench import bench_app
from gpc_server.cli.demo import DEFAULT_METHOD, FAST_METHOD
from gpc_server.cli.serve import http

JsonOpt = Annotated[bool, typer.Option("--json", help="print one JSON object")]
MethodOpt = Annotated[
    str, typer.Option(help="the fleets' method (`gpc`: the full pipeline with the front-end)")
]


def _emit(result: dict[str, Any], as_json: bool) -> None:
    typer.echo(json.dumps(result) if as_json else json.dumps(result, indent=2))


def _sim(agents: int, steps: int, seed: int, config: Path | None) -> Any:
    from gpc_server.sim import simulate

    cfg = load(config)
    sim_cfg = cfg.sim.model_validate(
        {**cfg.sim.model_dump(), "agents": agents, "steps": steps, "seed": seed}
    )
    return simulate(sim_cfg)


def _uses_icp(method: str) -> bool:
    """Methods with ICP, held to 1e-6 m across processes: their replays differed from the live
    run by ~1e-8 m while open3d's ICP ran multi-threaded (one thread since session 12,
    docs/service.md)."""
    return method == "odom-range-icp" or method.startswith("gpc")


@bench_app.command("service")
def service(
    seconds: Annotated[float, typer.Option(help="length of each load step")] = 5.0,
    max_agents: Annotated[int, typer.Option(help="largest fleet tried for max_agents_10hz")] = 96,
    method: MethodOpt = DEFAULT_METHOD,
    as_json: JsonOpt = False,
    config: ConfigOpt = None,
) -> None:
    """Latency from POSTing a scan to its pose being readable at 6 agents x 10 Hz; the largest
    fleet sustained at 10 Hz (>= 95 % of the rate, p95 under 100 ms; fleets of 6, 8, 12, 16, 24
    ...); bytes per agent per 100-step episode of the 6-agent demo fleet.

    \b
    Examples:
      gpc bench service --json
      gpc bench service --method odom-range-icp --json
      GPC_SIM__KNOWN_START=first gpc bench service --json   # the front-end merges frames
    """
    from gpc_server.service.wire import encode_batch

    loadtest, server_mod = http("loadtest"), http("server")
    run = _sim(max_agents, int(seconds * 10) + 5, 1, config)
    six_run = _sim(6, 100, 1, config)  # the demo's fleet: bytes of one agent's episode
    first = six_run.header.agents[0].agent_id
    episode = [p for p in six_run.packets if p.agent_id == first and p.seq < 100]
    sizes = {
        "msgpack_f32": sum(len(encode_batch([p])) for p in episode),
        "msgpack_f16": sum(len(encode_batch([p], float16=True)) for p in episode),
        "json": sum(len(json.dumps({"packets": [p.model_dump(mode="json")]})) for p in episode),
    }
    steps: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as d, server_mod.ServerProcess(Path(d)) as server:
        admin = server.admin_token
        six = loadtest.load_trial(
            server.url, run, agents=6, seconds=seconds, method=method, admin_token=admin
        )
        best = 0
        for n in [k for k in (6, 8, 12, 16, 24, 32, 48, 64, 96, 128, 192, 256) if k <= max_agents]:
            trial = (
                six
                if n == 6
                else loadtest.load_trial(
                    server.url, run, agents=n, seconds=3.0, method=method, admin_token=admin
                )
            )
            steps.append(
                {
                    "agents": n,
                    "hz_per_agent": round(trial.achieved_hz_per_agent, 2),
                    "p95_ms": round(trial.p95_ms, 2),
                    "sustained": trial.sustained(),
                }
            )
            if not trial.sustained():
                break
            best = n
    _emit(
        {
            "method": method,
            "latency_p50_ms": round(six.p50_ms, 3),
            "latency_p95_ms": round(six.p95_ms, 3),
            "latency_samples": len(six.latency_ms),
            "max_agents_10hz": best,
            "max_agents_tried": steps,
            "bytes_per_agent_episode": sizes["msgpack_f32"],
            "bytes_per_agent_episode_by_encoding": sizes,
            "note": "bodies only (HTTP headers not counted); one packet per request at 10 Hz; "
            "load generator and server share this machine's cores",
        },
        as_json,
    )


@bench_app.command("crash")
def crash(
    kills: Annotated[int, typer.Option(help="SIGKILLs at random moments")] = 20,
    agents: Annotated[int, typer.Option(help="fleet size")] = 10,
    steps: Annotated[int, typer.Option(help="time steps (agents x (steps+1) packets)")] = 1000,
    seed: Annotated[int, typer.Option(help="random seed of run and kill moments")] = 1,
    method: MethodOpt = FAST_METHOD,
    as_json: JsonOpt = False,
    config: ConfigOpt = None,
) -> None:
    """Stream a simulated run (10k packets by default) into `gpc serve`, SIGKILL it `kills`
    times, restart it; count acknowledged packets lost (must be 0) and the largest difference
    to an uninterrupted run (must be <= 1e-6 m).

    \b
    Example:
      gpc bench crash --kills 20 --json
    """
    run = _sim(agents, steps, seed, config)
    with tempfile.TemporaryDirectory() as d:
        res = http("loadtest").crash_trial(
            run, Path(d), kills=kills, seed=seed, batch=25, method=method
        )
    out = {"method": method, **res.to_json()}
    out["ok"] = res.lost_acked == 0 and res.missing_stamps == 0 and res.max_diff_m <= 1e-6
    _emit(out, as_json)
    if not out["ok"]:
        raise typer.Exit(1)


@bench_app.command("fuzz")
def fuzz(
    cases: Annotated[int, typer.Option(help="schemathesis cases")] = 5000,
    time_limit_s: Annotated[float, typer.Option(help="stop after this long")] = 1200.0,
    method: MethodOpt = FAST_METHOD,
    as_json: JsonOpt = False,
    config: ConfigOpt = None,
) -> None:
    """schemathesis against /openapi.json of a live server: positive and negative cases for
    every operation; fails on any 5xx.

    \b
    Example:
      gpc bench fuzz --cases 5000 --json
    """
    run = _sim(3, 40, 3, config)
    with tempfile.TemporaryDirectory() as d, http("server").ServerProcess(Path(d)) as server:
        res = http("loadtest").fuzz(
            server.url,
            run,
            cases=cases,
            time_limit_s=time_limit_s,
            method=method,
            admin_token=server.admin_token,
        )
    _emit(res.to_json(), as_json)
    if res.server_errors:
        raise typer.Exit(1)


@bench_app.command("restart")
def restart(
    methods: Annotated[
        str, typer.Option(help="comma-separated methods; each gets its own store")
    ] = "dead-reckoning",
    agents: Annotated[int, typer.Option(help="fleet size")] = 10,
    steps: Annotated[int, typer.Option(help="time steps (agents x (steps+1) packets)")] = 1000,
    seed: Annotated[int, typer.Option(help="random seed of the run")] = 1,
    dataset: Annotated[
        str | None,
        typer.Option(
            help="stream this registry dataset instead of a simulated run (e.g. mrclam:6,"
            "duration=120 or cora:tiers); --agents/--steps/--seed are then unused"
        ),
    ] = None,
    timeout_s: Annotated[float, typer.Option(help="limit of each ingest and restart")] = 900.0,
    rebase_cost: Annotated[
        bool,
        typer.Option(help="graph methods: also measure what the rebases cost (in process)"),
    ] = True,
    as_json: JsonOpt = False,
    config: ConfigOpt = None,
) -> None:
    """Restart time of a fleet with and without the estimator snapshot, in the same run: stream
    a simulated run (10k packets by default) into `gpc serve`, the last 250 events after the
    last snapshot (half an interval of `server.snapshot_every` 500), SIGKILL it, restart it
    from the snapshot, then again replaying the whole log (`server.snapshot_restore=false`);
    both must
    reach the estimates of the server that never stopped (max_diff_m <= 1e-9 where the method
    is snapshot-able and has no ICP). The iSAM2 graph methods snapshot their FleetGraph as its
    journal (the calls that built it, re-issued on restore); with ICP (`odom-range-icp`, `gpc`)
    any replay may differ by ~1e-8 m (open3d's threaded reductions), so they are held to the
    crash bench's 1e-6 m, as are methods whose state is not plain data (they report why and
    replay in both runs). Graph methods are slow to ingest: try them on a smaller run.

    The graph methods' snapshot is the FleetGraph's state at its last rebase (iSAM2 rebuilt
    fresh from the factors as plain data every `graph.rebase_every_factors`) plus the journal
    since. `rebase` (with `--rebase-cost`) says what that costs the live estimator: the run fed
    in this process to two estimators, with and without rebases, packet by packet, on the
    process CPU clock: the rebases, their mean and largest cost (the packets that rebased, less
    the same packets without), the whole feed's cost per packet both ways, and how far the
    final trajectories of the two lie apart (a rebase changes how iSAM2 was built).

    \b
    Examples:
      gpc bench restart --json
      gpc bench restart --methods odom-range-icp,gpc --agents 4 --steps 1250 --json
      gpc bench restart --methods odom-range --dataset mrclam:6,duration=120 --json
    """
    if dataset is not None:
        from gpc_server.datasets import load_dataset

        run = load_dataset(dataset, load(config))
    else:
        run = _sim(agents, steps, seed, config)
    results: list[dict[str, Any]] = []
    for method in [m.strip() for m in methods.split(",") if m.strip()]:
        with tempfile.TemporaryDirectory() as d:
            try:
                res = http("loadtest").restart_trial(
                    run, Path(d), method=method, timeout_s=timeout_s
                )
            except (TimeoutError, RuntimeError, GPCError) as exc:
                results.append({"method": method, "error": f"{type(exc).__name__}: {exc}"})
                continue
        out = res.to_json()
        if rebase_cost and method in _REBASING:
            out["rebase"] = _rebase_cost(run, method)
        results.append(out)
    ok = all(  # snapshot-able without ICP: bit-identical expected; else the crash bench's 1e-6 m
        "error" not in r
        and all(
            r[k] <= (1e-9 if r["not_snapshotable"] is None and not _uses_icp(r["method"]) else 1e-6)
            for k in ("max_diff_m_snapshot", "max_diff_m_full_replay")
        )
        for r in results
    )
    _emit({"packets": len(run.packets), "results": results, "ok": ok}, as_json)
    if not ok:
        raise typer.Exit(1)


_REBASING = frozenset({"odom-range", "odom-range-icp", "gpc"})


def _rebase_cost(run: Any, method: str) -> dict[str, Any]:
    """What the FleetGraph rebases cost the live estimator (see `gpc bench restart --help`)."""
    import time

    import numpy as np

    from gpc_server.config import GPCConfig
    from gpc_server.methods import make_estimator

    on_cfg = GPCConfig()
    every = on_cfg.graph.rebase_every_factors
    off_cfg = on_cfg.model_copy(
        update={"graph": on_cfg.graph.model_copy(update={"rebase_every_factors": None})}
    )
    on: Any = make_estimator(method, run.header.meta, on_cfg)
    off = make_estimator(method, run.header.meta, off_cfg)
    for spec in run.header.agents:
        on.add_agent(spec)
        off.add_agent(spec)
    total_on = total_off = 0.0
    spikes: list[float] = []
    base = None
    for p in run.packets:
        t0 = time.process_time()
        on.ingest(p)
        t1 = time.process_time()
        off.ingest(p)
        t2 = time.process_time()
        total_on, total_off = total_on + t1 - t0, total_off + t2 - t1
        now = on.graph.base_state()
        if now is not base:
            base = now
            spikes.append((t1 - t0) - (t2 - t1))
    want, got = off.trajectories(), on.trajectories()
    apart = max(
        (float(np.abs(got[a].xyt[:, :2] - want[a].xyt[:, :2]).max()) for a in want if a in got),
        default=0.0,
    )
    n = max(len(run.packets), 1)
    return {
        "rebase_every_factors": every,
        "rebases": len(spikes),
        "factors": on.graph.counts()["factors"],
        "rebase_ms_mean": round(1e3 * float(np.mean(spikes)), 2) if spikes else None,
        "rebase_ms_max": round(1e3 * max(spikes), 2) if spikes else None,
        "feed_ms_per_packet_rebasing": round(1e3 * total_on / n, 3),
        "feed_ms_per_packet_never": round(1e3 * total_off / n, 3),
        "overhead_ms_per_packet": round(1e3 * (total_on - total_off) / n, 3),
        "max_diff_m_rebasing_vs_never": apart,
    }
