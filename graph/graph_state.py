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
Pose2 prior, between, range and bearing-range factors with unit, isotropic, diagonal, full
Gaussian and robust (Huber, Cauchy) noise models, which is every factor of the lidar/UWB graph
methods; and the `CustomFactor`s (RSSI, landmark ranges, landmark range-bearings: Python
closures) through the spec their builder recorded (`graph/factor_specs.py`: the builder's name
and plain arguments; rebuilt by calling the same builder). A factor with neither form (a
CustomFactor built outside a `@plain_factor` builder) cannot be exported (`GraphStateError`):
that graph stops rebasing, says why (`FleetGraph.rebase_blocked`), and keeps the whole journal
since its last base (a restore then replays that, as before the rebase existed).
"""

from __future__ import annotations

from collections import Counter
from typing import TYPE_CHECKING, Any

import gtsam
import numpy as np

from api.errors import GraphError
from graph import factor_specs
from graph.agent_state import NO_STAMP, AgentState
from graph.odometry_chain import Increment

if TYPE_CHECKING:  # pragma: no cover
    from graph.fleet_graph import FleetGraph, _PendingRange

# 2: custom factors as specs; 3: inter-agent range-bearings as gtsam rows (`_BEARING_RANGE`);
# 4: buffered ranges carry what the merge fits read (fit_range_m, fit_sigma_m). 1 to 3 are read
# too (their range-bearings are specs, rebuilt as gtsam's factor; their fits read the range).
STATE_VERSION = 4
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
        "_range_merge_interval_us",
        "_range_min_interval_across_us",
        "_isam",
        "_new_records",
        "_new_values",
        "_new_guesses",
        "_journal",
        "_journal_depth",
        "_agent_list",  # the agents by index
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
        "_overflow_ranges",
        "_unfitted_ranges",
        "_fitted_range_us",
        "_interval_frames",
        "_intervals_due_us",
        "_state",  # agents' per-packet state and each pair's last range (graph/agent_state.py)
        "_pending_range_bearings",
        "_last_range_bearing_us",
    }
)


class GraphStateError(GraphError):
    """The graph holds something that has no plain-data form (the message says what)."""


# --- noise models and factors, as rows of numbers ------------------------------------------------
#
# A factor is one int row (type, key 1, key 2, noise type, noise dim, robust kernel) and one float
# row (measurement x, y, theta or range, kernel width, 9 noise parameters: a sigma, the sigmas,
# or the square-root information R row by row). Tables of rows encode in one piece (raw bytes).

INT_COLS, FLOAT_COLS = 6, 13
_NONE, _PRIOR, _BETWEEN, _RANGE, _CUSTOM = 0, 1, 2, 3, 4  # _CUSTOM: its spec is in `custom`
_BEARING_RANGE = 5  # an inter-agent range-bearing (a CustomFactor until session 20)
_UNIT, _ISO, _DIAG, _GAUSS = 1, 2, 3, 4
_KERNELS = {0: None, 1: "huber", 2: "cauchy"}


def _noise_row(model: gtsam.noiseModel.Base, width: float) -> tuple[list[int], list[float]]:
    """(noise type, dim, kernel), (width, 9 parameters) of a noise model."""
    nm = gtsam.noiseModel
    kernel = 0
    if isinstance(model, nm.Robust):
        estimator = model.robust()
        if isinstance(estimator, nm.mEstimator.Huber):
            kernel = 1
        elif isinstance(estimator, nm.mEstimator.Cauchy):
            kernel = 2
        else:
            raise GraphStateError(f"a robust kernel {type(estimator).__name__}")
        model = model.noise()
    params = [0.0] * 9
    dim = int(model.dim())
    if isinstance(model, nm.Constrained | nm.Robust) or dim > 3:
        raise GraphStateError(f"a noise model {type(model).__name__} of dimension {dim}")
    if isinstance(model, nm.Unit):
        tag = _UNIT
    elif isinstance(model, nm.Isotropic):
        tag, params[0] = _ISO, float(model.sigmas()[0])
    elif isinstance(model, nm.Diagonal):
        tag = _DIAG
        params[:dim] = [float(v) for v in model.sigmas()]
    elif isinstance(model, nm.Gaussian):
        tag = _GAUSS
        params[: dim * dim] = [float(v) for v in np.asarray(model.R(), dtype=float).ravel()]
    else:
        raise GraphStateError(f"a noise model {type(model).__name__}")
    return [tag, dim, kernel], [float(width) if kernel else 0.0, *params]


def _noise_from_row(ints: Any, floats: Any) -> gtsam.noiseModel.Base:
    nm = gtsam.noiseModel
    tag, dim, kernel = int(ints[0]), int(ints[1]), int(ints[2])
    p = floats[1:]
    base: gtsam.noiseModel.Base
    if tag == _UNIT:
        base = nm.Unit.Create(dim)
    elif tag == _ISO:
        base = nm.Isotropic.Sigma(dim, float(p[0]))
    elif tag == _DIAG:
        base = nm.Diagonal.Sigmas(np.array(p[:dim], dtype=float))
    elif tag == _GAUSS:
        base = nm.Gaussian.SqrtInformation(np.array(p[: dim * dim]).reshape(dim, dim), False)
    else:
        raise GraphStateError(f"a noise model of type {tag}")
    if kernel == 0:
        return base
    name = _KERNELS.get(kernel)
    if name is None:
        raise GraphStateError(f"a robust kernel of type {kernel}")
    make = nm.mEstimator.Huber if name == "huber" else nm.mEstimator.Cauchy
    return nm.Robust.Create(make.Create(float(floats[0])), base)


def _xyt(pose: gtsam.Pose2) -> tuple[float, float, float]:
    return (float(pose.x()), float(pose.y()), float(pose.theta()))


_NO_FLOATS = [0.0] * FLOAT_COLS


def factor_row(
    factor: gtsam.NonlinearFactor | None, width: float
) -> tuple[list[int], list[float], factor_specs.Spec | None]:
    """A factor as one int row and one float row (None: a row of zeros), and for a
    `CustomFactor` its spec (`graph/factor_specs.py`; the rows then only say "custom" and its
    keys); `GraphStateError` for a factor without a plain form."""
    if factor is None:
        return [_NONE] * INT_COLS, _NO_FLOATS, None
    keys = list(map(int, factor.keys())) + [0, 0]
    if isinstance(factor, gtsam.CustomFactor):
        try:
            spec = factor_specs.spec_of(factor)
        except factor_specs.FactorSpecError as exc:
            raise GraphStateError(f"{exc}: this graph keeps its journal instead") from None
        return [_CUSTOM, keys[0], keys[1], 0, 0, 0], _NO_FLOATS, spec
    if isinstance(factor, gtsam.PriorFactorPose2):
        tag, measurement = _PRIOR, list(_xyt(factor.prior()))
    elif isinstance(factor, gtsam.BetweenFactorPose2):
        tag, measurement = _BETWEEN, list(_xyt(factor.measured()))
    elif isinstance(factor, gtsam.RangeFactorPose2):
        tag, measurement = _RANGE, [float(factor.measured()), 0.0, 0.0]
    elif isinstance(factor, gtsam.BearingRangeFactorPose2):
        z = factor.measured()  # the bearing as its (cos, sin): through theta it is not bit-exact
        c, s = float(z.bearing().c()), float(z.bearing().s())
        tag, measurement = _BEARING_RANGE, [c, s, float(z.range())]
    else:
        raise GraphStateError(
            f"a {type(factor).__name__} has no plain form: this graph keeps its journal instead"
        )
    noise_ints, noise_floats = _noise_row(factor.noiseModel(), width)
    return [tag, keys[0], keys[1], *noise_ints], [*measurement, *noise_floats], None


def factor_from_row(ints: Any, floats: Any, spec: Any = None) -> gtsam.NonlinearFactor | None:
    """The factor of `factor_row`'s rows (and spec, for a custom factor)."""
    tag = int(ints[0])
    if tag == _NONE:
        return None
    if tag == _CUSTOM:
        if spec is None:
            raise GraphStateError("a custom factor of a graph state without its spec")
        name, args, kwargs = spec
        try:
            factor = factor_specs.rebuild(name, args, kwargs)
        except factor_specs.FactorSpecError as exc:
            raise GraphStateError(str(exc)) from None
        got = list(map(int, factor.keys()))[:2]
        if got != [int(k) for k in ints[1 : 1 + len(got)]]:
            raise GraphStateError(f"a custom factor {name} rebuilt on other keys than stored")
        return factor
    k1, k2 = int(ints[1]), int(ints[2])
    noise = _noise_from_row(ints[3:], floats[3:])
    if tag == _PRIOR:
        return gtsam.PriorFactorPose2(k1, gtsam.Pose2(*map(float, floats[:3])), noise)
    if tag == _BETWEEN:
        return gtsam.BetweenFactorPose2(k1, k2, gtsam.Pose2(*map(float, floats[:3])), noise)
    if tag == _RANGE:
        return gtsam.RangeFactorPose2(k1, k2, float(floats[0]), noise)
    if tag == _BEARING_RANGE:
        bearing = gtsam.Rot2.fromCosSin(float(floats[0]), float(floats[1]))
        return gtsam.BearingRangeFactorPose2(k1, k2, bearing, float(floats[2]), noise)
    raise GraphStateError(f"a factor of type {tag}")


