"""The per-packet fast paths of FleetGraph change nothing but the time they take.

Thinned ranges are decided before anything else and journaled inline, an update with nothing
new is skipped (and not journaled), and a keyframe's initial guess reuses the estimate read since
the last iSAM2 update (`FleetGraph._estimate`). Each is checked against what it replaces.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from graph_scenarios import Scenario, feed

from api.errors import GraphError
from graph import odometry_chain as oc
from graph.fleet_graph import FleetGraph

SIGMAS = np.array([0.02, 0.02, 0.01])


def _fed(scenario: Scenario, *, readouts: bool, memo: bool = True) -> FleetGraph:
    graph = FleetGraph()
    if not memo:  # every estimate read from iSAM2 itself, as before the memo existed
        graph._estimate = graph._isam.calculateEstimatePose2  # type: ignore[method-assign]
    for agent_id, truth in scenario.truth.items():
        graph.add_agent(agent_id, truth[0])
    rng = np.random.default_rng(7)
    for t in range(1, len(scenario.stamps_s)):
        feed(graph, _one_step(scenario, t), odom_sigmas=SIGMAS, range_sigma_m=0.05, rng=rng)
        if readouts:
            graph.latest_estimates()
    return graph


def _one_step(scenario: Scenario, t: int) -> Scenario:
    """The scenario cut to stamps t-1..t, so `feed` sends exactly stamp t."""
    return Scenario(
        stamps_s=scenario.stamps_s[t - 1 : t + 1],
        truth={a: x[t - 1 : t + 1] for a, x in scenario.truth.items()},
        deltas={a: d[t - 1 : t] for a, d in scenario.deltas.items()},
    )


def _keyframe_poses(graph: FleetGraph) -> dict[str, np.ndarray]:
    return {a: graph.trajectory(a).xyt for a in ("a", "b")}


@pytest.mark.parametrize("readouts", [True, False])
def test_the_estimate_memo_leaves_every_estimate_bit_for_bit_equal(
    two_agent_square: Scenario, readouts: bool
) -> None:
    with_memo = _fed(two_agent_square, readouts=readouts)
    without = _fed(two_agent_square, readouts=readouts, memo=False)
    got, want = _keyframe_poses(with_memo), _keyframe_poses(without)
    for agent_id in got:
        np.testing.assert_array_equal(got[agent_id], want[agent_id])
    assert with_memo.counts() == without.counts()


def test_the_memo_is_emptied_by_an_update_and_follows_a_swapped_isam() -> None:
    graph = FleetGraph()
    graph.add_agent("a", np.zeros(3))
    cov = np.diag([1e-4, 1e-4, 1e-4])
    graph.add_odometry("a", 0.1, np.array([1.0, 0.0, 0.0]), cov)  # closes a keyframe
    graph.update()
    key = graph.keyframe_keys("a")[-1]
    first = graph._estimate(key)
    assert graph._estimate(key) is first  # read once between updates
    graph.add_odometry("a", 0.2, np.array([1.0, 0.0, 0.0]), cov)
    graph.update()
    assert graph._estimate(key) is not first
    fresh = graph._isam.calculateEstimatePose2(key)
    assert graph._estimate(key).equals(fresh, 0.0)
    graph._isam = graph._new_isam()  # as a rebase or a merge does: the memo is not reused
    with pytest.raises(IndexError):
        graph._estimate(key)  # the fresh iSAM2 has no such key, and the memo does not answer


def test_thinned_ranges_are_journaled_and_replay_to_the_same_counts(
    two_agent_square: Scenario,
) -> None:
    graph = _fed(two_agent_square, readouts=True)
    journal = graph.journal()
    thinned = graph.counts()["ranges_thinned"]
    assert thinned > 0
    assert sum(e[0] == "add_range" for e in journal) == thinned + graph.counts()["ranges"]
    rebuilt = FleetGraph.from_journal(journal)
    assert rebuilt.counts() == graph.counts()
    for agent_id, xyt in _keyframe_poses(graph).items():
        np.testing.assert_array_equal(rebuilt.trajectory(agent_id).xyt, xyt)


def test_a_thinned_range_still_refuses_unknown_agents_and_self_ranges() -> None:
    graph = FleetGraph()
    graph.add_agent("a", np.zeros(3))
    with pytest.raises(GraphError):
        graph.add_range("a", "ghost", 0.0, 1.0)
    with pytest.raises(Exception, match="to itself"):
        graph.add_range("a", "a", 0.0, 1.0)


def test_an_update_with_nothing_new_is_not_journaled() -> None:
    graph = FleetGraph()
    graph.add_agent("a", np.zeros(3))
    graph.update()  # the prior: journaled
    graph.update()  # nothing new: skipped
    graph.add_odometry("a", 0.1, np.array([0.01, 0.0, 0.0]), np.eye(3) * 1e-4)  # no keyframe
    graph.update()  # nothing new for iSAM2 either
    assert [e[0] for e in graph.journal()] == ["add_agent", "update", "add_odometry"]


def test_compose_arrays_takes_any_array_that_reshapes_to_three_and_three_by_three() -> None:
    rng = np.random.default_rng(3)
    delta, a = rng.normal(size=3), rng.normal(size=(3, 3))
    cov = a @ a.T
    T = oc.from_arrays(rng.normal(size=3), np.eye(3) * 1e-2)
    want = oc.compose(T, delta.tolist(), cov.tolist())
    assert oc.compose_arrays(T, delta, cov) == want
    assert oc.compose_arrays(T, delta.reshape(3, 1), cov.reshape(9)) == want
    assert oc.compose_arrays(T, list(delta), cov.tolist()) == want
    with pytest.raises(ValueError, match="3x3"):
        oc.compose_arrays(T, delta, np.eye(2))
    # and it is Pose2.compose
    pose = gtsam.Pose2(*T[:3]).compose(gtsam.Pose2(*delta))
    np.testing.assert_allclose(want[:3], [pose.x(), pose.y(), pose.theta()], atol=1e-12)
