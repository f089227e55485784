"""laser-slam across unmerged frames (split logs): the verified merge of place matches, the
repeatable ICP fit, and a split slice of the Intel log merged and scored."""

from __future__ import annotations

import dataclasses
import itertools
from pathlib import Path

import numpy as np
import pytest

from api.schemas import AgentSpec, Lidar2DParams, MeasurementPacket, Odometry
from gpc_server import se2
from gpc_server.config import GPCConfig
from gpc_server.lidar_odometry import POSE_QUANTUM, repeatable_match
from gpc_server.methods.graph_method import (
    GraphEstimator,
    _max_clique,
    verified_clique,
)
from gpc_server.runlog import RunMeta
from graph.types import RelativePoseMeasurement

REAL = Path(__file__).resolve().parents[2] / "shared" / "data"


def _consistent(groups: list[list[int]], n: int) -> np.ndarray:
    ok = np.eye(n, dtype=bool)
    for g in groups:
        for i, j in itertools.product(g, g):
            ok[i, j] = True
    return ok


def test_max_clique_is_a_largest_clique() -> None:
    rng = np.random.default_rng(5)
    for _ in range(200):
        n = int(rng.integers(1, 9))
        ok = rng.random((n, n)) < rng.random()
        ok = ok | ok.T | np.eye(n, dtype=bool)
        largest = max(
            k
            for k in range(1, n + 1)
            for c in itertools.combinations(range(n), k)
            if ok[np.ix_(c, c)].all()
        )
        clique = _max_clique(ok)
        assert len(clique) == largest and ok[np.ix_(clique, clique)].all()


def test_a_rival_set_as_large_as_the_best_defers_the_merge() -> None:
    # two correct matches agree, two flipped ones agree with each other: no merge
    assert verified_clique(_consistent([[0, 1], [2, 3]], 4), need=2) is None
    # a third correct one breaks the tie
    assert verified_clique(_consistent([[0, 1, 4], [2, 3]], 5), need=2) == [0, 1, 4]
    # a lone disagreeing match is no rival for two that agree
    assert verified_clique(_consistent([[0, 2]], 3), need=2) == [0, 2]
    assert verified_clique(_consistent([], 3), need=2) is None


def _two_agents_in_unknown_frames() -> GraphEstimator:
    """Agents a and b, no start poses, 60 packets each of 0.1 m straight ahead (odometry)."""
    sensor = Lidar2DParams(num_beams=8)
    est = GraphEstimator(RunMeta(dataset="test"), GPCConfig(), use_ranges=False)
    for agent in ("a", "b"):
        est.add_agent(AgentSpec(agent_id=agent, sensor=sensor))
    for k in range(60):
        for agent in ("a", "b"):
            odo = Odometry(dx_m=0.1, dy_m=0.0, dtheta_rad=0.0) if k else None
            est.ingest(MeasurementPacket(agent_id=agent, seq=k, stamp_s=0.1 * k, odometry=odo))
    est.trajectories()  # apply every stamp
    return est


def _place(stamp_a: float, stamp_b: float, T_ab: np.ndarray) -> RelativePoseMeasurement:
    return RelativePoseMeasurement(
        agent_a="a",
        agent_b="b",
        stamp_a_s=stamp_a,
        stamp_b_s=stamp_b,
        T_a_b_xyt=T_ab,
        cov_xyt=np.diag([0.02**2, 0.02**2, 0.005**2]),
        confidence=0.8,
        provenance="scan-context+icp",
    )


