"""Eq. (15) consensus on triangles of agents."""

from __future__ import annotations

import numpy as np

from frontend_model.consensus import compose, consensus, inverse
from frontend_model.types import RelativePose

TRUTH = {
    "a": np.array([0.0, 0.0, 0.0]),
    "b": np.array([2.0, 1.0, 0.5]),
    "c": np.array([-1.0, 3.0, -2.0]),
}


def _pair(i, j, noise=np.zeros(3), confidence=0.9):
    T = compose(inverse(TRUTH[i]), TRUTH[j]) + noise
    return RelativePose(i, j, 0.0, 0.0, T, np.eye(3) * 0.01, confidence, "gpc:lidar2d")


def _cycle_error(pairs):
    T = {(p.agent_a, p.agent_b): p.T_a_b for p in pairs}
    loop = compose(compose(T["a", "b"], T["b", "c"]), inverse(T["a", "c"]))
    return np.linalg.norm(loop[:2]) + abs((loop[2] + np.pi) % (2 * np.pi) - np.pi)


def test_consistent_triangle_converges_to_truth():
    pairs = [_pair("a", "b"), _pair("b", "c"), _pair("a", "c")]
    res = consensus(pairs, anchor="a")
    assert res.converged and res.iterations < 10
    for agent, pose in TRUTH.items():
        np.testing.assert_allclose(res.T_anchor_agent[agent], pose, atol=1e-9)
    for p, q in zip(pairs, res.relative, strict=True):
        np.testing.assert_allclose(q.T_a_b, p.T_a_b, atol=1e-9)


def test_inconsistent_triangle_is_pulled_to_consistency_weighted_by_g():
    bad = np.array([0.6, -0.4, 0.15])
    pairs = [_pair("a", "b"), _pair("b", "c"), _pair("a", "c", noise=bad, confidence=0.1)]
    res = consensus(pairs, anchor="a", max_iters=500, tol=1e-10)
    assert res.converged
    assert _cycle_error(pairs) > 0.5
    assert _cycle_error(res.relative) < 1e-6
    # the confident edges move less than the doubtful one
    moved = [np.linalg.norm(q.T_a_b - p.T_a_b) for p, q in zip(pairs, res.relative, strict=True)]
    assert moved[2] > max(moved[0], moved[1])
    assert moved[2] < np.linalg.norm(bad)
    assert res.relative[0].provenance == "gpc:lidar2d+consensus"


def test_agents_outside_the_anchor_component_are_left_out():
    far = RelativePose("x", "y", 0.0, 0.0, np.zeros(3), np.eye(3), 0.5, "gpc:lidar2d")
    res = consensus([_pair("a", "b"), far], anchor="a")
    assert set(res.T_anchor_agent) == {"a", "b"} and len(res.relative) == 1