# --- the whole graph -----------------------------------------------------------------------------


def _check_attributes(graph: FleetGraph) -> None:
    unknown = set(vars(graph)) - _DERIVED - _STORED
    if unknown:
        raise GraphStateError(
            f"FleetGraph attributes {sorted(unknown)} have no plain-data form: add them to "
            "graph/graph_state.py"
        )


def _table(old: np.ndarray | None, done: int, rows: list[list[Any]], cols: int, dtype: Any) -> Any:
    new = np.array(rows, dtype=dtype).reshape(-1, cols)
    return new if old is None else np.concatenate([old[:done], new])


def export_state(graph: FleetGraph) -> dict[str, Any]:
    """The graph's state as plain data, after an `update()` (nothing pending).

    Records up to `graph._base_records` come from the graph's base (they were built from it);
    only the newer ones are converted. Nothing returned aliases the live graph's mutable
    containers. Raises `GraphStateError` for a factor without a plain form.
    """
    if graph._new_records or graph._new_guesses:
        raise GraphError("export_state needs an update() first: factors are pending")
    _check_attributes(graph)
    width = graph.config.robust_kernel_width
    base, done = graph._base, graph._base_records
    f_ints, f_floats, g_ints, g_floats = [], [], [], []
    # (record index, 0: the factor / 1: its Gaussian twin, builder name, args, kwargs)
    custom = [] if base is None else [c for c in base.get("custom", ()) if c[0] < done]
    for i, record in enumerate(graph._records[done:], start=done):
        fi, ff, fs = factor_row(record.factor, width)
        gi, gf, gs = factor_row(record.gaussian, width)
        if fs is not None:
            custom.append((i, 0, *fs))
        if gs is not None:
            custom.append((i, 1, *gs))
        f_ints.append(fi)
        f_floats.append(ff)
        g_ints.append(gi)
        g_floats.append(gf)
    new = graph._records[done:]

    def old(name: str) -> Any:
        return None if base is None else base[name]

    theta = graph._isam.getLinearizationPoint()
    keys = np.array(sorted(map(int, theta.keys())), dtype=np.int64)
    values = np.array([_xyt(theta.atPose2(int(k))) for k in keys], dtype=float).reshape(-1, 3)
    agents = []
    st = graph._state
    for a in graph._agents.values():
        hist_stamps, hist_keyframes, hist_increments = st.history(a.index)
        agents.append(
            (
                a.agent_id,
                a.index,
                a.frame,
                np.array(a.keyframe_stamps_us, dtype=np.int64),
                st.last_us(a.index),
                a.latest_key,
                np.array(st.pending_of(a.index), dtype=float),
                hist_stamps,
                hist_keyframes,
                hist_increments,
                np.array(list(a.keyframe_by_stamp.items()), dtype=np.int64).reshape(-1, 2),
                list(a.merged_by),
            )
        )
    ids = [a.agent_id for a in graph._agent_list]
    last_range_us = sorted(
        ((ids[i], ids[j]) if ids[i] < ids[j] else (ids[j], ids[i])) + (int(s),)
        for i, j, s in _pairs_with_stamps(st.last_range_us[: st.count, : st.count])
    )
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
    ranges, overflow, unfitted = (
        [
            (
                *(r.agent_a, r.agent_b, r.key_a, r.key_b),
                *(float(r.range_m), float(r.sigma_m), float(r.fit_range_m), float(r.fit_sigma_m)),
            )
            for r in rs
        ]
        for rs in (graph._pending_ranges, graph._overflow_ranges, graph._unfitted_ranges)
    )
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
    kinds = [] if base is None else base["kinds"][:done]
    gauges = [] if base is None else base["gauge_of"][:done]
    return {
        "version": STATE_VERSION,
        "factor_ints": _table(old("factor_ints"), done, f_ints, INT_COLS, np.int64),
        "factor_floats": _table(old("factor_floats"), done, f_floats, FLOAT_COLS, float),
        "gaussian_ints": _table(old("gaussian_ints"), done, g_ints, INT_COLS, np.int64),
        "gaussian_floats": _table(old("gaussian_floats"), done, g_floats, FLOAT_COLS, float),
        "custom": custom,
        "kinds": kinds + [r.kind for r in new],
        "gauge_of": gauges + [r.gauge_of for r in new],
        "removed": np.array([r.removed for r in graph._records], dtype=bool),
        "keys": keys,
        "values": values,
        "agents": agents,
        "rejections": list(graph._rejections),
        "counts": list(graph._counts.items()),
        "candidates": candidates,
        "pending_ranges": ranges,
        "overflow_ranges": overflow,
        "unfitted_ranges": unfitted,
        "fitted_range_us": [(a, b, s) for (a, b), s in graph._fitted_range_us.items()],
        "interval_frames": list(graph._interval_frames),
        "intervals_due_us": graph._intervals_due_us,
        "last_range_us": last_range_us,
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
        _PendingRangeBearing,
        _Record,
    )

    version = state.get("version")
    if version not in (1, 2, 3, STATE_VERSION):
        raise GraphStateError(f"graph state version {version} (this code reads 1 to 4)")
    f_ints, f_floats = state["factor_ints"], state["factor_floats"]
    g_ints, g_floats = state["gaussian_ints"], state["gaussian_floats"]
    kinds, gauges, removed = state["kinds"], state["gauge_of"], state["removed"]
    n = len(kinds)
    if not all(
        len(t) == n for t in (f_ints, f_floats, g_ints, g_floats, gauges, removed)
    ) or reuse > min(n, len(graph._records)):
        raise GraphStateError("a graph state whose record tables disagree in length")
    specs: dict[tuple[int, int], Any] = {}
    for i, which, name, args, kwargs in state.get("custom", ()):
        specs[(int(i), int(which))] = (name, args, kwargs)
    records = graph._records[:reuse]
    for record, flag in zip(records, removed, strict=False):
        record.removed = bool(flag)  # the live graph's own flags (export read them)
    for i in range(reuse, n):
        factor = factor_from_row(f_ints[i], f_floats[i], specs.get((i, 0)))
        if factor is None:
            raise GraphStateError(f"record {i} of a graph state has no factor")
        records.append(
            _Record(
                factor,
                str(kinds[i]),
                gaussian=factor_from_row(g_ints[i], g_floats[i], specs.get((i, 1))),
                gauge_of=gauges[i],
                removed=bool(removed[i]),
            )
        )
    agents, state_rows = {}, {}
    for (
        agent_id,
        index,
        frame,
        stamps,
        last_us,
        latest_key,
        pending,
        hist_stamps,
        hist_keyframes,
        hist_increments,
        by_stamp,
        merged_by,
    ) in state["agents"]:
        agents[agent_id] = _Agent(
            agent_id=agent_id,
            index=int(index),
            frame=frame,
            keyframe_stamps_us=[int(v) for v in stamps],
            latest_key=int(latest_key),
            keyframe_by_stamp={int(s): int(k) for s, k in by_stamp},
            merged_by=list(merged_by),
        )
        if len(hist_stamps) != len(hist_keyframes) or len(hist_stamps) != len(hist_increments):
            raise GraphStateError("an agent's odometry history whose columns disagree in length")
        hist_stamps = np.asarray(hist_stamps, dtype=np.int64)
        hist_increments = np.array(
            [_increment(inc) for inc in hist_increments], dtype=float
        ).reshape(-1, 9)
        if (
            not len(hist_stamps)
            or int(hist_stamps[-1]) != int(last_us)
            or tuple(hist_increments[-1].tolist()) != _increment(pending)
        ):
            raise GraphStateError(
                f"agent {agent_id!r}: its odometry history does not end at its last stamp "
                "with its pending odometry"
            )
        hist_keyframes = np.asarray(hist_keyframes, dtype=np.int64)
        state_rows[int(index)] = (hist_stamps, hist_keyframes, hist_increments)
    agent_list = sorted(agents.values(), key=lambda a: a.index)
    if [a.index for a in agent_list] != list(range(len(agent_list))):
        raise GraphStateError("a graph state whose agent indices are not 0, 1, ... in order")
    st = AgentState()
    for agent in agent_list:
        hist_stamps, hist_keyframes, hist_increments = state_rows[agent.index]
        st.add(agent.keyframe_stamps_us[0])
        st.set_agent(
            agent.index,
            keyframe_us=agent.keyframe_stamps_us[-1],
            keyframe_index=len(agent.keyframe_stamps_us) - 1,
            hist_stamps_us=hist_stamps,
            hist_keyframes=hist_keyframes,
            hist_increments=hist_increments,
        )
    rejections = list(state["rejections"])
    counts = Counter(dict(state["counts"]))
    candidates = [
        _Candidate(a, b, int(ka), int(kb), gtsam.Pose2(*xyt), np.array(cov), kind, label, m)
        for a, b, ka, kb, xyt, cov, kind, label, m in state["candidates"]
    ]
    pending_ranges, overflow_ranges, unfitted_ranges = (
        [_pending_range(version, *row) for row in rows]
        # states written before 2026-12-14 have no overflow: their graphs dropped those ranges;
        # before 2026-12-22 none kept ranges between the merge buffer's (`_range_at`)
        for rows in (
            state["pending_ranges"],
            state.get("overflow_ranges", []),
            state.get("unfitted_ranges", []),
        )
    )
    fitted_range_us = {(a, b): int(s) for a, b, s in state.get("fitted_range_us", [])}
    for a, b, s in state["last_range_us"]:
        i, j = agents[a].index, agents[b].index
        st.last_range_us[i, j] = st.last_range_us[j, i] = int(s)
    pending_range_bearings = [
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
    last_range_bearing_us = {(a, b): int(s) for a, b, s in state["last_range_bearing_us"]}
    values = gtsam.Values()
    for key, (x, y, theta) in zip(state["keys"], state["values"], strict=True):
        values.insert(j=int(key), pose2=gtsam.Pose2(float(x), float(y), float(theta)))
    factors = gtsam.NonlinearFactorGraph()
    for record in records:
        if not record.removed:
            factors.add(record.factor)
    isam = graph._new_isam()
    isam.update(factors, values)  # may raise: then nothing of the graph has changed
    graph._records, graph._agents, graph._rejections = records, agents, rejections
    graph._agent_list, graph._state = agent_list, st
    graph._interval_frames = list(
        state.get("interval_frames") or [a.frame for a in agent_list]  # none before 2026-12-22
    )
    due = state.get("intervals_due_us")
    graph._intervals_due_us = None if due is None else int(due)
    graph._set_range_intervals()  # `_state`'s, from those frames
    graph._counts.clear()
    graph._counts.update(counts)
    graph._candidates, graph._pending_ranges = candidates, pending_ranges
    graph._overflow_ranges = overflow_ranges
    graph._unfitted_ranges, graph._fitted_range_us = unfitted_ranges, fitted_range_us
    graph._pending_range_bearings = pending_range_bearings
    graph._last_range_bearing_us = last_range_bearing_us
    graph._new_records, graph._new_values, graph._new_guesses = [], gtsam.Values(), {}
    graph._isam = isam
    graph._base = state
    graph._base_records = len(records)
    graph._journal = []


def _pending_range(version: int, *row: Any) -> _PendingRange:
    """A buffered range from its stored row: (a, b, key_a, key_b, range_m, sigma_m), then from
    version 4 on (fit_range_m, fit_sigma_m); before it the fits read the range itself."""
    from graph.fleet_graph import _PendingRange

    expected = 8 if version >= 4 else 6
    if len(row) != expected:
        raise GraphStateError(
            f"a buffered range of {len(row)} values in a version {version} graph state "
            f"({expected} expected)"
        )
    a, b, key_a, key_b, range_m, sigma_m, *fit = row
    fit_m, fit_sigma = fit if fit else (range_m, sigma_m)
    return _PendingRange(
        a, b, int(key_a), int(key_b), float(range_m), float(sigma_m), float(fit_m), float(fit_sigma)
    )


def _pairs_with_stamps(last_range_us: np.ndarray) -> list[tuple[int, int, int]]:
    """(i, j, stamp) of every pair i < j with a last range (graph/agent_state.py NO_STAMP: none)."""
    i, j = np.nonzero(np.triu(last_range_us != NO_STAMP, k=1))
    return [(int(a), int(b), int(last_range_us[a, b])) for a, b in zip(i, j, strict=True)]


def _increment(values: Any) -> Increment:
    """An odometry_chain Increment (a 9-tuple of Python floats) from a stored row."""
    inc = tuple(float(v) for v in values)
    if len(inc) != 9:
        raise GraphStateError(f"an odometry increment of {len(inc)} numbers (9 expected)")
    return inc  # type: ignore[return-value]
