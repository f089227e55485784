"""`gpc bench frontend`: GPC against Scan Context on simulated pairs of unseen seeds, GPC on the
real relations of a CARMEN log, and the front-end's speed. Returns a `FrontendBench`.

- Simulated: one lidar2d run per world from `BENCH_SEEDS` (never trained on), labelled pairs
  (`training_data.sample_pairs`: overlapping = at most 3 m apart in line of sight, negatives at
  least 8 m apart). Place recognition: GPC's descriptor cosine against the checkpoint's
  `place_threshold`; Scan Context's 1 - distance against its best-F1 threshold on
  `VALIDATION_SEEDS` pairs (both thresholds are fixed before the benchmark's pairs are seen).
  Poses on the overlapping pairs, before ICP; then ICP seeded with each (`evaluation.py`).
  Scan Context gives yaw only: its pose is (0, 0, yaw).
- Radio (under `radio`): GPC's receiver displacement in the beacon frame against the truth.
- Real (under `real`): a seeded sample of the log's relations (scan at t1, scan at t2, true
  T_1_2); GPC + ICP; success = within `ICP_OK_M` and `ICP_OK_DEG` of the relation. Under
  `real_adapted` the same for the weights fine-tuned on the log's odometry (`gpc train
  --adapt`); `held_out` in both: only relations whose scans the fine-tune never saw.
- Speed (under `speed`, `speed_threads` torch threads): batched encoding, one pair search, all 15
  pairs of 6 agents; the same for radio.

`bench_fleet` (`gpc bench fleet`) is the online side: whole simulated runs replayed through
methods (default `gpc` beside `odom-range` and `odom-range-icp`, same runs, same process), per
seed: RMSE (eq. 20, over the agents in the world frame); `rmse_aligned_m`, the same after one
SE(2) Umeyama fit of those agents to the truth (evo's `--align`; a fleet whose world is its first
agent's start is scored in that agent's true start frame, so the anchor's early heading drift,
which no data of such a fleet can see, turns the whole fleet: this says how right the fleet's
shape is; `merge_error_aligned_m` is each agent's part of it, beside `merge_error_m` and
`false_merges`, which are read without that fit; `false_merges_aligned` reads it); agents
merged into the world frame, the worst agent's RMSE, ms per packet of the ingest loop (graph
update included, estimator setup and model loading excluded) and, for `gpc`, the front-end's
share. `reachable` is what the data can
merge by this test (`range_linked`): the agents whose frames join the known-start agents' through
agent pairs that saw the same place from near enough (`scan_linked_pairs`: keyframes, one per 2 s,
within `OVERLAP_M` of each other in truth, in line of sight) or through UWB ranges that fix the
transform between two frames (`range_alignment_observable`: the graph's own range-alignment test,
conditioning and mirror / rival minima, on the truth's positions). `reachable_scan` counts the
first kind of link only; `reachable_ranged` counts every pair with at least
`graph.range_merge_min_count` ranges as a link (`ranged_pairs`; the figure before 2026-12-13,
too generous: 12 ranges along nearly straight paths leave the frames free). It is meant as an
upper bound of "merged". It is not one: on held-out seeds 4004 (mixed and outdoor, session 7)
more agents merged than it counts (3 and 1, 4 and 3), all within 0.38 m of the truth. The
range test on the truth's thinned ranges refuses some frames that the live graph aligns
correctly (docs/frontend.md). The range ring search can also join ranged agents whose scans
overlap beyond `OVERLAP_M`. It also overcounts: the truth's positions are more than the live
graph has (dead reckoning). Until session 21 so did its range window per frame pair, against the
graph's one `merge_buffer_size` buffer for all frame pairs (`graph.range_buffer_per_frame_pair`,
now per pair too). Held-out radio mixed 10001's a4 and lidar mixed 10003's a1 (session 9) pass
the bench's test, and the live fits are refused, rightly (docs/frontend.md).
"""

from __future__ import annotations

import itertools
import logging
import math
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from api.errors import DatasetError
from api.schemas import Lidar2DParams, Lidar3DParams
from frontend_model import scan_context as sc
from frontend_model.calibrator import Calibrator, observe
from frontend_model.model import GPCModel
from gpc_server import se2
from gpc_server.config import GPCConfig
from gpc_server.frontend.evaluation import (
    best_f1_threshold,
    precision_recall,
    score_poses,
)
from gpc_server.frontend.icp import icp_refine
from gpc_server.frontend.training_data import (
    BENCH_SEEDS,
    VALIDATION_SEEDS,
    WORLDS,
    LabelledPairs,
    sample_pairs,
    simulate_keyframes,
)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BenchSettings:
    pairs_per_world: int = 40  # overlapping pairs; as many negatives
    real: str | None = "carmen:intel"
    real_pairs: int = 300  # seeded sample of the relations (all: 0)
    lidar3d_pairs: int = 12
    speed_threads: int = 2
    seed: int = 0


