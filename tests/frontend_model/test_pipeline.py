"""GPCFrontEnd, the graph hook: relative poses between agents from their scans, none for radio."""

from __future__ import annotations

import numpy as np
import pytest

from api.schemas import AgentSpec, RadioParams, Scan
from gpc_server.config import GPCConfig
from gpc_server.frontend.evaluation import pose_errors
from gpc_server.frontend.pipeline import GPCFrontEnd
from gpc_server.frontend.training_data import BENCH_SEEDS, sample_pairs, simulate_keyframes


@pytest.fixture(scope="module")
def overlapping_pairs():
    kf = simulate_keyframes("indoor", "lidar2d", BENCH_SEEDS.start + 600, agents=4, steps=300)
    return sample_pairs(kf, np.random.default_rng(1), positives=4)


def test_overlapping_keyframes_of_two_agents_give_true_relative_poses(overlapping_pairs):
    p = overlapping_pairs
    spec_a = AgentSpec(agent_id="a", sensor=p.sensor)
    spec_b = AgentSpec(agent_id="b", sensor=p.sensor)
    emitted, truths = [], []
    for i in range(len(p.overlap)):
        fe = GPCFrontEnd(GPCConfig())
        assert fe.observe("a", 0.0, Scan(kind="lidar2d", ranges_m=p.scans_a[i]), spec_a) == []
        out = fe.observe("b", 0.0, Scan(kind="lidar2d", ranges_m=p.scans_b[i]), spec_b)
        assert len(out) <= fe.settings.top_k
        for m in out:
            assert (m.agent_a, m.agent_b) == ("a", "b") and 0 <= m.confidence <= 1
            assert np.all(np.linalg.eigvalsh(m.cov_xyt) > 0)
            emitted.append(m.T_a_b_xyt)
            truths.append(p.T_a_b[i])
    assert len(emitted) >= 2
    trans, yaw = pose_errors(np.array(emitted), np.array(truths))
    # a symmetric corridor can give a 180-degree flip that ICP accepts (left to the graph's gate)
    assert np.mean((trans < 0.25) & (yaw < 2.0)) >= 0.75


def test_radio_agents_get_no_body_frame_factors():
    radio = RadioParams(beacon_ids=["b0", "b1"], beacon_xy_m=[(0.0, 0.0), (5.0, 0.0)])
    fe = GPCFrontEnd(GPCConfig())
    spec = AgentSpec(agent_id="a", sensor=radio)
    scan = Scan(kind="radio", rssi_dbm=np.array([-50.0, -60.0], dtype=np.float32))
    assert fe.observe("a", 0.0, scan, spec) == []


def test_radio_relative_pose_carries_translation_only():
    from gpc_server import se2
    from gpc_server.frontend.radio import RADIO_YAW_SIGMA_RAD, radio_relative_pose

    xyt_a, xyt_b = np.array([1.0, 2.0, 0.7]), np.array([4.0, -1.0, -2.0])
    fix_a = (xyt_a[:2] + [0.1, 0.0], np.eye(2) * 0.5)
    fix_b = (xyt_b[:2] + [0.1, 0.0], np.diag([0.2, 0.1]))
    m = radio_relative_pose("a", "b", 3.0, fix_a, fix_b, xyt_a, xyt_b, confidence=0.9)
    # the same world displacement as the truth (both fixes off by the same 0.1 m), in a's frame
    np.testing.assert_allclose(m.T_a_b_xyt, se2.between(xyt_a, xyt_b), atol=1e-12)
    assert m.cov_xyt[2, 2] == pytest.approx(RADIO_YAW_SIGMA_RAD**2)
    assert np.all(m.cov_xyt[2, :2] == 0) and np.all(m.cov_xyt[:2, 2] == 0)
    # the translation covariance is the fixes' summed covariance, rotated into a's frame
    assert np.trace(m.cov_xyt[:2, :2]) == pytest.approx(0.5 * 2 + 0.3)


