"""Episodes and their scores: one simulated run through one method, then mean +- std over runs.

An episode is a `sim` run (world, sensor, seed) with the eval section's fleet size; every method
sees the same episodes. Per episode we keep RMSE (eq. 20), NEES (eq. 21) as the paper prints it
(divided by the 3 degrees of freedom) and undivided (ANEES, consistent = 3), the wall time of the
whole episode, and the communication per agent in bytes counted from the messages actually sent:
each packet the method consumes, serialised as the service stores it (`encode_packet`: msgpack
of `model_dump`, scans as raw float32), plus the peer-to-peer messages the method reports in
`stats()["peer_bytes"]`. A method that reads no scan is sent packets without their scan.

Episodes with unknown start frames (`Episode.known_start` "first": one anchored agent, the
others start in their own frames, `sim.known_start`) add the merging scores: `merged_frac`, the
fraction of the fleet's agents whose final estimate is in the world frame (a method that cannot
merge frames gets 1/6 on six agents); `rmse_m` and the NEES stay over the merged agents only (as
`metrics.evaluate` scores them); `rmse_all_m` is eq. (20) over every agent, an unmerged agent's
own-frame estimate read as its world pose, unaligned (what a client reading the estimate as the
world pose gets); `merge_time_s`, the mean over the agents that started in unknown frames and
were merged of the episode time (s since the first packet) at which the estimator first reported
the agent in the world frame (its `stats()["merge_state"]`, read once per stamp group, a pure
read for the graph methods; methods without that key cannot merge and get None), and
`merged_unknown_frac`, the fraction of those unknown-frame agents merged by the end; and the
front-end's own counters (`frontend_calibrations`: pairs searched,
`frontend_emitted`: relative poses it passed on), None for methods without that front-end.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.stats import f_oneway

from api.schemas import MeasurementPacket
from gpc_server.config import GPCConfig, SimConfig
from gpc_server.lidar_odometry import odometry_from_scans
from gpc_server.methods import METHODS, make_estimator
from gpc_server.methods.base import Estimator, EstimatorFactory, MethodResult
from gpc_server.metrics import (
    NEES_DOF,
    WORLD_FRAME,
    evaluate,
    truth_in_world_of,
    world_anchor_of,
)
from gpc_server.runlog import RunLog
from gpc_server.service.wire import encode_packet
from gpc_server.sim import simulate
from gpc_server.trajectory import Trajectory

_log = logging.getLogger(__name__)

NOT_REGISTERED = "not available (method not registered)"
# methods that read no scan: their agents send odometry and ranges only (but `odom-range` reads
# the scans of the agents whose odometry comes from them, `lidar_odometry.odometry_from_scans`)
SCAN_FREE = {"dead-reckoning", "odom-range", "uwb-cl", "cdc-cl", "vio-uwb-clsr"}
# the scan-free method whose odometry may still come from the scans
_SCAN_ODOMETRY_METHODS = {"odom-range"}
METRICS = (
    "rmse_m",
    "nees_paper",
    "anees",
    "inside_7815_frac",
    "time_s",
    "comm_mb_per_agent",
    "merged_frac",
    "merged_unknown_frac",
    "merge_time_s",
    "rmse_all_m",
    "frontend_calibrations",
    "frontend_emitted",
)

RunTransform = Callable[[RunLog], RunLog]


@dataclass(frozen=True)
class Episode:
    world: str
    sensor: str
    seed: int
    known_start: str = "all"  # sim.known_start: all, first (one anchored agent) or none

    @property
    def label(self) -> str:
        suffix = "" if self.known_start == "all" else f"/start-{self.known_start}"
        return f"{self.sensor}/{self.world}/seed{self.seed}{suffix}"


@dataclass
class EpisodeScore:
    method: str
    episode: Episode
    values: dict[str, float | None]
    estimates: dict[str, Trajectory] = field(default_factory=dict)
    truth: dict[str, Trajectory] = field(default_factory=dict)  # the episode's, per agent


@dataclass
class MethodSummary:
    """Mean and std of every metric of one method on one sensor (None: not available)."""

    method: str
    sensor: str
    n_episodes: int
    mean: dict[str, float | None]
    std: dict[str, float | None]
    status: str = "ok"
    per_episode: dict[str, list[float | None]] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "sensor": self.sensor,
            "status": self.status,
            "n_episodes": self.n_episodes,
            "mean": self.mean,
            "std": self.std,
            "per_episode": self.per_episode,
        }


def episodes(
    cfg: GPCConfig, runs: int, sensors: list[str], worlds: list[str], known_start: str = "all"
) -> list[Episode]:
    return [
        Episode(w, s, seed, known_start) for s in sensors for w in worlds for seed in range(runs)
    ]


def simulate_episode(ep: Episode, cfg: GPCConfig, *, agents: int, steps: int) -> RunLog:
    sim = cfg.sim.model_copy(
        update={
            "world": ep.world,
            "sensor": ep.sensor,
            "seed": ep.seed,
            "agents": agents,
            "steps": steps,
            "known_start": ep.known_start,
        }
    )
    return simulate(SimConfig.model_validate(sim.model_dump()))


def uplink_bytes_per_agent(run: RunLog, method: str, cfg: GPCConfig | None = None) -> float:
    """Mean over agents of the bytes of the packets the method is sent: without the scans for
    a scan-free method, unless the agent's odometry comes from them (`fusion.odometry_source`
    scan-icp on a lidar2d agent, kiss-icp on a lidar3d one; `cfg` None: the defaults)."""
    source = (cfg or GPCConfig()).fusion.odometry_source
    reads_scans = {
        a.agent_id: method not in SCAN_FREE
        or (method in _SCAN_ODOMETRY_METHODS and odometry_from_scans(source, a.sensor.kind))
        for a in run.header.agents
    }
    total = 0
    for p in run.packets:
        keep = reads_scans.get(p.agent_id, method not in SCAN_FREE)
        sent: MeasurementPacket = p if keep else p.model_copy(update={"scan": None})
        total += len(encode_packet(sent))
    return total / max(len(run.agents), 1)


def run_polling_merges(estimator: Estimator, run: RunLog) -> tuple[MethodResult, dict[str, float]]:
    """`run_estimator` that also records, per agent, the episode time (s since the first
    packet) at which `stats()["merge_state"]` first says "merged". It is read when a packet of
    a new stamp arrives (once per stamp group, so at the simulation's 10 Hz); an estimator
    without that key reports no merges."""
    for spec in run.header.agents:
        estimator.add_agent(spec)
    merged_at: dict[str, float] = {}
    t0: float | None = None
    last: float | None = None
    pollable = True

    def poll(stamp_s: float) -> None:
        nonlocal pollable
        states = estimator.stats().get("merge_state")
        if not isinstance(states, dict):
            pollable = False
            return
        for agent, state in states.items():
            if state == "merged" and agent not in merged_at:
                merged_at[agent] = stamp_s

    for packet in run.packets:
        if t0 is None:
            t0 = packet.stamp_s
        if pollable and last is not None and packet.stamp_s != last:
            poll(last - t0)
        last = packet.stamp_s
        estimator.ingest(packet)
    result = MethodResult(estimates=estimator.trajectories(), stats=estimator.stats())
    if pollable and last is not None and t0 is not None:
        poll(last - t0)  # after the final flush of `trajectories()`
    return result, merged_at


def score_episode(
    method: str, run: RunLog, ep: Episode, cfg: GPCConfig, factory: EstimatorFactory | None = None
) -> EpisodeScore:
    """Run one method (`factory` in place of the registry's, if given) on one episode; raises
    whatever the method raises."""
    t0 = time.perf_counter()
    est = (
        make_estimator(method, run.header.meta, cfg)
        if factory is None
        else factory(run.header.meta, cfg)
    )
    result, merged_at = run_polling_merges(est, run)
    wall_s = time.perf_counter() - t0
    anchor = world_anchor_of(result.stats)
    truth = truth_in_world_of(run.truth_trajectories(), anchor)
    m = evaluate(result.estimates, truth, alignment=cfg.eval.alignment)
    peer = result.stats.get("peer_bytes", {}) if isinstance(result.stats, dict) else {}
    peer_per_agent = sum(peer.values()) / max(len(run.agents), 1) if peer else 0.0
    anees = m.nees.nees_mean
    n_agents = max(len(run.agents), 1)
    merged = sum(1 for t in result.estimates.values() if t.frame == WORLD_FRAME)
    # every agent, an own-frame estimate read as its world pose, no alignment
    sq = np.concatenate(
        [np.zeros(0)]
        + [np.sum((p.est_xyt[:, :2] - p.gt_xyt[:, :2]) ** 2, axis=1) for p in m.matched.values()]
    )
    fe = result.stats.get("frontend") if isinstance(result.stats, dict) else None
    fe_emitted = (
        None if fe is None else float(fe.get("emitted", 0) + fe.get("emitted_unverified", 0))
    )
    unknown = [
        a.agent_id
        for a in run.header.agents
        if a.start_pose is None and (anchor is None or a.agent_id != anchor["agent"])
    ]
    unknown_merged = [
        a for a in unknown if a in result.estimates and result.estimates[a].frame == WORLD_FRAME
    ]
    times = [merged_at[a] for a in unknown_merged if a in merged_at]
    values: dict[str, float | None] = {
        "rmse_m": m.rmse.rmse_m,
        "nees_paper": None if anees is None else anees / NEES_DOF,
        "anees": anees,
        "inside_7815_frac": m.nees.inside_7815_frac,
        "time_s": wall_s,
        "comm_mb_per_agent": (uplink_bytes_per_agent(run, method, cfg) + peer_per_agent) / 1e6,
        "merged_frac": merged / n_agents,
        "merged_unknown_frac": len(unknown_merged) / len(unknown) if unknown else None,
        "merge_time_s": float(np.mean(times)) if times else None,
        "rmse_all_m": float(np.sqrt(sq.mean())) if sq.size else None,
        "frontend_calibrations": float(fe.get("calibrations", 0)) if fe is not None else None,
        "frontend_emitted": fe_emitted,
    }
    return EpisodeScore(method, ep, values, result.estimates, truth)


def summarise(method: str, sensor: str, scores: list[EpisodeScore]) -> MethodSummary:
    per = {k: [s.values[k] for s in scores] for k in METRICS}
    mean: dict[str, float | None] = {}
    std: dict[str, float | None] = {}
    for k, vals in per.items():
        arr = np.array([v for v in vals if v is not None], dtype=float)
        mean[k] = float(arr.mean()) if arr.size else None
        std[k] = float(arr.std(ddof=1)) if arr.size > 1 else (0.0 if arr.size else None)
    return MethodSummary(method, sensor, len(scores), mean, std, per_episode=per)


def run_methods(
    methods: list[str],
    eps: list[Episode],
    cfg: GPCConfig,
    *,
    agents: int,
    steps: int,
    transform: RunTransform | None = None,
    keep: Callable[[Episode], bool] | None = None,
    factories: dict[str, EstimatorFactory] | None = None,
) -> tuple[dict[tuple[str, str], MethodSummary], list[EpisodeScore]]:
    """Every method on every episode; unregistered or failing methods are marked, not raised.
    `factories` builds the named methods instead of the registry (the Fig. 3 sweep)."""
    factories = factories or {}
    scores: dict[tuple[str, str], list[EpisodeScore]] = {}
    status: dict[str, str] = {m: "ok" for m in methods if m in METHODS or m in factories}
    kept: list[EpisodeScore] = []
    for ep in eps:
        run = simulate_episode(ep, cfg, agents=agents, steps=steps)
        if transform is not None:
            run = transform(run)
        for method in status:
            if status[method] != "ok":
                continue
            try:
                s = score_episode(method, run, ep, cfg, factories.get(method))
            except Exception as exc:  # a method that fails is a table row, not a crash
                _log.warning("%s failed on %s: %s", method, ep.label, exc)
                status[method] = f"failed: {type(exc).__name__}: {exc}"[:200]
                continue
            scores.setdefault((method, ep.sensor), []).append(s)
            if keep is not None and keep(ep):
                kept.append(s)
            else:
                s.estimates, s.truth = {}, {}
    sensors = sorted({ep.sensor for ep in eps})
    out: dict[tuple[str, str], MethodSummary] = {}
    for method in methods:
        for sensor in sensors:
            if method not in status or status[method] != "ok":
                why = status.get(method, NOT_REGISTERED)
                out[(method, sensor)] = MethodSummary(method, sensor, 0, {}, {}, status=why)
            else:
                out[(method, sensor)] = summarise(method, sensor, scores.get((method, sensor), []))
    return out, kept


def anova_p(reference: MethodSummary, other: MethodSummary, metric: str = "rmse_m") -> float | None:
    """One-way ANOVA (scipy f_oneway) of the per-episode metric, reference vs other."""
    if reference.status != "ok" or other.status != "ok" or reference.method == other.method:
        return None
    a = [v for v in reference.per_episode.get(metric, []) if v is not None]
    b = [v for v in other.per_episode.get(metric, []) if v is not None]
    if len(a) < 2 or len(b) < 2 or (np.ptp(a + b) == 0):
        return None
    if sorted(a) == sorted(b):  # identical samples: f_oneway's F rounds to -1e-32, p to nan
        return 1.0
    return float(f_oneway(a, b).pvalue)
