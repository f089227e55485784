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
    _ScanKeyframe,
    verified_clique,
)
from gpc_server.runlog import RunMeta
from graph.scan_matching import ScanMatch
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


def _one_agent_driving_straight(verify_sigma_m: float | None = 0.3) -> GraphEstimator:
    """Agent a, 100 packets of 0.1 m straight ahead along x (odometry, so truth = odometry)."""
    cfg = GPCConfig()
    cfg = cfg.model_copy(
        update={
            "fusion": cfg.fusion.model_copy(
                update={"icp_loop_verify_sigma_m": verify_sigma_m, "batch_rejected_loops": True}
            )
        }
    )
    est = GraphEstimator(RunMeta(dataset="test"), cfg, use_ranges=False)
    est.add_agent(AgentSpec(agent_id="a", sensor=Lidar2DParams(num_beams=8)))
    for k in range(100):
        odo = Odometry(dx_m=0.1, dy_m=0.0, dtheta_rad=0.0) if k else None
        est.ingest(MeasurementPacket(agent_id="a", seq=k, stamp_s=0.1 * k, odometry=odo))
    est.trajectories()  # apply every stamp
    return est


def _stored(est: GraphEstimator, stamp_s: float) -> _ScanKeyframe:
    """A stored scan keyframe of agent a at its true pose."""
    kf = _ScanKeyframe("a", stamp_s, np.zeros((0, 2)), np.array([stamp_s, 0.0, 0.0]))
    est._scans.append(kf)
    return kf


def _on_a_stretch(est: GraphEstimator, since_s: float, sigma_m: float) -> None:
    """Agent a has been on odometry alone since `since_s`, now sigma_m off (1-sigma)."""
    log = est._agents["a"]
    log.stretch_start_s, log.drift_cov = since_s, np.diag([sigma_m**2, sigma_m**2, 1e-4])


def _fit(T: np.ndarray, fitness: float = 0.8) -> ScanMatch:
    return ScanMatch(T, np.diag([1e-6, 1e-6, 1e-7]), fitness, 0.01, 100, True)


def _true_fit(old: _ScanKeyframe, new: _ScanKeyframe, fitness: float = 0.8) -> ScanMatch:
    return _fit(se2.between(old.xyt_at_store, new.xyt_at_store), fitness)  # poses are the truth


def test_a_loop_after_a_long_odometry_stretch_waits_for_a_consistent_second_one() -> None:
    """Split Intel agent r3 came back from 40 s alone 1.6 m off; wrong fits near its wrong
    estimate passed the gate and bent it. A loop back into the map from a stretch on odometry
    alone longer than ICP's reach (0.3 m, 1-sigma) is no evidence alone: it waits (and Scan
    Context is tried) until a second loop agrees with it; then both are committed and the
    stretch restarts."""
    est = _one_agent_driving_straight()
    old1, old2, new1, new2 = (_stored(est, s) for s in (1.0, 1.5, 8.0, 8.5))
    _on_a_stretch(est, 5.0, 0.5)
    assert est._lost("a")
    assert not est._add_icp_match(old1, new1, _true_fit(old1, new1), provenance="icp")
    counts = est.stats()["counts"]
    assert counts.get("relative_pose_committed", 0) == 0 and counts["loop_uncertain_buffered"] == 1
    assert not est._add_icp_match(old2, new2, _true_fit(old2, new2), provenance="icp")
    counts = est.stats()["counts"]
    assert counts["loop_verifications"] == 1 and counts["relative_pose_committed"] == 2
    assert not est._loops["a"] and not est._lost("a")
    assert est._agents["a"].stretch_start_s == 8.5