def test_radio_factors_are_emitted_only_when_switched_on_and_both_agents_merged():
    from gpc_server.frontend.settings import FrontEndSettings
    from graph.types import WORLD_FRAME, PoseEstimate

    radio = RadioParams(
        beacon_ids=["b0", "b1", "b2"], beacon_xy_m=[(0.0, 0.0), (10.0, 0.0), (0.0, 10.0)]
    )
    scan = Scan(kind="radio", rssi_dbm=np.array([-55.0, -60.0, -62.0], dtype=np.float32))

    def estimate(agent, frame):
        return PoseEstimate(agent, 0.0, np.array([2.0, 3.0, 0.5]), np.eye(3), frame, "merged")

    fe = GPCFrontEnd(GPCConfig(frontend=FrontEndSettings(radio_factors=True)))
    specs = {a: AgentSpec(agent_id=a, sensor=radio) for a in ("a", "b")}
    fe.estimates = lambda: {a: estimate(a, WORLD_FRAME) for a in specs}
    assert fe.observe("a", 0.0, scan, specs["a"]) == []
    (m,) = fe.observe("b", 0.0, scan, specs["b"])
    assert (m.agent_a, m.agent_b) == ("a", "b") and m.cov_xyt[2, 2] == pytest.approx(np.pi**2)
    fe.estimates = lambda: {"a": estimate("a", WORLD_FRAME), "b": estimate("b", "start:b")}
    assert fe.observe("a", 2.0, scan, specs["a"]) == []
    assert fe.observe("b", 2.0, scan, specs["b"]) == []  # b is not in the world frame
    assert GPCFrontEnd(GPCConfig()).observe("a", 0.0, scan, specs["a"]) == []  # off by default


def test_bench_fleet_reports_merges_and_ms_per_packet():
    from gpc_server.frontend.bench import bench_fleet

    (row,) = bench_fleet(GPCConfig(), "agents=2,steps=20,known_start=first", (3001,), ("gpc",))
    assert row["agents"] == 2 and 1 <= row["merged"] <= 2
    assert 1 <= row["reachable_scan"] <= row["reachable"] <= row["agents"]
    assert row["ms_per_packet"] > 0 and 0 <= row["frontend_ms_per_packet"] <= row["ms_per_packet"]
    assert row["frontend"]["keyframes"] >= 2
    assert 1 <= row["reachable"] <= 2
    # the identity is one of the fits: aligned to the truth the fleet is never farther off
    assert 0 <= row["rmse_aligned_m"] <= row["rmse_m"] + 1e-9
    # each world agent's part of it: their root mean square is the fleet's aligned RMSE where
    # the agents have as many poses (they do here: one odometry packet per step each)
    parts = row["merge_error_aligned_m"]
    assert set(parts) == {a for a in row["merge_error_m"]} and parts
    assert np.sqrt(np.mean(np.square(list(parts.values())))) == pytest.approx(
        row["rmse_aligned_m"], abs=2e-3
    )


@pytest.mark.parametrize("method", ["dead-reckoning", "uwb-cl"])
def test_bench_fleet_rows_methods_whose_stats_carry_no_merge_state(method):
    from gpc_server.frontend.bench import bench_fleet

    # these say which agents are in the world frame only in their latest estimates
    spec = "agents=2,steps=20,known_start=first"
    (row,) = bench_fleet(GPCConfig(), spec, (3001,), (method,))
    assert row["method"] == method and row["agents"] == 2
    assert row["merged"] == 1  # a0 knows its start; nothing of these merges a1
    assert set(row["merge_error_m"]) == {"a0"} and row["false_merges"] == []
    assert row["false_merges_aligned"] == []


def test_false_merges_after_the_alignment_read_each_world_agents_aligned_error():
    """A world agent 2.5 m off in the world frame but 0.1 m after the fleet's alignment (the
    anchor's heading) is a false merge only without it; an agent of a shared unknown frame has
    no aligned part and keeps its own error; the threshold itself is not passed."""
    from gpc_server.frontend.bench import FALSE_MERGE_M, false_merges_of

    errors = {"a0": 0.2, "a1": 2.5, "a2": 3.0, "a3": 2.4, "a4": FALSE_MERGE_M}
    aligned = {"a0": 0.05, "a1": 0.1, "a2": 2.2, "a4": 0.3}  # a3 in a shared unknown frame
    world, after = false_merges_of(errors, aligned)
    assert world == ["a1", "a2", "a3"]
    assert after == ["a2", "a3"]


