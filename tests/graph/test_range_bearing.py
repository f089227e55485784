"""Range-bearing factors: analytic Jacobians vs finite differences, and FleetGraph behaviour."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from graph_scenarios import make_scenario, square_controls

from graph import factors, range_bearing
from graph.config import GraphConfig
from graph.fleet_graph import FleetGraph

LANDMARKS_XY_M = np.array([[4.0, 1.0], [-1.0, 4.0], [2.0, -3.0], [5.0, 5.0]])
SIGMA_RANGE_M, SIGMA_BEARING_RAD = 0.05, 0.01


def _random_pose(rng: np.random.Generator) -> gtsam.Pose2:
    x, y = rng.uniform(-3, 3, 2)
    return gtsam.Pose2(float(x), float(y), float(rng.uniform(-np.pi, np.pi)))


def _numerical(f, pose: gtsam.Pose2, eps: float = 1e-6) -> np.ndarray:
    cols = []
    for i in range(3):
        d = np.zeros(3)
        d[i] = eps
        plus, minus = (
            f(pose.compose(gtsam.Pose2.Expmap(d))),
            f(pose.compose(gtsam.Pose2.Expmap(-d))),
        )
        diff = plus - minus
        diff[1] = range_bearing.wrap(diff[1])
        cols.append(diff / (2 * eps))
    return np.column_stack(cols)


@pytest.mark.parametrize("seed", range(5))
def test_landmark_jacobian_matches_finite_differences(seed: int) -> None:
    rng = np.random.default_rng(seed)
    pose, landmark = _random_pose(rng), rng.uniform(-5, 5, 2)
    _, jac, _ = range_bearing.predict(pose, landmark)
    numerical = _numerical(lambda p: range_bearing.predict(p, landmark)[0], pose)
    np.testing.assert_allclose(jac, numerical, atol=1e-6)


@pytest.mark.parametrize("seed", range(5))
def test_between_jacobians_match_finite_differences(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    a, b = _random_pose(rng), _random_pose(rng)
    _, jac_a, jac_b = range_bearing.predict_between(a, b)
    num_a = _numerical(lambda p: range_bearing.predict_between(p, b)[0], a)
    num_b = _numerical(lambda p: range_bearing.predict_between(a, p)[0], b)
    np.testing.assert_allclose(jac_a, num_a, atol=1e-6)
    np.testing.assert_allclose(jac_b, num_b, atol=1e-6)


def test_factors_match_the_analytic_jacobians_and_wrap_the_bearing() -> None:
    a, b = gtsam.Pose2(1.0, 2.0, 0.3), gtsam.Pose2(-2.0, 2.1, -1.0)  # b almost behind a
    values = gtsam.Values()
    values.insert(1, a)
    values.insert(2, b)
    z, jac_a, jac_b = range_bearing.predict_between(a, b)
    between = factors.range_bearing_factor(
        1,
        2,
        z[0] + 0.1,
        z[1] + 2 * np.pi - 0.02,
        sigma_range_m=SIGMA_RANGE_M,
        sigma_bearing_rad=SIGMA_BEARING_RAD,
    )
    # gtsam's BearingRangeFactorPose2: error (bearing, range), the rows of ours swapped
    np.testing.assert_allclose(between.unwhitenedError(values), [0.02, -0.1], atol=1e-9)
    linear = between.linearize(values)
    white = np.diag([1 / SIGMA_BEARING_RAD, 1 / SIGMA_RANGE_M])
    stacked, _ = linear.jacobian()  # (2, 6): whitened [d/d a, d/d b], keys in factor order
    np.testing.assert_allclose(stacked, white @ np.hstack([jac_a, jac_b])[::-1], atol=1e-9)
    landmark = np.array([3.0, -1.0])
    z, jac, _ = range_bearing.predict(a, landmark)
    unary = factors.landmark_range_bearing_factor(
        1, landmark, z[0], z[1], sigma_range_m=SIGMA_RANGE_M, sigma_bearing_rad=SIGMA_BEARING_RAD
    )
    np.testing.assert_allclose(unary.unwhitenedError(values), [0.0, 0.0], atol=1e-12)


def _observe(pose: np.ndarray, target_xy: np.ndarray) -> tuple[float, float]:
    z, _, _ = range_bearing.predict(gtsam.Pose2(*pose), target_xy)
    return float(z[0]), float(z[1])


def _feed_landmarks(graph: FleetGraph, scenario, odom_sigmas, agents, t: int) -> list[str]:
    outcomes = []
    for agent_id in agents:
        for landmark in LANDMARKS_XY_M[t % 2 :: 2]:
            r, b = _observe(scenario.truth[agent_id][t], landmark)
            outcomes.append(
                graph.add_landmark_range_bearing(
                    agent_id,
                    float(scenario.stamps_s[t]),
                    landmark,
                    r,
                    b,
                    sigma_range_m=SIGMA_RANGE_M,
                    sigma_bearing_rad=SIGMA_BEARING_RAD,
                )
            )
    return outcomes


def _odometry(graph: FleetGraph, scenario, t: int, cov: np.ndarray) -> None:
    for agent_id in scenario.truth:
        graph.add_odometry(
            agent_id, float(scenario.stamps_s[t]), scenario.deltas[agent_id][t - 1], cov
        )


def test_landmarks_merge_an_unknown_start_and_hold_it(two_agent_square, noisy_odometry) -> None:
    sc = two_agent_square
    graph = FleetGraph(GraphConfig())
    graph.add_agent("a", sc.truth["a"][0])
    graph.add_agent("b")  # unknown start: its own frame
    cov = np.diag(noisy_odometry**2)
    outcomes = []
    for t in range(1, len(sc.stamps_s), 5):
        for k in range(t - 4 if t > 4 else 1, t + 1):
            _odometry(graph, sc, k, cov)
        outcomes += _feed_landmarks(graph, sc, noisy_odometry, ["a", "b"], t)
        graph.update()
    assert "merged" in outcomes and "rejected" not in outcomes
    est = graph.latest_estimates()
    assert est["b"].merge_state == "merged"
    for agent_id in ("a", "b"):
        np.testing.assert_allclose(est[agent_id].xyt[:2], sc.truth[agent_id][-1][:2], atol=1e-3)
    assert graph.counts()["landmark_range_bearing"] > 20


def _a_known_b_observed(
    sc, observer: str, target: str, odom_sigmas: np.ndarray
) -> tuple[FleetGraph, list[str]]:
    """a starts known, b unknown; odometry for both and, every 4th step, a noise-free
    range-bearing from `observer` to `target`. The graph and the range-bearings' outcomes."""
    graph = FleetGraph(GraphConfig(range_min_interval_s=0.0))
    graph.add_agent("a", sc.truth["a"][0])
    graph.add_agent("b")
    cov = np.diag(odom_sigmas**2)
    outcomes = []
    for t in range(1, len(sc.stamps_s)):
        _odometry(graph, sc, t, cov)
        if t % 4 == 0:
            r, b = _observe(sc.truth[observer][t], sc.truth[target][t][:2])
            outcomes.append(
                graph.add_range_bearing(
                    observer,
                    target,
                    float(sc.stamps_s[t]),
                    r,
                    b,
                    sigma_range_m=SIGMA_RANGE_M,
                    sigma_bearing_rad=SIGMA_BEARING_RAD,
                )
            )
        graph.update()
    return graph, outcomes