@dataclass
class FrontendBench:
    gpc: dict[str, Any] = field(default_factory=dict)
    scancontext: dict[str, Any] = field(default_factory=dict)
    radio: dict[str, Any] = field(default_factory=dict)
    lidar3d: dict[str, Any] = field(default_factory=dict)
    real: dict[str, Any] = field(default_factory=dict)
    real_adapted: dict[str, Any] = field(default_factory=dict)
    speed: dict[str, Any] = field(default_factory=dict)
    settings: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items()}


def _sim_pairs(seeds: range, sensor: str, count: int, rng: np.random.Generator) -> list:
    return [
        sample_pairs(
            simulate_keyframes(world, sensor, seeds.start + k),
            rng,
            positives=count,
            negatives=count,
        )
        for k, world in enumerate(WORLDS)
    ]


def _gpc_scores(cal: Calibrator, pairs: list[LabelledPairs]) -> tuple[np.ndarray, np.ndarray]:
    bins = cal.config.polar_bins
    scores, labels = [], []
    for p in pairs:
        da = cal.descriptors([observe(s, p.sensor, bins=bins) for s in p.scans_a])
        db = cal.descriptors([observe(s, p.sensor, bins=bins) for s in p.scans_b])
        scores.append((da * db).sum(-1))
        labels.append(p.overlap)
    return np.concatenate(scores), np.concatenate(labels)


def _gpc_poses(cal: Calibrator, pairs: list[LabelledPairs]) -> dict[str, Any]:
    T_hat, T_icp, T_true = [], [], []
    for p in pairs:
        for i in np.flatnonzero(p.overlap):
            rel = cal.calibrate(p.scans_a[i], p.scans_b[i], p.sensor)
            T_hat.append(rel.T_a_b)
            T_true.append(p.T_a_b[i])
            T_icp.append(_icp(p.scans_a[i], p.scans_b[i], p.sensor, rel.T_a_b))
    return score_poses(np.array(T_hat), np.array(T_true), T_icp).to_json()


def _icp(
    scan_a: np.ndarray, scan_b: np.ndarray, sensor: Any, T_init: np.ndarray
) -> np.ndarray | None:
    a, b = sc.points_of(scan_a, sensor), sc.points_of(scan_b, sensor)
    refined = icp_refine(a, b, T_init)
    return None if refined is None else refined[0]


def _sc_config(sensor: Lidar2DParams | Lidar3DParams) -> sc.ScanContextConfig:
    return sc.ScanContextConfig(max_range_m=min(sensor.range_max_m, 30.0))


def _sc_scores(pairs: list[LabelledPairs]) -> tuple[np.ndarray, np.ndarray, list, list]:
    scores, labels, T_hat, T_true = [], [], [], []
    for p in pairs:
        assert isinstance(p.sensor, Lidar2DParams | Lidar3DParams)
        cfg = _sc_config(p.sensor)
        for i in range(len(p.overlap)):
            da = sc.describe_scan(p.scans_a[i], p.sensor, cfg)
            db = sc.describe_scan(p.scans_b[i], p.sensor, cfg)
            T, d = sc.relative_pose(da, db)
            scores.append(1.0 - d)
            labels.append(p.overlap[i])
            if p.overlap[i]:
                T_hat.append((p, i, T))
                T_true.append(p.T_a_b[i])
    return np.array(scores), np.array(labels), T_hat, T_true