def test_latest_nees_is_the_whitened_squared_error_of_world_agents_only():
    from gpc_server.frontend.bench import latest_nees
    from gpc_server.methods.base import AgentEstimate
    from gpc_server.trajectory import Trajectory

    truth = {a: Trajectory(stamps_s=np.array([0.0, 1.0]), xyt=np.zeros((2, 3))) for a in "ab"}
    cov = np.diag([0.5**2, 2.0**2, 0.1**2])
    latest = {
        "a": AgentEstimate("a", 1.0, np.array([1.0, 2.0, 0.0]), cov, "world", "merged"),
        "b": AgentEstimate("b", 1.0, np.array([1.0, 2.0, 0.0]), cov, "start:b", "unmerged"),
    }
    nees = latest_nees(latest, truth)
    assert set(nees) == {"a"}  # an agent outside the world frame has no world truth to meet
    assert nees["a"] == pytest.approx((1.0 / 0.5) ** 2 + (2.0 / 2.0) ** 2)


def test_reachable_agents_follow_chains_of_keyframes_that_came_close():
    from gpc_server.frontend.bench import reachable_agents
    from gpc_server.trajectory import Trajectory

    stamps = np.arange(0.0, 10.01, 0.1)

    def line(x0: float, y0: float, vx: float) -> Trajectory:
        xyt = np.stack([x0 + vx * stamps, np.full_like(stamps, y0), np.zeros_like(stamps)], 1)
        return Trajectory(stamps, xyt)

    truth = {
        "a": line(0.0, 0.0, 1.0),  # x 0 -> 10 along y = 0
        "b": line(10.0, 4.0, 1.0),  # starts 4 m from where a ends, later: a chain by time
        "c": line(20.0, 8.0, 0.0),  # standing 4 m from where b ends
        "d": line(0.0, 30.0, 1.0),  # never near anyone
    }
    assert reachable_agents(truth, ["a"], overlap_m=5.0) == ["a", "b", "c"]
    assert reachable_agents(truth, ["a"], overlap_m=3.0) == ["a"]
    assert reachable_agents(truth, ["d"], overlap_m=5.0) == ["d"]
    # a wall between b's path and c's spot (x 15-25 at y = 6) breaks the chain
    assert reachable_agents(truth, ["a"], overlap_m=5.0, walls_xy_m=[[15.0, 6.0, 25.0, 6.0]]) == [
        "a",
        "b",
    ]


def _bounds_near_4s(a, b):
    """(lower, upper) distance bounds from the ranges: only the keyframe at 4 s is proven near."""
    return (0.5, 2.0) if a.stamp_s == 4.0 else (None, None)


def test_range_proven_neighbours_are_queued_beyond_the_top_cosines():
    """In repeated rooms the descriptor ranks aliased rooms first; a keyframe that the ranges
    prove within the search's reach is queued too (`in_reach_k`), first in the queue."""
    from gpc_server.frontend.pipeline import _Keyframe
    from gpc_server.frontend.settings import FrontEndSettings

    def unit(cos: float) -> np.ndarray:
        return np.array([cos, np.sqrt(1 - cos**2)])

    def kf(agent: str, t: float, cos: float) -> _Keyframe:
        return _Keyframe(agent, t, None, None, unit(cos), np.zeros((0, 2)))

    for k_reach in (2, 0):
        settings = FrontEndSettings(top_k=2, in_reach_k=k_reach)
        fe = GPCFrontEnd(GPCConfig(frontend=settings))
        fe._keyframes = {"b": [kf("b", t, c) for t, c in ((1, 0.99), (2, 0.95), (3, 0.9))]}
        fe._keyframes["b"].append(kf("b", 4.0, 0.85))  # the true neighbour, ranked last
        fe._distance_bounds = _bounds_near_4s  # type: ignore[method-assign]
        picked = fe._matches(kf("a", 5.0, 1.0))
        assert [k.stamp_s for k, _ in picked] == [1.0, 2.0] + ([4.0] if k_reach else [])
        np.testing.assert_allclose([p for _, p in picked][2:], [1.85][: int(k_reach > 0)])


