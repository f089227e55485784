import numpy as np
from graph_scenarios import Scenario, feed

from graph.fleet_graph import FleetGraph
from graph.types import WORLD_FRAME

BEACONS_XY_M = np.array([[-2.0, -2.0], [4.0, -2.0], [4.0, 5.0], [-2.0, 5.0]])


def _rssi_dbm(xy: np.ndarray, beacon: np.ndarray) -> float:
    return -40.0 - 10 * 2.0 * np.log10(np.linalg.norm(xy - beacon))


def test_absolute_pose_merges_an_unmerged_agent(two_agent_square: Scenario) -> None:
    graph = FleetGraph()
    graph.add_agent("a", two_agent_square.truth["a"][0])
    graph.add_agent("b")
    feed(graph, two_agent_square, odom_sigmas=np.array([0.01, 0.01, 0.01]), range_sigma_m=0.05)
    truth_b = two_agent_square.truth["b"][-1]
    stamp_s = float(two_agent_square.stamps_s[-1])
    assert graph.add_absolute_pose("b", stamp_s, truth_b, np.diag([1e-4, 1e-4, 1e-5])) == "merged"
    estimate = graph.latest_estimates()["b"]
    assert estimate.frame == WORLD_FRAME and graph.merge_info("b").merged_by == ["absolute pose"]
    np.testing.assert_allclose(estimate.xyt[:2], truth_b[:2], atol=1e-3)
    wrong = truth_b + np.array([2.0, 0.0, 0.0])
    assert graph.add_absolute_pose("b", stamp_s, wrong, np.diag([1e-4, 1e-4, 1e-5])) == "rejected"
    assert graph.rejections[-1].kind == "absolute_pose"


def test_rssi_factors_shrink_the_covariance(
    two_agent_square: Scenario, noisy_odometry: np.ndarray
) -> None:
    with_radio, without = FleetGraph(), FleetGraph()
    for graph in (with_radio, without):
        graph.add_agent("a", two_agent_square.truth["a"][0])
        graph.add_agent("b", two_agent_square.truth["b"][0])
    for t in range(1, len(two_agent_square.stamps_s)):
        stamp_s = float(two_agent_square.stamps_s[t])
        for graph in (with_radio, without):
            for agent_id in ("a", "b"):
                delta = two_agent_square.deltas[agent_id][t - 1]
                graph.add_odometry(agent_id, stamp_s, delta, np.diag((3 * noisy_odometry) ** 2))
        if t % 10 == 0:
            xy = two_agent_square.truth["a"][t, :2]
            for beacon in BEACONS_XY_M:
                outcome = with_radio.add_rssi(
                    "a",
                    stamp_s,
                    beacon,
                    _rssi_dbm(xy, beacon),
                    sigma_db=0.5,
                    tx_power_dbm=-40.0,
                    path_loss_exponent=2.0,
                )
                assert outcome == "committed"
    radio, dead_reckoning = with_radio.latest_estimates()["a"], without.latest_estimates()["a"]
    np.testing.assert_allclose(radio.xyt, two_agent_square.truth["a"][-1], atol=1e-6)
    assert np.trace(radio.cov_xyt[:2, :2]) < 0.5 * np.trace(dead_reckoning.cov_xyt[:2, :2])