def bench_sim(cal: Calibrator, settings: BenchSettings) -> tuple[dict, dict]:
    """(gpc, scancontext) sections on simulated lidar2d pairs of unseen seeds."""
    rng = np.random.default_rng(settings.seed)
    pairs = _sim_pairs(BENCH_SEEDS, "lidar2d", settings.pairs_per_world, rng)
    scores, labels = _gpc_scores(cal, pairs)
    precision, recall = precision_recall(scores, labels, cal.config.place_threshold)
    gpc: dict[str, Any] = {"precision": precision, "recall": recall}
    gpc["place_threshold"] = cal.config.place_threshold
    gpc |= _gpc_poses(cal, pairs)

    val = _sim_pairs(VALIDATION_SEEDS, "lidar2d", max(1, settings.pairs_per_world // 2), rng)
    threshold = best_f1_threshold(*_sc_scores(val)[:2])
    s_scores, s_labels, s_hat, s_true = _sc_scores(pairs)
    precision, recall = precision_recall(s_scores, s_labels, threshold)
    T_icp = [_icp(p.scans_a[i], p.scans_b[i], p.sensor, T) for p, i, T in s_hat]
    scan_ctx: dict[str, Any] = {"precision": precision, "recall": recall}
    scan_ctx["place_threshold"] = threshold
    scan_ctx |= score_poses(np.array([T for _, _, T in s_hat]), np.array(s_true), T_icp).to_json()
    return gpc, scan_ctx


def bench_radio(cal: Calibrator, settings: BenchSettings) -> dict[str, Any]:
    """GPC's radio displacement (beacon frame) on overlapping radio pairs of unseen seeds."""
    rng = np.random.default_rng(settings.seed + 1)
    pairs = _sim_pairs(BENCH_SEEDS, "radio", max(1, settings.pairs_per_world // 2), rng)
    errors, sigmas = [], []
    for p in pairs:
        for i in np.flatnonzero(p.overlap):
            rel = cal.calibrate(p.scans_a[i], p.scans_b[i], p.sensor)
            truth = p.xy_b_m[i] - p.xy_a_m[i]
            errors.append(float(np.linalg.norm(rel.T_a_b[:2] - truth)))
            sigmas.append(float(np.sqrt(np.trace(rel.cov_xyt[:2, :2]) / 2)))
    scores, labels = _gpc_scores(cal, pairs)
    precision, recall = precision_recall(scores, labels, cal.config.place_threshold)
    return {
        "trans_err_median_m": float(np.median(errors)) if errors else math.nan,
        "sigma_xy_median_m": float(np.median(sigmas)) if sigmas else math.nan,
        "precision": precision,
        "recall": recall,
        "pairs": len(errors),
    }


def bench_lidar3d(cal: Calibrator, settings: BenchSettings) -> dict[str, Any]:
    """GPC on a few overlapping lidar3d pairs of one unseen indoor run: the horizontal slice read
    by the lidar2d encoder (`observe_planar`, what method `gpc` uses), and under `rows` the
    16-row range image through the lidar3d encoder."""
    rng = np.random.default_rng(settings.seed + 2)
    kf = simulate_keyframes("indoor", "lidar3d", BENCH_SEEDS.start, agents=6, steps=300)
    pairs = [sample_pairs(kf, rng, positives=settings.lidar3d_pairs)]
    planar = Calibrator(model=cal.model, seed=settings.seed, lidar3d_planar=True)
    return {**_gpc_poses(planar, pairs), "input": "planar", "rows": _gpc_poses(cal, pairs)}


def real_log_name(name: str, cfg: GPCConfig) -> str:
    """The CARMEN log that `--real` names (`carmen:NAME`, or NAME), checked: its folder and its
    relations must be in the data directory (`DatasetError` says what is missing)."""
    from gpc_server.datasets.carmen import log_dir

    prefix, colon, log_name = name.partition(":")
    if not colon:
        prefix, log_name = "carmen", name
    if prefix != "carmen" or not log_name:
        raise DatasetError(
            f"--real {name!r}: the real pairs come from a CARMEN log with Kummerle relations, "
            "carmen:NAME (e.g. carmen:intel), or none"
        )
    folder = log_dir(log_name, cfg)
    relations, text, bag = (
        folder / f"{log_name}{ext}" for ext in (".relations", ".scans_odom.txt.gz", ".sort.bag")
    )
    if not relations.is_file():
        raise DatasetError(f"{relations} not found: the benchmark needs the relations of {name}")
    if not (text.is_file() or bag.is_file()):
        raise DatasetError(
            f"{folder} holds neither {text.name} nor {bag.name}: the scans of {name}"
        )
    return log_name


def bench_real(
    cal: Calibrator, name: str, cfg: GPCConfig, settings: BenchSettings, after_index: int = 0
) -> dict:
    """GPC + ICP on the relations of a CARMEN log (`carmen:NAME`): a seeded sample of all of
    them, and under `held_out` one of those whose two scans both come at or after scan
    `after_index` (the scans a fine-tune on the log never saw, `gpc train --adapt`)."""
    from gpc_server.datasets.carmen import load_carmen_log, load_carmen_relations

    log_name = real_log_name(name, cfg)
    data = load_carmen_log(log_name, cfg)
    rel = load_carmen_relations(log_name, cfg, data)

    def sample(candidates: np.ndarray) -> np.ndarray:
        order = candidates[np.random.default_rng(settings.seed).permutation(len(candidates))]
        return order[: settings.real_pairs] if settings.real_pairs else order

    everything = sample(np.arange(len(rel.index_a)))
    held = np.flatnonzero(np.minimum(rel.index_a, rel.index_b) >= after_index)
    return {
        "log": name,
        "relations": len(rel.index_a),
        **_real_scores(cal, data, rel, everything),
        "held_out": {
            "after_index": after_index,
            "relations": len(held),
            **_real_scores(cal, data, rel, sample(held)),
        },
    }


def _real_scores(cal: Calibrator, data: Any, rel: Any, order: np.ndarray) -> dict[str, Any]:
    T_hat, T_icp, T_true = [], [], []
    for k in order:
        a, b = data.ranges_m[rel.index_a[k]], data.ranges_m[rel.index_b[k]]
        est = cal.calibrate(a, b, data.sensor).T_a_b
        T_hat.append(est)
        T_icp.append(_icp(a, b, data.sensor, est))
        T_true.append(rel.T_a_b[k])
    before = score_poses(np.array(T_hat).reshape(-1, 3), np.array(T_true).reshape(-1, 3))
    icp_ok = [t if t is not None else np.full(3, np.nan) for t in T_icp]
    after = score_poses(np.array(icp_ok).reshape(-1, 3), np.array(T_true).reshape(-1, 3), T_icp)
    dist = np.linalg.norm(rel.T_a_b[order, :2], axis=1)
    return {
        "pairs": len(order),
        "success_frac": after.icp_success_frac,
        "trans_err_median_m": _nanmedian_err(icp_ok, T_true, "trans"),
        "yaw_err_median_deg": _nanmedian_err(icp_ok, T_true, "yaw"),
        "before_icp_trans_err_median_m": before.trans_err_median_m,
        "before_icp_yaw_err_median_deg": before.yaw_err_median_deg,
        "relation_dist_median_m": float(np.median(dist)) if len(dist) else None,
    }


def _nanmedian_err(est: list[np.ndarray], truth: list[np.ndarray], kind: str) -> float | None:
    from gpc_server.frontend.evaluation import pose_errors

    trans, yaw = pose_errors(np.array(est), np.array(truth))
    vals = trans if kind == "trans" else yaw
    vals = vals[np.isfinite(vals)]
    return float(np.median(vals)) if len(vals) else None


def bench_speed(cal: Calibrator, settings: BenchSettings) -> dict[str, Any]:
    """Encoder throughput (batched), one pair search, all 15 pairs of 6 agents; lidar2d, radio."""
    old = torch.get_num_threads()
    torch.set_num_threads(settings.speed_threads)
    try:
        rng = np.random.default_rng(settings.seed)
        out: dict[str, Any] = {"threads": settings.speed_threads}
        for sensor in ("lidar2d", "radio"):
            kf = simulate_keyframes("indoor", sensor, BENCH_SEEDS.start + 7, agents=6, steps=100)
            obs = [observe(s, kf.sensor, bins=cal.config.polar_bins) for s in kf.scans[:256]]
            cal.encode_batch(obs[:8])  # warm-up
            t = time.perf_counter()
            cal.encode_batch(obs)
            rate = len(obs) / (time.perf_counter() - t)
            six = kf.scans[-6:]
            t = time.perf_counter()
            for i in range(6):
                for j in range(i + 1, 6):
                    cal.calibrate(six[i], six[j], kf.sensor)
            all6 = (time.perf_counter() - t) * 1000
            idx = rng.integers(0, len(kf.scans), (10, 2))
            t = time.perf_counter()
            for i, j in idx:
                cal.calibrate(kf.scans[i], kf.scans[j], kf.sensor)
            pair = (time.perf_counter() - t) * 1000 / len(idx)
            prefix = "" if sensor == "lidar2d" else "radio_"
            out |= {
                f"{prefix}encode_scans_per_s": rate,
                f"{prefix}pair_ms": pair,
                f"{prefix}all_pairs_6_ms": all6,
            }
        return out
    finally:
        torch.set_num_threads(old)


def bench_frontend(
    model: GPCModel,
    cfg: GPCConfig,
    settings: BenchSettings = BenchSettings(),
    adapted: tuple[GPCModel, dict[str, Any]] | None = None,
) -> FrontendBench:
    """The whole benchmark (see the module docstring). `adapted`: weights fine-tuned on a real
    log and their checkpoint's provenance (`load_adapted_model`), scored on the real relations
    beside `model` (under `real_adapted`); both `held_out` parts hold the relations after the
    last scan the fine-tune used, when it used this log (else all of them)."""
    cal = Calibrator(model=model, seed=settings.seed)
    result = FrontendBench(settings=dict(settings.__dict__))
    # the real log, checked before the simulated pairs, not after them; named as a fine-tune
    # names the log it used (`trainer.py`: carmen:NAME)
    real = f"carmen:{real_log_name(settings.real, cfg)}" if settings.real else None
    started = time.perf_counter()
    result.gpc, result.scancontext = bench_sim(cal, settings)
    log.info("simulated pairs done in %.0f s", time.perf_counter() - started)
    result.radio = bench_radio(cal, settings)
    if settings.lidar3d_pairs:
        result.lidar3d = bench_lidar3d(cal, settings)
    if settings.real:
        after = 0
        if adapted is not None and adapted[1].get("adapted_on") in (settings.real, real):
            after = int(adapted[1]["until_index"])
        result.real = bench_real(cal, settings.real, cfg, settings, after_index=after)
        if adapted is not None:
            cal_adapted = Calibrator(model=adapted[0], seed=settings.seed)
            result.real_adapted = {
                "adapted_on": adapted[1].get("adapted_on"),
                **bench_real(cal_adapted, settings.real, cfg, settings, after_index=after),
            }
        log.info("real pairs done in %.0f s", time.perf_counter() - started)
    result.speed = bench_speed(cal, settings)
    return result


OVERLAP_M = 5.2  # the pair search's reach (`GPCFrontEnd._reach_m`): no match is found farther


def scan_linked_pairs(
    truth: dict[str, Any],
    *,
    overlap_m: float = OVERLAP_M,
    every_s: float = 2.0,
    walls_xy_m: Any = None,
) -> set[frozenset[str]]:
    """Agent pairs whose keyframes (one per `every_s` of each truth trajectory) came within
    `overlap_m` of each other at any two times and (given the world's walls) saw each other."""
    from gpc_server.sim.sensors import walls_crossed
    from gpc_server.sim.worlds import World

    walls = np.asarray(walls_xy_m if walls_xy_m is not None else np.zeros((0, 4)), float)
    world = World("truth", walls.reshape(-1, 4), (0.0, 0.0, 0.0, 0.0), np.zeros((0, 4)))
    pts = {}
    for agent, traj in truth.items():
        stamps = np.asarray(traj.stamps_s)
        keep = np.searchsorted(stamps, np.arange(stamps[0], stamps[-1] + 1e-9, every_s))
        pts[agent] = np.asarray(traj.xyt)[np.clip(keep, 0, len(stamps) - 1), :2]
    linked = set()
    names = sorted(truth)
    for k, a in enumerate(names):
        for b in names[k + 1 :]:
            gap = np.linalg.norm(pts[a][:, None] - pts[b][None], axis=2)
            i, j = np.nonzero(gap <= overlap_m)
            if len(i) and len(walls):
                i = i[walls_crossed(world, pts[a][i], pts[b][j]) == 0]
            if len(i):
                linked.add(frozenset((a, b)))
    return linked


def reachable_agents(
    truth: dict[str, Any],
    known: list[str],
    *,
    overlap_m: float = OVERLAP_M,
    every_s: float = 2.0,
    walls_xy_m: Any = None,
    ranged_pairs: set[frozenset[str]] | None = None,
) -> list[str]:
    """The agents joined to an agent of `known` by a chain of agent pairs that saw the same place
    from near enough (`scan_linked_pairs`) or, given `ranged_pairs`, are in it (a count of
    ranges: too generous, see `range_linked`). An agent outside it never saw what another saw
    from near enough: a limit of the run, not of the method."""
    links = scan_linked_pairs(truth, overlap_m=overlap_m, every_s=every_s, walls_xy_m=walls_xy_m)
    links |= ranged_pairs or set()
    reached, frontier = set(known) & set(truth), list(set(known) & set(truth))
    while frontier:
        a = frontier.pop()
        for b in truth:
            if b not in reached and frozenset((a, b)) in links:
                reached.add(b)
                frontier.append(b)
    return sorted(reached)


def ranged_pairs(packets: Any, min_interval_s: float, min_count: int) -> set[frozenset[str]]:
    """Agent pairs with at least `min_count` ranges at least `min_interval_s` apart (the graph's
    thinning), the least a range alignment of two frames is tried on
    (`graph.range_merge_min_count`). A count, not proof that the ranges fix the frames: see
    `thinned_ranges` and `range_linked`."""
    count = Counter(r.pair for r in thinned_ranges(packets, min_interval_s))
    return {k for k, n in count.items() if n >= min_count}


@dataclass(frozen=True)
class ThinnedRange:
    """One UWB range a merge fits (`graph.range_merge_interval_s` apart per agent pair)."""

    stamp_s: float
    agent_a: str
    agent_b: str
    range_m: float
    sigma_m: float

    @property
    def pair(self) -> frozenset[str]:
        return frozenset((self.agent_a, self.agent_b))


def thinned_ranges(
    packets: Any,
    min_interval_s: float,
    sigma_of: dict[str, float] | None = None,
    *,
    two_way: bool = False,
) -> list[ThinnedRange]:
    """The ranges of a run as a merge fits them: per unordered pair, `min_interval_s` apart;
    sigma: the packet's, else the sending agent's `sigma_of` (as `GraphEstimator` does), else 1.
    `two_way` (`fusion.two_way_ranges = "combine"`): first a stamp's two ranges of a pair are
    made one, as the graph methods make them (`combine_two_way_ranges`)."""
    from gpc_server.methods.graph_method import combine_two_way_ranges

    sigma_of = sigma_of or {}
    out: list[ThinnedRange] = []
    last: dict[frozenset[str], float] = {}
    for stamp_s, group in itertools.groupby(packets, key=lambda p: p.stamp_s):
        stamp = [
            (p.agent_id, r.to_agent, r.range_m, r.sigma_m or sigma_of.get(p.agent_id, 1.0))
            for p in group
            for r in p.ranges
        ]
        for one in combine_two_way_ranges(stamp) if two_way else stamp:
            if one is None:
                continue
            key = frozenset(one[:2])
            if stamp_s - last.get(key, -math.inf) >= min_interval_s:
                last[key] = stamp_s
                out.append(ThinnedRange(stamp_s, *one))
    return out


def _truth_xy(traj: Any, stamp_s: float) -> np.ndarray:
    stamps = np.asarray(traj.stamps_s)
    i = int(np.clip(np.searchsorted(stamps, stamp_s), 0, len(stamps) - 1))
    return np.asarray(traj.xyt)[i, :2]


def range_alignment_observable(
    truth: dict[str, Any],
    frame_agents: tuple[frozenset[str], frozenset[str]],
    frame_origins: tuple[np.ndarray, np.ndarray],
    ranges: list[ThinnedRange],
    graph_cfg: Any,
) -> bool:
    """Whether ranges between two groups of agents fix the transform between their frames, by the
    graph's own test (`FleetGraph._try_range_merge`) on the truth's positions instead of dead
    reckoning: the range-only alignment, eq. (3), from the same multi-start fit
    (`gating.align_frames_from_ranges`), on the windows the graph sees (the first
    `range_merge_min_count` ranges, then every 4 more, at most `merge_buffer_size` of the most
    recent; without drift, only the full buffers need checking, half a buffer apart); observable
    when, in one window, the translation sigma where B's agents ranged (B: the frame the graph
    would move, `range_linked` passes the world as A) and the heading sigma
    from the fit's Fisher information (its conditioning) are within `range_merge_max_sigma_m` /
    `_rad`, the whitened RMS within `range_merge_max_rms`, and no second local minimum (a mirror
    or rival solution) lies within the chi-square gap (`runner_up_gap`). Each group's frame is
    the truth pose `frame_origins[i]` (x, y, theta), as in the graph.
    Without drift this is the most the ranges can give: a pair it refuses, the graph refuses too.
    """
    from graph import gating

    group_a, group_b = frame_agents
    between = [
        r
        for r in ranges
        if (r.agent_a in group_a and r.agent_b in group_b)
        or (r.agent_a in group_b and r.agent_b in group_a)
    ]
    n_min, n_max = graph_cfg.range_merge_min_count, graph_cfg.merge_buffer_size
    if len(between) < n_min:
        return False
    p_a, p_b = np.zeros((len(between), 2)), np.zeros((len(between), 2))
    for k, r in enumerate(between):
        in_a, in_b = (r.agent_a, r.agent_b) if r.agent_a in group_a else (r.agent_b, r.agent_a)
        p_a[k], p_b[k] = _truth_xy(truth[in_a], r.stamp_s), _truth_xy(truth[in_b], r.stamp_s)
    for k, origin in ((0, frame_origins[0]), (1, frame_origins[1])):
        c, s = math.cos(origin[2]), math.sin(origin[2])
        pts = p_a if k == 0 else p_b
        pts[:] = (pts - origin[:2]) @ np.array([[c, -s], [s, c]])  # world -> frame: R^T (p - t)
    d = np.array([r.range_m for r in between])
    sig = np.array([r.sigma_m for r in between])
    threshold = gating.chi2_threshold(graph_cfg.gate_probability, 3)
    # The graph fits at n_min ranges, then at every 4 more, and on every new range once the
    # pair's buffer is full (`FleetGraph._try_range_merge`). Below a full buffer the newest
    # 1-3 ranges wait for the next fit, so the last window ends at a multiple of 4 past n_min.
    # Until 2026-12-14 it ended at the run's last range, a window the graph never fits
    # (held-out radio indoor 8001: a1, a3 and a4 counted reachable on 15 ranges; the graph
    # fits 12). With the truth's positions (no drift) a window holds the information of every
    # window inside it: the last prefix, or the full buffers half a buffer apart, are enough.
    n = len(between)
    if n >= n_max:
        ends = list(range(n_max, n + 1, max(1, n_max // 2)))
        if ends[-1] != n:
            ends.append(n)
    else:
        ends = [n_min + 4 * ((min(n, n_max) - n_min) // 4)]
    for end in ends:
        w = slice(max(0, end - n_max), end)
        fit = gating.align_frames_from_ranges(p_a[w], p_b[w], d[w], sig[w])
        sigmas = np.sqrt(np.abs(np.diag(fit.cov_xyt)))
        if (
            fit.rms_whitened <= graph_cfg.range_merge_max_rms
            and gating.point_sigma_m(fit.cov_xyt, p_b[w].mean(axis=0))
            <= graph_cfg.range_merge_max_sigma_m
            and sigmas[2] <= graph_cfg.range_merge_max_sigma_rad
            and fit.runner_up_gap >= threshold
        ):
            return True
    return False


def range_linked(
    truth: dict[str, Any],
    known: list[str],
    ranges: list[ThinnedRange],
    graph_cfg: Any,
    scan_linked: set[frozenset[str]],
) -> list[str]:
    """The agents whose frames join the known agents' by scan links (`scan_linked` pairs) and by
    range alignments the ranges determine (`range_alignment_observable`), frames grown as the
    graph grows them: any two groups (each in one frame: the known agents in the world, every
    other group in its first agent's start pose) are joined when a scan link or an observable
    alignment of all the ranges between them joins them, until nothing changes."""
    groups = [frozenset(a for a in known if a in truth)] + [
        frozenset((a,)) for a in truth if a not in known
    ]
    groups = [g for g in groups if g]
    world = set(known)
    origin = {g: np.zeros(3) if g & world else np.asarray(truth[min(g)].xyt)[0] for g in groups}
    changed = True
    while changed:
        changed = False
        for i, ga in enumerate(groups):
            for gb in groups[i + 1 :]:
                linked = any(frozenset((a, b)) in scan_linked for a in ga for b in gb)
                # B is the frame the graph moves: never the world; between two unknown frames,
                # either (a range's order picks it)
                directions = (
                    [(ga, gb)] if ga & world else [(gb, ga)] if gb & world else [(ga, gb), (gb, ga)]
                )
                linked = linked or any(
                    range_alignment_observable(
                        truth, d, (origin[d[0]], origin[d[1]]), ranges, graph_cfg
                    )
                    for d in directions
                )
                if linked:
                    joined = ga | gb
                    origin[joined] = origin[ga]
                    groups = [g for g in groups if g not in (ga, gb)] + [joined]
                    if gb & world:
                        origin[joined] = origin[gb]
                    changed = True
                    break
            if changed:
                break
    reached = [g for g in groups if g & world]
    return sorted(reached[0]) if reached else []


FALSE_MERGE_M = 2.0  # a merged agent this far off (after its frame's alignment) was merged falsely


def false_merges_of(
    merge_error_m: dict[str, float], merge_error_aligned_m: dict[str, float]
) -> tuple[list[str], list[str]]:
    """(false_merges, false_merges_aligned): the agents more than `FALSE_MERGE_M` off, read as
    `merge_error_m` does (the world-frame agents without the fleet's alignment), and read with
    each world-frame agent's part of the fleet's one alignment instead (the agents in shared
    unknown frames as before). In a fleet whose world is its first agent's start the anchor's
    heading, which no data of the fleet can see, turns every world agent: radio indoor 17002's
    a4 is 2.08 m off in the world frame and 0.086 m after the alignment (docs/frontend.md,
    session 28). The first list is the one the README's tables count."""
    world = [a for a, e in merge_error_m.items() if e > FALSE_MERGE_M]
    aligned = [
        a for a, e in merge_error_m.items() if merge_error_aligned_m.get(a, e) > FALSE_MERGE_M
    ]
    return sorted(world), sorted(aligned)


def merge_errors(trajectories: dict[str, Any], truth: dict[str, Any]) -> dict[str, float]:
    """Per merged agent, how far off its frame put it: in the world frame its RMSE against the
    truth (eq. 20); in a shared unknown frame (two or more agents merged with each other, not
    yet with the world) its RMS residual after the rigid alignment of the whole frame's
    positions to the truth. Agents alone in their own frame are left out (nothing merged)."""
    from gpc_server.metrics import align_xy, match_poses

    matched = match_poses(trajectories, truth)
    frames: dict[str, list[Any]] = {}
    for m in matched.values():
        frames.setdefault(m.frame, []).append(m)
    out: dict[str, float] = {}
    for members in frames.values():
        if members[0].in_world:
            for m in members:
                out[m.agent_id] = float(
                    np.sqrt(np.mean(np.sum((m.est_xyt[:, :2] - m.gt_xyt[:, :2]) ** 2, axis=1)))
                )
            continue
        if len(members) < 2:
            continue
        P = np.concatenate([m.est_xyt[:, :2] for m in members])
        Q = np.concatenate([m.gt_xyt[:, :2] for m in members])
        T = align_xy(P, Q)  # the frame's rigid alignment to the truth (evo's Umeyama)
        if T is None:  # every position the same: no rotation to fit, only the offset
            T = np.array([*(Q.mean(axis=0) - P.mean(axis=0)), 0.0])
        start = 0
        for m in members:
            n = len(m.est_xyt)
            res = se2.compose(T, m.est_xyt)[:, :2] - Q[start : start + n]
            out[m.agent_id] = float(np.sqrt(np.mean(np.sum(res**2, axis=1))))
            start += n
    return out


def latest_nees(latest: dict[str, Any], truth: dict[str, Any]) -> dict[str, float]:
    """Eq. (21)'s summand (chi2(3) when consistent, `metrics.nees_xyt`) of every world-frame
    agent's latest estimate against the truth at its stamp: a merge that lands far off with a
    covariance that says so reads small, an overconfident one large."""
    from gpc_server.metrics import nees_xyt
    from graph.types import WORLD_FRAME

    out = {}
    for agent, e in latest.items():
        if e.frame != WORLD_FRAME or agent not in truth:
            continue
        t = truth[agent]
        gt = t.xyt[t.nearest_index(e.stamp_s)]
        out[agent] = float(nees_xyt(e.xyt[None], gt[None], np.asarray(e.cov_xyt)[None])[0])
    return out


def _reachable(
    run: Any, truth: dict[str, Any], known: list[str], cfg: GPCConfig
) -> tuple[int, int, int]:
    """`bench_fleet`'s reachable counts from the agents in the world at the start, `known`:
    by ranges and scans (`range_linked`), by scans alone, by scans and ranged pairs."""
    walls = run.header.meta.map_walls_xy_m
    scan_links = scan_linked_pairs(truth, walls_xy_m=walls)
    reachable_scan = len(reachable_agents(truth, known, walls_xy_m=walls))
    ranged = ranged_pairs(
        run.packets, cfg.graph.range_merge_interval_s, cfg.graph.range_merge_min_count
    )
    reachable_ranged = len(reachable_agents(truth, known, walls_xy_m=walls, ranged_pairs=ranged))
    ranges = thinned_ranges(
        run.packets,
        cfg.graph.range_merge_interval_s,
        {a.agent_id: a.range_sigma_m for a in run.header.agents},
        two_way=cfg.fusion.two_way_ranges == "combine",
    )
    reachable = len(range_linked(truth, known, ranges, cfg.graph, scan_links))
    return reachable, reachable_scan, reachable_ranged


def bench_fleet(
    cfg: GPCConfig,
    spec: str = "agents=6,steps=600,known_start=first",
    seeds: tuple[int, ...] = (3001, 3002, 3003, 3004),
    methods: tuple[str, ...] = ("odom-range", "odom-range-icp", "gpc"),
) -> list[dict[str, Any]]:
    """One row per (seed, method) on `sim:<spec>,seed=<seed>` (module docstring)."""
    from gpc_server.datasets import load_dataset
    from gpc_server.methods import make_estimator
    from gpc_server.metrics import ape, rmse_m, truth_in_world_of, world_anchor_of

    rows = []
    for seed in seeds:
        run = load_dataset(f"sim:{spec},seed={seed}", cfg)
        run_truth = run.truth_trajectories()  # in the frame of the run's walls
        reachable_from: dict[tuple[str, ...], tuple[int, int, int]] = {}  # by known agents
        for method in methods:
            est = make_estimator(method, run.header.meta, cfg)
            t0 = time.perf_counter()
            for agent in run.header.agents:
                est.add_agent(agent)
            for packet in run.packets:
                est.ingest(packet)
            trajectories = est.trajectories()
            wall_s = time.perf_counter() - t0
            stats = est.stats()
            # the estimate's world frame: its first agent's start, where no agent knew its own
            anchor = world_anchor_of(stats)
            truth = truth_in_world_of(run_truth, anchor)
            known = [a.agent_id for a in run.header.agents if a.start_pose is not None]
            known += [anchor["agent"]] if anchor is not None else []
            # on the run's own truth (reachability does not depend on the frame), once per
            # set of known agents: the methods of one seed share it unless their anchors differ
            if tuple(known) not in reachable_from:
                reachable_from[tuple(known)] = _reachable(run, run_truth, known, cfg)
            reachable, reachable_scan, reachable_ranged = reachable_from[tuple(known)]
            rmse = rmse_m(trajectories, truth)
            aligned_ape = ape(trajectories, truth, alignment="fleet")
            aligned, aligned_per_agent = aligned_ape.fleet, aligned_ape.per_agent
            per_agent = [v for v in rmse.per_agent_m.values() if v is not None]
            frontend = stats.get("frontend", {})
            errors = merge_errors(trajectories, truth)
            merge_aligned = {
                a: v.rmse_m for a, v in sorted(aligned_per_agent.items()) if v is not None
            }
            false_merges, false_aligned = false_merges_of(errors, merge_aligned)  # unrounded
            latest = est.latest()
            nees = latest_nees(latest, truth)
            # the graph methods say which agents are in the world frame in their stats; the
            # others (dead reckoning, the baselines) in each agent's latest estimate
            merge_state = stats.get("merge_state") or {a: e.merge_state for a, e in latest.items()}
            rows.append(
                {
                    "seed": seed,
                    "method": method,
                    "rmse_m": rmse.rmse_m,
                    "rmse_aligned_m": None if aligned is None else aligned.rmse_m,
                    "merged": sum(v == "merged" for v in merge_state.values()),
                    "agents": len(merge_state),
                    "reachable": reachable,
                    "reachable_scan": reachable_scan,
                    "reachable_ranged": reachable_ranged,
                    "worst_agent_rmse_m": max(per_agent, default=None),
                    # merges checked against the truth, unknown frames included (`merge_errors`)
                    "merge_error_m": {a: round(e, 3) for a, e in sorted(errors.items())},
                    # the world-frame agents' RMSE after the fleet's one alignment (under
                    # `rmse_aligned_m`): without a known start, the world is the first agent's
                    # start, and its heading drift turns every agent (see the docstring)
                    "merge_error_aligned_m": {a: round(e, 3) for a, e in merge_aligned.items()},
                    "false_merges": false_merges,
                    "false_merges_aligned": false_aligned,
                    # is a merge as far off as its covariance says? (`latest_nees`)
                    "merged_nees": {a: round(v, 2) for a, v in sorted(nees.items())},
                    "ms_per_packet": 1000 * wall_s / len(run.packets),
                    "frontend_ms_per_packet": 1000 * frontend.get("busy_s", 0.0) / len(run.packets),
                    "frontend": frontend,
                }
            )
            log.info("fleet bench %s", rows[-1])
    return rows