def test_robot_to_robot_range_bearing_merges_and_gates(square_and_arc, noisy_odometry) -> None:
    sc = square_and_arc
    graph, outcomes = _a_known_b_observed(sc, "a", "b", noisy_odometry)
    assert outcomes.count("merged") == 1 and outcomes[-1] == "committed"
    est = graph.latest_estimates()
    assert est["b"].frame == "world"
    np.testing.assert_allclose(est["b"].xyt, sc.truth["b"][-1], atol=2e-3)
    # a wrong bearing (90 degrees off) is gated out once both share a frame
    t = len(sc.stamps_s) - 1
    r, b = _observe(sc.truth["a"][t], sc.truth["b"][t][:2])
    wild = graph.add_range_bearing(
        "a",
        "b",
        float(sc.stamps_s[t]),
        r,
        b + np.pi / 2,
        sigma_range_m=SIGMA_RANGE_M,
        sigma_bearing_rad=SIGMA_BEARING_RAD,
    )
    assert wild == "rejected" and graph.rejections[-1].kind == "range_bearing"


@pytest.mark.parametrize("world_offset_m", [0.0, 300.0])
@pytest.mark.parametrize("observer", ["a", "b"])
def test_a_range_bearing_merge_gates_the_moved_frame_whichever_agent_observes(
    observer: str, world_offset_m: float, noisy_odometry
) -> None:
    """The merge's sigma is taken where the moved frame's agents are, so neither which end
    observes nor where the world's origin lies decides it: with b (unknown frame) observing a
    (the world), the moved frame is b's, and a far world origin must not inflate the gate (it
    did until session 13, when the sigma was taken at the world's origin in b's frame)."""
    starts = {
        "a": np.array([world_offset_m, -0.4 * world_offset_m, 0.0]),
        "b": np.array([world_offset_m + 0.5, -0.4 * world_offset_m + 3.0, 0.3]),
    }
    square = square_controls()
    sc = make_scenario(starts, {"a": square, "b": [(0.8, 0.35)] * len(square)})
    target = "b" if observer == "a" else "a"
    graph, outcomes = _a_known_b_observed(sc, observer, target, noisy_odometry)
    assert outcomes.count("merged") == 1
    est = graph.latest_estimates()["b"]
    assert est.frame == "world"
    np.testing.assert_allclose(est.xyt, sc.truth["b"][-1], atol=2e-3)
