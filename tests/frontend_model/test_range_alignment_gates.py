"""The graph's range-only frame alignment as the front-end's unknown-start fleets need it
(`graph.fleet_graph.accept_range_alignment`, one range buffer per frame pair)."""

from __future__ import annotations

import gtsam
import numpy as np

from graph.config import GraphConfig
from graph.fleet_graph import FleetGraph, accept_range_alignment, range_alignment_sigmas

STAMPS = np.arange(0.0, 30.01, 0.1)


def _traj(xy: np.ndarray) -> np.ndarray:
    heading = np.arctan2(np.gradient(xy[:, 1]), np.gradient(xy[:, 0]))
    return np.column_stack([xy, heading])


def _wave(y0: float = 0.0) -> np.ndarray:
    return _traj(np.column_stack([0.4 * STAMPS, y0 + 2.0 * np.sin(STAMPS / 4.0)]))


def _loop(cx: float, cy: float, r: float, phase: float = 0.0) -> np.ndarray:
    a = 2 * np.pi / 20.0 * STAMPS + phase  # one turn per 20 s
    return _traj(np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a)]))


def _in_frame(xyt: np.ndarray, origin: gtsam.Pose2) -> np.ndarray:
    return np.array([origin.transformTo(gtsam.Point2(*p)) for p in xyt[:, :2]])


def _ranges(p: np.ndarray, q: np.ndarray, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.linalg.norm(p - q, axis=1) + rng.normal(0.0, 0.1, len(p))


def test_translation_sigma_is_where_the_agents_ranged_not_at_a_frame_origin():
    a, b = _wave()[::5], _loop(9.0, 2.0, 4.0, 1.0)[::5]
    d, s = _ranges(a[:, :2], b[:, :2], seed=1), np.full(len(a), 0.1)
    cfg = GraphConfig()
    near, far = gtsam.Pose2(8.0, 1.0, 0.3), gtsam.Pose2(60.0, -45.0, 2.0)  # b's frame origins
    sig = {}
    for name, origin in (("near", near), ("far", far)):
        p_a, p_b = a[:, :2], _in_frame(b, origin)
        fit, refused = accept_range_alignment(p_a, p_b, d, s, cfg)
        assert refused is None
        # right where the agents were (b's mean position carried into a's frame)
        mean_b = gtsam.Point2(*p_b.mean(axis=0))
        err = np.asarray(fit.T_A_B.transformFrom(mean_b)) - np.asarray(origin.transformFrom(mean_b))
        assert np.hypot(*err) < 0.1
        sig[name] = (range_alignment_sigmas(fit, p_a, p_b), np.sqrt(np.diag(fit.cov_xyt)))
        # the other orientation (which agent sent the range) gives the same sigmas
        fit_ba, _ = accept_range_alignment(p_b, p_a, d, s, cfg)
        np.testing.assert_allclose(
            range_alignment_sigmas(fit_ba, p_b, p_a), sig[name][0], rtol=1e-3
        )
    np.testing.assert_allclose(sig["near"][0], sig["far"][0], rtol=1e-3)
    # the sigma of T_A_B's own translation (b's origin) grows with the lever arm to the origin
    assert max(sig["far"][1][:2]) > 5 * max(sig["near"][1][:2])


def test_a_fit_whose_halves_disagree_is_refused():
    # b's dead reckoning drifts in the second half (its later positions turn 8 degrees about
    # its position at half time): the whole fit still looks well conditioned, its halves do not
    # agree
    a, b = _wave()[::5], _loop(9.0, 2.0, 4.0, 1.0)[::5]
    d, s = _ranges(a[:, :2], b[:, :2], seed=2), np.full(len(a), 0.1)
    cfg = GraphConfig()
    p_b = b[:, :2].copy()
    half = len(p_b) // 2
    turn = np.radians(8.0)
    rot = np.array([[np.cos(turn), -np.sin(turn)], [np.sin(turn), np.cos(turn)]])
    p_b[half:] = (p_b[half:] - p_b[half]) @ rot.T + p_b[half]
    assert accept_range_alignment(a[:, :2], b[:, :2], d, s, cfg)[1] is None
    fit, refused = accept_range_alignment(a[:, :2], p_b, d, s, cfg)
    assert refused == "halves"
    assert fit.rms_whitened <= cfg.range_merge_max_rms


def _feed(graph: FleetGraph, truth: dict[str, np.ndarray], pairs: list[tuple[str, str]]) -> None:
    cov = np.diag([1e-4, 1e-4, 1e-4])
    for t in range(1, len(STAMPS)):
        stamp = float(STAMPS[t])
        for agent, xyt in truth.items():
            delta = gtsam.Pose2(*xyt[t - 1]).between(gtsam.Pose2(*xyt[t]))
            graph.add_odometry(agent, stamp, np.array([delta.x(), delta.y(), delta.theta()]), cov)
        for u, v in pairs:
            d = float(np.linalg.norm(truth[u][t, :2] - truth[v][t, :2]))
            graph.add_range(u, v, stamp, d, 0.1)
        graph.update()


def test_each_frame_pair_keeps_its_own_range_buffer():
    # a (known start) ranges with b and with c, both in unknown frames, at the same rate: with
    # one buffer of 16 shared by both pairs neither would ever hold the 12 that start an
    # alignment; with one per frame pair both are aligned and merged
    truth = {"a": _wave(), "b": _loop(9.0, 2.0, 4.0, 1.0), "c": _loop(3.0, -6.0, 3.0, 2.0)}
    graph = FleetGraph(GraphConfig(merge_buffer_size=16))
    graph.add_agent("a", truth["a"][0])
    graph.add_agent("b")
    graph.add_agent("c")
    _feed(graph, truth, [("a", "b"), ("a", "c")])
    for agent in ("b", "c"):
        info = graph.merge_info(agent)
        assert info.state == "merged" and info.merged_by[0].endswith("ranges")
        est = graph.latest_estimates()[agent].xyt
        assert np.hypot(*(est[:2] - truth[agent][-1, :2])) < 0.3
