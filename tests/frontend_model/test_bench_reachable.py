"""`reachable` in `gpc bench fleet`: a ranged pair counts only where its ranges fix the frames."""

from __future__ import annotations

import numpy as np

from gpc_server.frontend.bench import (
    ThinnedRange,
    range_alignment_observable,
    range_linked,
    ranged_pairs,
)
from gpc_server.trajectory import Trajectory
from graph import gating
from graph.config import GraphConfig

STAMPS = np.arange(0.0, 40.01, 0.1)


def _traj(xy: np.ndarray) -> Trajectory:
    heading = np.arctan2(np.gradient(xy[:, 1]), np.gradient(xy[:, 0]))
    return Trajectory(STAMPS, np.column_stack([xy, heading]))


def _ranges(
    truth: dict[str, Trajectory], a: str, b: str, seed: int, every: int = 5
) -> list[ThinnedRange]:
    rng = np.random.default_rng(seed)
    out = []
    for k in range(0, len(STAMPS), every):  # every 0.5 s by default, the graph's thinning
        d = float(np.linalg.norm(truth[a].xyt[k, :2] - truth[b].xyt[k, :2]))
        out.append(ThinnedRange(float(STAMPS[k]), a, b, d + rng.normal(0, 0.133), 0.133))
    return out


def _line(y: float, x0: float) -> Trajectory:
    return _traj(np.column_stack([x0 + 0.5 * STAMPS, np.full_like(STAMPS, y)]))


def _loop(cx: float, cy: float, r: float) -> Trajectory:
    w = 2 * np.pi / 20.0  # one turn per 20 s
    return _traj(np.column_stack([cx + r * np.cos(w * STAMPS), cy + r * np.sin(w * STAMPS)]))


def test_parallel_straight_lines_leave_the_mirror_solution_open():
    # a and b drive side by side, 6 m apart, 41 ranges: the mirror image of b's line on the
    # far side of a's fits the ranges as well, so the frames are not fixed (a count says yes)
    truth = {"a": _line(0.0, 0.0), "b": _line(6.0, 3.0)}
    ranges = _ranges(truth, "a", "b", seed=1, every=10)
    cfg = GraphConfig()
    assert len(ranges) >= cfg.range_merge_min_count
    origins = (np.zeros(3), truth["b"].xyt[0])
    pair = (frozenset({"a"}), frozenset({"b"}))
    assert not range_alignment_observable(truth, pair, origins, ranges, cfg)
    # the mirror fails the test: the heading sigma passes, the gap not (the translation sigma
    # where b ranged, 0.79 m, fails too: before session 11 the gate took it at b's origin, 0.44 m)
    p_a = truth["a"].xyt[::10, :2]
    p_b = truth["b"].xyt[::10, :2] - truth["b"].xyt[0, :2]
    fit = gating.align_frames_from_ranges(
        p_a, p_b, np.array([r.range_m for r in ranges]), np.full(len(ranges), 0.133)
    )
    assert np.sqrt(fit.cov_xyt[2, 2]) <= cfg.range_merge_max_sigma_rad
    assert fit.runner_up_gap < gating.chi2_threshold(cfg.gate_probability, 3)
    assert range_linked(truth, ["a"], ranges, cfg, scan_linked=set()) == ["a"]


def test_loops_fix_the_frames_and_chain_through_an_unknown_agent():
    # b circles near a's line: the ranges fix b's frame; c only ranges with b (a straight line
    # past b's loop, 14 m from a's), and joins once b is in the world frame; d ranges with nobody
    truth = {
        "a": _line(0.0, 0.0),
        "b": _loop(8.0, 6.0, 4.0),
        "c": _line(14.0, 2.0),
        "d": _line(60.0, 0.0),
    }
    ranges = _ranges(truth, "a", "b", seed=2) + _ranges(truth, "b", "c", seed=3)
    ranges.sort(key=lambda r: r.stamp_s)
    cfg = GraphConfig()
    pair = (frozenset({"a"}), frozenset({"b"}))
    assert range_alignment_observable(truth, pair, (np.zeros(3), truth["b"].xyt[0]), ranges, cfg)
    assert range_linked(truth, ["a"], ranges, cfg, scan_linked=set()) == ["a", "b", "c"]
    # a scan link joins d whatever the ranges say
    assert range_linked(truth, ["a"], ranges, cfg, {frozenset(("c", "d"))}) == ["a", "b", "c", "d"]


