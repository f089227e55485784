"""`cora:NAME` and `murp`: counts, units, time order, truth, and a dead-reckoning replay."""

from __future__ import annotations

import numpy as np
import pytest

from api.errors import DatasetError
from gpc_server.config import GPCConfig
from gpc_server.datasets import load_dataset
from gpc_server.datasets.cora import parse_pyfg
from gpc_server.replay import replay
from gpc_server.runlog import RunLog

PYFG = """VERTEX_SE2 10.0 A0 0.0 0.0 0.0
VERTEX_SE2 10.0 B0 3.0 4.0 0.0
VERTEX_SE2 10.5 A1 1.0 0.0 0.0
VERTEX_SE2 10.5 B1 3.0 5.0 0.0
VERTEX_XY L0 1.0 1.0
EDGE_SE2 10.5 A0 A1 1.0 0.0 0.0 0.01 0.0 0.0 0.01 0.0 0.0001
EDGE_SE2 10.5 B0 B1 1.0 0.0 0.0 0.01 0.0 0.0 0.01 0.0 0.0001
EDGE_RANGE 10.0 A0 B0 5.0 0.04
EDGE_RANGE 10.5 A1 L0 1.0 0.04
"""


def _stamps_ordered(run: RunLog) -> bool:
    return bool(np.all(np.diff([p.stamp_s for p in run.packets]) >= 0))


def test_pyfg_parser_on_a_tiny_graph() -> None:
    g = parse_pyfg(PYFG.splitlines())
    assert sorted(g.truth) == ["A", "B"]
    assert g.landmarks_xy_m == {"L0": (1.0, 1.0)}
    np.testing.assert_allclose(g.odometry["A"][1][1], [0.1, 0.1, 0.01])  # sqrt of the covariance
    assert g.ranges == [("A", 0, "B", 0, 5.0, 0.2), ("A", 1, "L0", None, 1.0, 0.2)]


@pytest.fixture(scope="module")
def tiers_slice(data_cfg: GPCConfig) -> RunLog:
    return load_dataset("cora:tiers,count=300", data_cfg)


def test_tiers_counts_units_and_order(tiers_slice: RunLog) -> None:
    run = tiers_slice
    assert [a.agent_id for a in run.header.agents] == ["A", "B", "C", "D"]
    assert len(run.packets) == 4 * 300 and len(run.truth) == 4 * 300
    assert _stamps_ordered(run)
    assert run.packets[-1].stamp_s == pytest.approx(300 * 0.05, rel=0.35)  # ~20 Hz poses
    ranges = [r for p in run.packets for r in p.ranges]
    anchors = [r for p in run.packets for r in p.landmark_ranges]
    assert len(ranges) > 100 and len(anchors) > 50
    assert {r.landmark_id for r in anchors} == {"L0"}
    assert all(0.0 < r.range_m < 20.0 for r in ranges)  # metres in a lab
    assert all(0.02 < (r.sigma_m or 0.0) < 0.06 for r in ranges)  # sqrt of the variance


def test_tiers_first_pose_is_the_truth_and_ranges_fit_it(tiers_slice: RunLog) -> None:
    truth = tiers_slice.truth_trajectories()
    for spec in tiers_slice.header.agents:
        assert spec.start_pose is not None
        start = [spec.start_pose.x, spec.start_pose.y, spec.start_pose.theta]
        np.testing.assert_allclose(truth[spec.agent_id].xyt[0], start, atol=1e-9)
    errors = []
    for p in tiers_slice.packets:
        k = int(np.searchsorted(truth[p.agent_id].stamps_s, p.stamp_s))
        for r in p.ranges:
            d = truth[p.agent_id].xyt[k, :2] - truth[r.to_agent].xyt[k, :2]
            errors.append(r.range_m - np.hypot(*d))
    assert 1.4826 * np.median(np.abs(errors)) < 0.1


def test_cora_dead_reckoning_replay_and_errors(tiers_slice: RunLog, data_cfg: GPCConfig) -> None:
    res = replay(tiers_slice, "dead-reckoning", data_cfg).to_json()
    assert res["n_poses"] == 1200 and res["rmse_m"] < 0.5
    plaza = load_dataset("cora:plaza2,count=200", data_cfg)
    assert [a.agent_id for a in plaza.header.agents] == ["A"]
    assert len(plaza.header.meta.landmarks_xy_m or {}) == 4
    with pytest.raises(DatasetError, match="unknown graph"):
        load_dataset("cora:nowhere", data_cfg)


def test_single_drone_is_projected_to_the_plane(data_cfg: GPCConfig) -> None:
    run = load_dataset("cora:single_drone,count=100", data_cfg)
    assert len(run.packets) == 100
    anchors = [r for p in run.packets for r in p.landmark_ranges]
    assert len(anchors) == 100
    assert all(r.range_m < 6.0 for r in anchors)


@pytest.fixture(scope="module")
def murp_run(data_cfg: GPCConfig) -> RunLog:
    return load_dataset("murp", data_cfg)


def test_murp_counts_truth_and_ranges(murp_run: RunLog) -> None:
    run = murp_run
    assert [a.agent_id for a in run.header.agents] == ["agent1", "agent2", "agent3"]
    assert len(run.packets) == 3 * 211 and _stamps_ordered(run)
    assert run.packets[-1].stamp_s == 210.0
    truth = run.truth_trajectories()
    errors = []
    for p in run.packets:
        k = int(p.stamp_s)
        for r in p.ranges:
            d = truth[p.agent_id].xyt[k, :2] - truth[r.to_agent].xyt[k, :2]
            errors.append(r.range_m - np.hypot(*d))
    assert len(errors) == 3 * 211
    assert abs(np.median(errors)) < 0.15 and np.std(errors) < 0.4
    start = run.header.agents[0].start_pose
    assert start is not None and truth["agent1"].xyt[0, 0] == start.x


def test_murp_is_seeded_and_replays(murp_run: RunLog, data_cfg: GPCConfig) -> None:
    again = load_dataset("murp:16,seed=0", data_cfg)
    assert again.packets == murp_run.packets
    other = load_dataset("murp:16,seed=1", data_cfg)
    assert other.packets != murp_run.packets
    res = replay(murp_run, "dead-reckoning", data_cfg).to_json()
    assert res["n_poses"] == 3 * 211 and 0.05 < res["rmse_m"] < 10.0