def test_two_agreeing_flips_do_not_merge_frames_and_the_correct_set_does() -> None:
    """Split Intel: two 180-degree flips that agreed with each other merged agent r1 wrongly
    (2.04 m relation error) under the greedy newest-first check; the correct pair waited."""
    est = _two_agents_in_unknown_frames()
    true_b_in_a = np.array([2.0, 1.0, 0.5])  # frame of b in frame of a
    flipped = np.array([3.0, 0.5, 0.5 + np.pi])  # a wrong one, turned half round

    def seen(b_in_a: np.ndarray, sa: float, sb: float) -> np.ndarray:
        pose_a, pose_b = np.array([sa, 0.0, 0.0]), np.array([sb, 0.0, 0.0])  # 1 m/s along x
        return se2.between(pose_a, se2.compose(b_in_a, pose_b))

    def truth(sa: float, sb: float) -> np.ndarray:
        return seen(true_b_in_a, sa, sb)

    def flip(sa: float, sb: float) -> np.ndarray:
        return seen(flipped, sa, sb)

    est._places = [_place(1.0, 2.0, truth(1.0, 2.0)), _place(4.0, 3.0, truth(4.0, 3.0))]
    est._places += [_place(2.0, 5.0, flip(2.0, 5.0)), _place(5.0, 5.5, flip(5.0, 5.5))]
    est._verify_places()
    assert est._graph.counts().get("merges", 0) == 0
    est._places.append(_place(3.0, 1.0, truth(3.0, 1.0)))
    est._verify_places()
    assert est._graph.counts()["merges"] == 1
    a, b = est._graph.latest_estimates()["a"], est._graph.latest_estimates()["b"]
    assert a.frame == b.frame
    got = se2.between(a.xyt, b.xyt)  # both at 5.9 s, 5.9 m along their own x axes
    want = se2.between(np.array([5.9, 0, 0]), se2.compose(true_b_in_a, np.array([5.9, 0, 0])))
    np.testing.assert_allclose(got, want, atol=0.02)
    # the flips now share a frame: the ordinary gate refuses them
    assert est.stats()["counts"]["relative_pose_rejected"] == 2


def test_repeatable_match_rounds_the_fit() -> None:
    rng = np.random.default_rng(2)
    wall = np.c_[np.linspace(-3, 3, 120), np.full(120, 2.0)]
    side = np.c_[np.full(80, 3.0), np.linspace(-2, 2, 80)]
    target = np.r_[wall, side] + rng.normal(0, 0.005, (200, 2))
    T = np.array([0.05, -0.03, 0.02])
    c, s = np.cos(T[2]), np.sin(T[2])
    source = (target - T[:2]) @ np.array([[c, -s], [s, c]])  # target seen from pose T
    res = repeatable_match(source, target, initial_xyt=np.zeros(3))
    assert res.accepted
    np.testing.assert_allclose(res.T_target_source_xyt, T, atol=0.01)
    steps = res.T_target_source_xyt / POSE_QUANTUM
    np.testing.assert_array_equal(steps, np.round(steps))
    mantissa, _ = np.frexp(res.cov_xyt)
    np.testing.assert_array_equal(mantissa * 2.0**30, np.round(mantissa * 2.0**30))


@pytest.mark.slow
@pytest.mark.skipif(not (REAL / "intel").is_dir(), reason="no Intel log in the data directory")
def test_laser_slam_merges_a_split_slice_of_intel_and_scores_every_relation() -> None:
    """The first 3000 scans of Intel as two agents in unknown frames: laser-slam merges them
    through place matches and every relation inside the slice is scored, below 0.05 m."""
    from gpc_server.datasets.carmen import (
        load_carmen_log,
        load_carmen_relations,
        scan_keys,
        to_run_log,
    )
    from gpc_server.evaluation.relations import relation_errors
    from gpc_server.methods import run_method

    cfg = GPCConfig(data_dir=REAL)
    full = load_carmen_log("intel", cfg)
    rel = load_carmen_relations("intel", cfg, full)
    n = 3000
    log = dataclasses.replace(
        full,
        scan_stamps_s=full.scan_stamps_s[:n],
        ranges_m=full.ranges_m[:n],
        odom_xyt=full.odom_xyt[:n],
    )
    inside = (rel.index_a < n) & (rel.index_b < n)
    res = run_method("laser-slam", to_run_log(log, split=2), cfg)
    e = relation_errors(
        res.estimates,
        scan_keys(log, 2),
        rel.index_a[inside],
        rel.index_b[inside],
        rel.T_a_b[inside],
    )
    assert res.stats["counts"]["merges"] == 1
    assert len(set(res.stats["frames"].values())) == 1
    assert e.unscored == 0 and len(e.trans_err_m) == inside.sum()
    assert float(e.trans_err_m.mean()) < 0.05