def test_too_few_ranges_are_never_observable():
    truth = {"a": _line(0.0, 0.0), "b": _loop(8.0, 6.0, 4.0)}
    cfg = GraphConfig()
    ranges = _ranges(truth, "a", "b", seed=4)[: cfg.range_merge_min_count - 1]
    pair = (frozenset({"a"}), frozenset({"b"}))
    assert not range_alignment_observable(
        truth, pair, (np.zeros(3), truth["b"].xyt[0]), ranges, cfg
    )
    assert ranged_pairs([], 0.5, cfg.range_merge_min_count) == set()


def test_the_range_test_fits_only_the_windows_the_graph_fits(monkeypatch):
    # the graph fits at range_merge_min_count ranges, then at every 4 more: with 15 ranges its
    # last fit saw 12, and the bench may not count the 3 it never fitted (until 2026-12-14 it
    # fitted all 15: held-out radio indoor 8001 counted a frame the graph never could merge)
    truth = {"a": _line(0.0, 0.0), "b": _loop(8.0, 6.0, 4.0)}
    cfg = GraphConfig()
    pair = (frozenset({"a"}), frozenset({"b"}))
    origins = (np.zeros(3), truth["b"].xyt[0])
    seen: list[int] = []
    fit = gating.align_frames_from_ranges

    def recording(p_a, p_b, ranges_m, sigmas_m, *args, **kwargs):
        seen.append(len(ranges_m))
        return fit(p_a, p_b, ranges_m, sigmas_m, *args, **kwargs)

    monkeypatch.setattr(gating, "align_frames_from_ranges", recording)
    n_min, n_max = cfg.range_merge_min_count, cfg.merge_buffer_size
    for n, windows in ((15, [n_min]), (n_min + 7, [n_min + 4]), (n_max + 5, [n_max])):
        seen.clear()
        ranges = _ranges(truth, "a", "b", seed=5)[:n]
        assert len(ranges) == n
        range_alignment_observable(truth, pair, origins, ranges, cfg)
        assert seen[:1] == windows, (n, seen)
    # a full buffer is fitted on every new range: its last window ends at the last range
    seen.clear()
    cfg_fail = cfg.model_copy(update={"range_merge_max_sigma_m": 1e-6})  # no window passes
    full = _ranges(truth, "a", "b", seed=5)[: n_max + 6]
    range_alignment_observable(truth, pair, origins, full, cfg_fail)
    assert seen == [n_max, n_max], seen


def test_merge_errors_check_unknown_frames_after_their_alignment():
    from gpc_server.frontend.bench import FALSE_MERGE_M, merge_errors

    st = np.arange(0.0, 10.0, 0.5)
    zero = np.zeros_like(st)
    truth = {
        "a": Trajectory(st, np.column_stack([st, zero, zero])),
        "b": Trajectory(st, np.column_stack([zero, st, zero])),
        "c": Trajectory(st, np.column_stack([st, st, zero])),
        "d": Trajectory(st, np.column_stack([zero, zero, zero])),
    }
    th = 0.7
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])

    def in_frame(agent: str, shift: float = 0.0) -> Trajectory:
        xy = truth[agent].xyt[:, :2] @ rot.T + np.array([5.0 + shift, -3.0])
        return Trajectory(st, np.column_stack([xy, zero + th]), frame="start:b")

    est = {
        "a": Trajectory(st, truth["a"].xyt + np.array([0.1, 0.0, 0.0])),
        "b": in_frame("b"),
        "c": in_frame("c"),
        "d": Trajectory(st, truth["d"].xyt, frame="start:d"),  # alone: nothing merged
    }
    errors = merge_errors(est, truth)
    assert set(errors) == {"a", "b", "c"}
    assert abs(errors["a"] - 0.1) < 1e-9 and errors["b"] < 1e-9 and errors["c"] < 1e-9
    # c merged into b's frame 8 m off (one room over): both are off after the alignment
    est["c"] = in_frame("c", shift=8.0)
    errors = merge_errors(est, truth)
    assert errors["b"] > FALSE_MERGE_M and errors["c"] > FALSE_MERGE_M
