"""A FleetGraph's whole state as plain data, and the "rebase" that makes it exact.

gtsam's Python binding cannot serialise an ISAM2, and an iSAM2 rebuilt from its factors is a
different iSAM2 from the one that grew incrementally (partial "wildfire" updates, the
relinearisation history). But an iSAM2 made *fresh* by one `update` from a factor graph and a
linearisation point depends on nothing else. So, every `GraphConfig.rebase_every_factors`
committed factors, the live graph **rebases** (`rebase`): it takes its state as plain data
(`export_state`: every factor as numbers, the linearisation point as (x, y, theta), the agents,
pending candidates, counts, rejections, ...) and rebuilds itself from that plain data
(`import_state`, the same function a restore runs), with a fresh iSAM2. A graph rebuilt from the
same plain data anywhere else (`FleetGraph.from_state`, in a restarted server) is therefore the
live graph bit for bit, by construction, however the factors were built before; the calls made
after the rebase are journaled as before (`_journaled`), so `base state + journal since` is the
live graph at any moment, and a restore replays only that tail.

Plain data here: tuples, lists, str, int, float, None, numpy float arrays, and the frozen
dataclasses of `graph.types` (rejections, relative-pose measurements). Factors supported: the
Pose2 prior, between and range factors with unit, isotropic, diagonal, full Gaussian and robust
(Huber, Cauchy) noise models, which is every factor of the lidar/UWB graph methods. The
`CustomFactor`s (RSSI, landmark ranges and range-bearings) hold Python closures: a graph with one
cannot be exported (`GraphStateError`), never rebases and keeps the whole journal since its last
base (a restore then replays that, as before the rebase existed).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import gtsam
import numpy as np

from api.errors import GraphError

if TYPE_CHECKING:  # pragma: no cover
    from graph.fleet_graph import FleetGraph

STATE_VERSION = 1
# every attribute of a FleetGraph, and how the state treats it: an attribute not listed here
# (added to FleetGraph later) makes the export refuse, rather than silently drop it
_DERIVED = frozenset(  # rebuilt from the config or by the rebase itself
    {
        "config",
        "_keyframe_distance_m",
        "_keyframe_angle_rad",
        "_keyframe_max_interval_s",
        "_history_us",
        "_range_min_interval_us",
        "_isam",
        "_new_records",
        "_new_values",
        "_new_guesses",
        "_journal",
        "_journal_depth",
        "_estimates",  # FleetGraph._estimate's memo, emptied by every iSAM2 update
        "_estimates_of",
        "_base",
        "_base_records",
        "_rebase_at",
        "_rebase_blocked",
    }
)
_STORED = frozenset(
    {
        "_agents",
        "_records",
        "_rejections",
        "_counts",
        "_candidates",
        "_pending_ranges",
        "_last_range_us",
        "_pending_range_bearings",
        "_last_range_bearing_us",
    }
)


class GraphStateError(GraphError):
    """The graph holds something that has no plain-data form (the message says what)."""


# --- noise models and factors ----------------------------------------------------------------


def noise_to_plain(model: gtsam.noiseModel.Base, config_width: float) -> tuple[Any, ...]:
    """A noise model as numbers (robust kernels: their type; the width is the graph's)."""
    nm = gtsam.noiseModel
    if isinstance(model, nm.Robust):
        estimator = model.robust()
        kind = (
            "huber"
            if isinstance(estimator, nm.mEstimator.Huber)
            else "cauchy"
            if isinstance(estimator, nm.mEstimator.Cauchy)
            else None
        )
        if kind is None:
            raise GraphStateError(f"a robust kernel {type(estimator).__name__}")
        return ("robust", kind, float(config_width), noise_to_plain(model.noise(), config_width))
    if isinstance(model, nm.Constrained):
        raise GraphStateError("a constrained noise model")
    if isinstance(model, nm.Unit):
        return ("unit", int(model.dim()))
    if isinstance(model, nm.Isotropic):
        return ("iso", int(model.dim()), float(model.sigmas()[0]))
    if isinstance(model, nm.Diagonal):
        return ("diag", np.array(model.sigmas(), dtype=float))
    if isinstance(model, nm.Gaussian):
        return ("gauss", np.array(model.R(), dtype=float))
    raise GraphStateError(f"a noise model {type(model).__name__}")


def noise_from_plain(p: tuple[Any, ...]) -> gtsam.noiseModel.Base:
    nm = gtsam.noiseModel
    tag = p[0]
    if tag == "robust":
        _, kind, width, base = p
        make = nm.mEstimator.Huber if kind == "huber" else nm.mEstimator.Cauchy
        if kind not in ("huber", "cauchy"):
            raise GraphStateError(f"a robust kernel {kind!r}")
        return nm.Robust.Create(make.Create(float(width)), noise_from_plain(base))
    if tag == "unit":
        return nm.Unit.Create(int(p[1]))
    if tag == "iso":
        return nm.Isotropic.Sigma(int(p[1]), float(p[2]))
    if tag == "diag":
        return nm.Diagonal.Sigmas(np.asarray(p[1], dtype=float))
    if tag == "gauss":
        return nm.Gaussian.SqrtInformation(np.asarray(p[1], dtype=float), False)
    raise GraphStateError(f"a noise model {tag!r}")


def _xyt(pose: gtsam.Pose2) -> tuple[float, float, float]:
    return (float(pose.x()), float(pose.y()), float(pose.theta()))


def factor_to_plain(factor: gtsam.NonlinearFactor, config_width: float) -> tuple[Any, ...]:
    """A factor as (type, keys..., measurement, noise); `GraphStateError` for a custom one."""
    keys = list(map(int, factor.keys()))
    if isinstance(factor, gtsam.PriorFactorPose2):
        noise = noise_to_plain(factor.noiseModel(), config_width)
        return ("prior", keys[0], _xyt(factor.prior()), noise)
    if isinstance(factor, gtsam.BetweenFactorPose2):
        noise = noise_to_plain(factor.noiseModel(), config_width)
        return ("between", keys[0], keys[1], _xyt(factor.measured()), noise)
    if isinstance(factor, gtsam.RangeFactorPose2):
        noise = noise_to_plain(factor.noiseModel(), config_width)
        return ("range", keys[0], keys[1], float(factor.measured()), noise)
    raise GraphStateError(
        f"a {type(factor).__name__} (RSSI, landmark and range-bearing factors are Python "
        "closures): this graph keeps its journal instead"
    )


def factor_from_plain(p: tuple[Any, ...]) -> gtsam.NonlinearFactor:
    tag = p[0]
    if tag == "prior":
        _, key, xyt, noise = p
        return gtsam.PriorFactorPose2(int(key), gtsam.Pose2(*xyt), noise_from_plain(noise))
    if tag == "between":
        _, k1, k2, xyt, noise = p
        return gtsam.BetweenFactorPose2(
            int(k1), int(k2), gtsam.Pose2(*xyt), noise_from_plain(noise)
        )
    if tag == "range":
        _, k1, k2, range_m, noise = p
        return gtsam.RangeFactorPose2(int(k1), int(k2), float(range_m), noise_from_plain(noise))
    raise GraphStateError(f"a factor {tag!r}")


# --- the whole graph -----------------------------------------------------------------------------


def _check_attributes(graph: FleetGraph) -> None:
    unknown = set(vars(graph)) - _DERIVED - _STORED
    if unknown:
        raise GraphStateError(
            f"FleetGraph attributes {sorted(unknown)} have no plain-data form: add them to "
            "graph/graph_state.py"
        )


def export_state(graph: FleetGraph) -> dict[str, Any]:
    """The graph's state as plain data, after an `update()` (nothing pending).

    Records up to `graph._base_records` are taken from the graph's base (they were built from
    it); only the newer ones are converted. Nothing returned aliases the live graph's mutable
    containers. Raises `GraphStateError` for a factor without a plain form.
    """
    if graph._new_records or graph._new_guesses:
        raise GraphError("export_state needs an update() first: factors are pending")
    _check_attributes(graph)
    width = graph.config.robust_kernel_width
    base = graph._base
    done = graph._base_records
    old = base["records"] if base is not None else []
    records: list[tuple[Any, ...]] = list(old[:done])
    for record in graph._records[done:]:
        gaussian = None if record.gaussian is None else factor_to_plain(record.gaussian, width)
        records.append(
            (factor_to_plain(record.factor, width), record.kind, gaussian, record.gauge_of)
        )
    theta = graph._isam.getLinearizationPoint()
    keys = np.array(sorted(map(int, theta.keys())), dtype=np.int64)
    values = np.array([_xyt(theta.atPose2(int(k))) for k in keys], dtype=float).reshape(-1, 3)
    agents = [
        (
            a.agent_id,
            a.index,
            a.frame,
            list(a.keyframe_stamps_us),
            a.last_stamp_us,
            a.latest_key,
            tuple(a.pending),
            [(s, k, tuple(inc)) for s, (k, inc) in a.history.items()],
            list(a.keyframe_by_stamp.items()),
            list(a.merged_by),
        )
        for a in graph._agents.values()
    ]
    candidates = [
        (
            c.agent_a,
            c.agent_b,
            c.key_a,
            c.key_b,
            _xyt(c.T_a_b),
            np.array(c.cov_xyt, dtype=float),
            c.kind,
            c.label,
            c.measurement,
        )
        for c in graph._candidates
    ]
    ranges = [
        (r.agent_a, r.agent_b, r.key_a, r.key_b, float(r.range_m), float(r.sigma_m))
        for r in graph._pending_ranges
    ]
    range_bearings = [
        (
            m.observer,
            m.key_observer,
            m.target,
            m.key_target,
            None if m.landmark_xy_m is None else np.array(m.landmark_xy_m, dtype=float),
            m.range_m,
            m.bearing_rad,
            m.sigma_range_m,
            m.sigma_bearing_rad,
        )
        for m in graph._pending_range_bearings
    ]
    return {
        "version": STATE_VERSION,
        "records": records,
        "removed": [bool(r.removed) for r in graph._records],
        "keys": keys,
        "values": values,
        "agents": agents,
        "rejections": list(graph._rejections),
        "counts": list(graph._counts.items()),
        "candidates": candidates,
        "pending_ranges": ranges,
        "last_range_us": [(a, b, s) for (a, b), s in graph._last_range_us.items()],
        "pending_range_bearings": range_bearings,
        "last_range_bearing_us": [(a, b, s) for (a, b), s in graph._last_range_bearing_us.items()],
    }


def import_state(graph: FleetGraph, state: dict[str, Any], *, reuse: int = 0) -> None:
    """Set `graph` (made with the state's config) to `state` and build a fresh iSAM2 from it.

    `reuse`: the first `reuse` records of the graph were built from this same plain data (the
    live graph's previous base) and are kept as they are; a restore passes 0.
    """
    from graph.fleet_graph import (
        _Agent,
        _Candidate,
        _PendingRange,
        _PendingRangeBearing,
        _Record,
    )

    if state.get("version") != STATE_VERSION:
        raise GraphStateError(f"graph state version {state.get('version')} (this code reads 1)")
    plain = state["records"]
    removed = state["removed"]
    if len(removed) != len(plain) or reuse > len(graph._records):
        raise GraphStateError("a graph state whose records and removed flags disagree")
    records = graph._records[:reuse]
    for record, flag in zip(records, removed, strict=False):
        record.removed = flag
    for (factor, kind, gaussian, gauge_of), flag in zip(
        plain[reuse:], removed[reuse:], strict=True
    ):
        records.append(
            _Record(
                factor_from_plain(factor),
                kind,
                gaussian=None if gaussian is None else factor_from_plain(gaussian),
                gauge_of=gauge_of,
                removed=flag,
            )
        )
    graph._records = records
    agents = {}
    for (
        agent_id,
        index,
        frame,
        stamps,
        last_us,
        latest_key,
        pending,
        history,
        by_stamp,
        merged_by,
    ) in state["agents"]:
        agents[agent_id] = _Agent(
            agent_id=agent_id,
            index=int(index),
            frame=frame,
            keyframe_stamps_us=list(stamps),
            last_stamp_us=int(last_us),
            latest_key=int(latest_key),
            pending=tuple(pending),
            history={int(s): (int(k), tuple(inc)) for s, k, inc in history},
            keyframe_by_stamp={int(s): int(k) for s, k in by_stamp},
            merged_by=list(merged_by),
        )
    graph._agents = agents
    graph._rejections = list(state["rejections"])
    graph._counts.clear()
    graph._counts.update(dict(state["counts"]))
    graph._candidates = [
        _Candidate(a, b, int(ka), int(kb), gtsam.Pose2(*xyt), np.array(cov), kind, label, m)
        for a, b, ka, kb, xyt, cov, kind, label, m in state["candidates"]
    ]
    graph._pending_ranges = [
        _PendingRange(a, b, int(ka), int(kb), float(r), float(s))
        for a, b, ka, kb, r, s in state["pending_ranges"]
    ]
    graph._last_range_us = {(a, b): int(s) for a, b, s in state["last_range_us"]}
    graph._pending_range_bearings = [
        _PendingRangeBearing(
            obs,
            int(k_obs),
            target,
            None if k_t is None else int(k_t),
            None if lm is None else np.array(lm),
            r,
            b,
            sr,
            sb,
        )
        for obs, k_obs, target, k_t, lm, r, b, sr, sb in state["pending_range_bearings"]
    ]
    graph._last_range_bearing_us = {(a, b): int(s) for a, b, s in state["last_range_bearing_us"]}
    values = gtsam.Values()
    for key, (x, y, theta) in zip(state["keys"], state["values"], strict=True):
        values.insert(j=int(key), pose2=gtsam.Pose2(float(x), float(y), float(theta)))
    factors = gtsam.NonlinearFactorGraph()
    for record in records:
        if not record.removed:
            factors.add(record.factor)
    graph._new_records, graph._new_values, graph._new_guesses = [], gtsam.Values(), {}
    graph._isam = graph._new_isam()
    graph._isam.update(factors, values)
    graph._base = state
    graph._base_records = len(records)
    graph._journal = []