def test_range_aligned_agents_stay_open_to_searches_until_a_verified_match_joins_them():
    """The graph may put two agents in one frame on ranges alone; the front-end keeps searching
    that pair (`refine_range_merges`) until a verified scan match joins them; agents with known
    starts are joined from the start."""
    from api.schemas import Lidar2DParams, Pose2D
    from gpc_server.frontend.settings import FrontEndSettings

    def spec(agent: str, known: bool) -> AgentSpec:
        start = Pose2D(x=0.0, y=0.0, theta=0.0) if known else None
        return AgentSpec(agent_id=agent, sensor=Lidar2DParams(), start_pose=start)

    for refine in (True, False):
        fe = GPCFrontEnd(GPCConfig(frontend=FrontEndSettings(refine_range_merges=refine)))
        for agent, known in (("k1", True), ("k2", True), ("u", False), ("v", False)):
            fe.add_agent(spec(agent, known))
        fe.frame_of = lambda agent: "world"  # everyone aligned, e.g. by ranges
        assert not fe._open("k1", "k2")
        assert fe._open("k1", "u") is refine and fe._open("u", "v") is refine
        fe._join("u", "k2")  # what a verified match of u-k2 does
        assert not fe._open("k1", "u")
        assert fe._open("v", "u") is refine
        fe.frame_of = lambda agent: "world" if agent != "v" else "frame:v"
        assert fe._open("v", "k1")  # other graph frames are always open


def test_ranged_pairs_count_thinned_ranges_of_unordered_pairs():
    from types import SimpleNamespace

    from gpc_server.frontend.bench import ranged_pairs

    def packet(agent: str, t: float, to: str) -> SimpleNamespace:
        r = SimpleNamespace(to_agent=to, range_m=3.0, sigma_m=None)  # a RangeMeasurement's fields
        return SimpleNamespace(agent_id=agent, stamp_s=t, ranges=[r])

    # a-b ranges every 0.1 s for 1.5 s, both directions: 4 of them 0.5 s apart; a-c: 2
    packets = [packet("a", 0.1 * k, "b") for k in range(16)]
    packets += [packet("b", 0.1 * k, "a") for k in range(16)]
    packets += [packet("c", 0.0, "a"), packet("c", 0.6, "a")]
    assert ranged_pairs(packets, 0.5, 4) == {frozenset(("a", "b"))}
    assert ranged_pairs(packets, 0.5, 2) == {frozenset(("a", "b")), frozenset(("a", "c"))}


def test_frontend_weights_pick_the_checkpoint_the_front_end_runs(tmp_path):
    import torch

    from api.errors import ModelError
    from frontend_model.train import ADAPTED_WEIGHTS, DEFAULT_WEIGHTS
    from gpc_server.frontend.settings import FrontEndSettings

    def weights_of(setting: str) -> dict:
        fe = GPCFrontEnd(GPCConfig(frontend=FrontEndSettings(weights=setting)))
        return fe.calibrator.model.state_dict()

    main = torch.load(DEFAULT_WEIGHTS, weights_only=True)["state_dict"]
    adapted = torch.load(ADAPTED_WEIGHTS, weights_only=True)["state_dict"]
    key = "bytes.proj.lidar2d.weight"
    assert key in main and not torch.equal(main[key], adapted[key])
    assert torch.equal(weights_of("main")[key], main[key])
    assert torch.equal(weights_of("adapted")[key], adapted[key])
    assert torch.equal(weights_of(str(ADAPTED_WEIGHTS))[key], adapted[key])
    with pytest.raises(ModelError, match="neither 'main', 'adapted' nor a checkpoint file"):
        weights_of(str(tmp_path / "missing.pt"))
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ModelError, match="cannot read checkpoint"):
        weights_of(str(tmp_path / "junk.pt"))