def test_uncertain_loops_that_disagree_stay_out_and_reach_only_the_final_batch() -> None:
    est = _one_agent_driving_straight()
    old1, old2, new1, new2 = (_stored(est, s) for s in (1.0, 1.5, 8.0, 8.5))
    _on_a_stretch(est, 5.0, 0.5)
    off = np.array([0.0, 1.0, 0.0])  # a fit 1 m beside the truth, another 1 m the other way
    T1 = se2.compose(se2.between(old1.xyt_at_store, new1.xyt_at_store), off)
    T2 = se2.compose(se2.between(old2.xyt_at_store, new2.xyt_at_store), -off)
    est._add_icp_match(old1, new1, _fit(T1), provenance="icp")
    est._add_icp_match(old2, new2, _fit(T2), provenance="icp")
    # a low-fitness uncertain fit is refused at once (final batch only)
    est._add_icp_match(old1, new2, _fit(T1, fitness=0.55), provenance="icp")
    counts = est.stats()["counts"]
    assert counts.get("relative_pose_committed", 0) == 0
    assert counts["loop_verifications_deferred"] >= 1 and counts["loop_uncertain_low_fitness"] == 1
    assert len(est._rejected) == 1 and est._lost("a")
    est.trajectories()  # read-out: the two waiting ones go to the final batch as well
    assert len(est._rejected) == 3 and not est._loops["a"]


def test_loops_from_a_short_stretch_or_inside_it_go_straight_to_the_gate() -> None:
    for verify in (0.3, None):
        est = _one_agent_driving_straight(verify)
        old, new = _stored(est, 1.0), _stored(est, 8.0)
        _on_a_stretch(est, 5.0, 0.1)
        assert est._add_icp_match(old, new, _true_fit(old, new), provenance="icp")
        assert est.stats()["counts"]["relative_pose_committed"] == 1
    # both ends on the stretch: the odometry between them (1 s of it) is what counts
    est = _one_agent_driving_straight()
    old, new = _stored(est, 7.0), _stored(est, 8.0)
    _on_a_stretch(est, 5.0, 0.5)
    assert est._add_icp_match(old, new, _true_fit(old, new), provenance="icp")
    assert est._agents["a"].stretch_start_s == 5.0  # a loop inside the stretch: still lost
    est = _one_agent_driving_straight(None)  # verification off: a loop back from far too
    old, new = _stored(est, 1.0), _stored(est, 8.0)
    _on_a_stretch(est, 5.0, 0.5)
    assert est._add_icp_match(old, new, _true_fit(old, new), provenance="icp")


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


_SCAN_ODOMETRY_DIGEST = """
import hashlib, sys
import numpy as np
from pathlib import Path
from gpc_server import se2
from gpc_server.config import GPCConfig
from gpc_server.datasets.carmen import INTEL_ODOMETRY_NOISE, load_carmen_log
from gpc_server.lidar_odometry import ScanOdometry
from gpc_server.odometry import odometry_increment
from api.schemas import Odometry

log = load_carmen_log("intel", GPCConfig(data_dir=Path(sys.argv[1])))
digests = []
for _ in range(2):
    odo, out = ScanOdometry(log.sensor), []
    for k in range(int(sys.argv[2])):
        wheel = None
        if k:
            d = se2.between(log.odom_xyt[k - 1], log.odom_xyt[k])
            o = Odometry(dx_m=float(d[0]), dy_m=float(d[1]), dtheta_rad=float(d[2]))
            wheel, _ = odometry_increment(o, INTEL_ODOMETRY_NOISE)
        step = odo.register(log.ranges_m[k], wheel)
        out.append(np.zeros(3) if step is None else step[0])
    digests.append(hashlib.sha1(np.array(out).tobytes()).hexdigest())
print(*digests, odo.fallbacks)
"""


@pytest.mark.slow
@pytest.mark.skipif(not (REAL / "intel").is_dir(), reason="no Intel log in the data directory")
def test_scan_odometry_is_bit_identical_run_to_run_and_on_one_or_two_threads() -> None:
    """The Intel runs repeat only if every scan-odometry increment does: open3d's ICP sums in
    a varying order (raw fits differ by ~1e-17 between runs and thread counts), which
    `repeatable_match` rounds away. 150 scans, twice in one process, on 1 and on 2 threads."""
    import os
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    outputs = []
    for threads in ("1", "2"):
        env = {**os.environ, "OMP_NUM_THREADS": threads}
        done = subprocess.run(
            [sys.executable, "-c", _SCAN_ODOMETRY_DIGEST, str(REAL), "150"],
            cwd=root,
            env=env,
            capture_output=True,
            text=True,
            timeout=300,
            check=True,
        )
        outputs.append(done.stdout.split())
    (a1, b1, fallbacks), (a2, b2, _) = outputs
    assert a1 == b1 == a2 == b2
    assert int(fallbacks) < 10  # ICP, not the wheels, gave the increments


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
