"""Graph methods end to end on simulated fleets: accuracy, robustness, order, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from gpc_server.config import GPCConfig, SimConfig
from gpc_server.methods import make_estimator, run_method
from gpc_server.metrics import rmse_m
from gpc_server.runlog import RunLog
from gpc_server.sim import simulate


@pytest.fixture(scope="module")
def six_agent_run() -> RunLog:
    return simulate(SimConfig(agents=6, steps=300, seed=3, threads=1))


def _rmse(run: RunLog, method: str, cfg: GPCConfig | None = None) -> float:
    est = run_method(method, run, cfg or GPCConfig()).estimates
    return rmse_m(est, run.truth_trajectories()).rmse_m


def _with_fusion(**fusion: object) -> GPCConfig:
    return GPCConfig(fusion=fusion)


def test_ranges_bring_rmse_far_below_dead_reckoning(six_agent_run: RunLog) -> None:
    dr = _rmse(six_agent_run, "dead-reckoning")
    fused = _rmse(six_agent_run, "odom-range")
    assert fused < 0.5 * dr


def test_icp_improves_on_ranges(six_agent_run: RunLog) -> None:
    assert _rmse(six_agent_run, "odom-range-icp") < _rmse(six_agent_run, "odom-range")


@pytest.mark.parametrize("fraction", [0.3, 0.5])
def test_false_inter_agent_factors_barely_move_the_estimate(
    six_agent_run: RunLog, fraction: float
) -> None:
    clean = _rmse(six_agent_run, "odom-range")
    cfg = _with_fusion(false_factor_fraction=fraction, false_factor_seed=4)
    res = run_method("odom-range", six_agent_run, cfg)
    dirty = rmse_m(res.estimates, six_agent_run.truth_trajectories()).rmse_m
    assert res.stats["counts"]["false_factors_injected"] > 50
    assert dirty <= 1.10 * clean


def test_batch_lm_agrees_with_isam2(six_agent_run: RunLog) -> None:
    online = run_method("odom-range", six_agent_run, GPCConfig()).estimates
    batch = run_method("odom-range", six_agent_run, _with_fusion(batch="lm")).estimates
    for agent in online:
        np.testing.assert_allclose(batch[agent].xyt[:, :2], online[agent].xyt[:, :2], atol=0.02)


def test_replay_is_deterministic(six_agent_run: RunLog) -> None:
    a = run_method("odom-range", six_agent_run, GPCConfig()).estimates
    b = run_method("odom-range", six_agent_run, GPCConfig()).estimates
    for agent in a:
        np.testing.assert_array_equal(a[agent].xyt, b[agent].xyt)
        np.testing.assert_array_equal(a[agent].cov_xyt, b[agent].cov_xyt)


def test_interleaved_arrival_gives_the_same_estimates(six_agent_run: RunLog) -> None:
    """Agents' packets arrive out of step (one agent lags 5 stamps): the stamp buffer reorders."""
    in_order = run_method("odom-range", six_agent_run, GPCConfig()).estimates
    lagging = [p for p in six_agent_run.packets if p.agent_id == "a2"]
    others = [p for p in six_agent_run.packets if p.agent_id != "a2"]
    est = make_estimator("odom-range", six_agent_run.header.meta, GPCConfig())
    for spec in six_agent_run.header.agents:
        est.add_agent(spec)
    per_stamp = 5
    for i, p in enumerate(others):
        est.ingest(p)
        if i % per_stamp == per_stamp - 1 and i // per_stamp >= 5 and lagging:
            est.ingest(lagging.pop(0))
    for p in lagging:
        est.ingest(p)
    out = est.trajectories()
    for agent in in_order:
        np.testing.assert_allclose(out[agent].xyt, in_order[agent].xyt, atol=1e-9)


def test_every_packet_stamp_has_a_pose_and_a_covariance(six_agent_run: RunLog) -> None:
    est = run_method("odom-range", six_agent_run, GPCConfig()).estimates
    for agent, gt in six_agent_run.truth_trajectories().items():
        np.testing.assert_array_equal(est[agent].stamps_s, gt.stamps_s)
        assert est[agent].cov_xyt is not None
        assert np.all(np.linalg.eigvalsh(est[agent].cov_xyt) > 0)


def test_known_map_scan_to_map_factors_pin_the_fleet() -> None:
    """The map's scan-to-map factors hold wheel odometry's drift (with the default scan-icp
    odometry this run's plain odom-range is 7 mm, and the map takes it to 4 mm)."""
    run = simulate(SimConfig(agents=2, steps=150, seed=8, threads=1))
    plain = _rmse(run, "odom-range", _with_fusion(odometry_source="wheel"))
    res = run_method("odom-range", run, _with_fusion(use_map=True, odometry_source="wheel"))
    assert res.stats["counts"]["map_pose_committed"] > 10
    assert rmse_m(res.estimates, run.truth_trajectories()).rmse_m < 0.5 * plain


def test_rssi_factors_against_known_beacons_are_added_for_radio_agents() -> None:
    run = simulate(SimConfig(agents=2, steps=60, seed=8, sensor="radio", threads=1))
    res = run_method("odom-range", run, _with_fusion(use_map=True))
    assert res.stats["counts"]["rssi_factors"] > 0


def test_radio_map_by_default_only_where_the_world_frame_is_the_maps() -> None:
    """`fusion.use_map="radio"` (the default): a radio fleet with a registered start pose and a
    wall map reads its RSSI against the beacons; one anchored at its first agent (no start pose:
    its world is that agent's start frame, where the beacons are nowhere) or with unknown walls
    reads none, and runs bit for bit as with the map off."""
    first = simulate(SimConfig(agents=3, steps=100, seed=8, sensor="radio", known_start="first"))
    res = run_method("odom-range", first, GPCConfig())
    assert res.stats["counts"]["rssi_factors"] > 0
    assert (
        res.stats["counts"]["rssi_factors"]
        == (
            run_method("odom-range", first, _with_fusion(use_map="all")).stats["counts"][
                "rssi_factors"
            ]
        )
    )
    assert (
        "rssi_factors"
        not in run_method("odom-range", first, _with_fusion(use_map="off")).stats["counts"]
    )
    meta = first.header.meta.model_copy(update={"map_walls_xy_m": None})
    unwalled = RunLog(first.header.model_copy(update={"meta": meta}), first.packets, first.truth)
    assert "rssi_factors" not in run_method("odom-range", unwalled, GPCConfig()).stats["counts"]

    none = simulate(SimConfig(agents=3, steps=100, seed=8, sensor="radio", known_start="none"))
    default = run_method("gpc", none, GPCConfig())
    off = run_method("gpc", none, _with_fusion(use_map="off"))
    assert "rssi_factors" not in default.stats["counts"]
    assert default.stats["world_anchor"] is not None
    for agent, traj in off.estimates.items():
        np.testing.assert_array_equal(default.estimates[agent].xyt, traj.xyt)


def test_use_map_reads_the_old_bools() -> None:
    from gpc_server.config import FusionConfig

    assert FusionConfig(use_map=True).use_map == "all"
    assert FusionConfig(use_map=False).use_map == "off"
    assert FusionConfig(use_map="true").use_map == "all"  # an environment variable's string
    assert FusionConfig().use_map == "radio"
    with pytest.raises(ValueError, match="use_map"):
        FusionConfig(use_map="walls")


def test_rssi_factors_through_walls_are_unbiased_at_the_true_poses() -> None:
    # A walled world: every reading through a wall is 3.4 dB weaker. The factors count the walls
    # of the known map, so at the true poses their residuals are the shadowing alone (4 dB,
    # zero mean), up to a wall count off by one where the estimate has drifted across a wall.
    import gtsam

    from graph.factor_specs import spec_of

    run = simulate(
        SimConfig(world="mixed", agents=3, steps=150, seed=3, sensor="radio", known_start="all")
    )
    est = make_estimator("odom-range", run.header.meta, _with_fusion(use_map=True))
    for agent in run.header.agents:
        est.add_agent(agent)
    for packet in run.packets:
        est.ingest(packet)
    graph, truth = est.graph, run.truth_trajectories()
    values = gtsam.Values()
    for a, t in truth.items():
        for key, stamp_s in zip(graph.keyframe_keys(a), graph.trajectory(a).stamps_s, strict=True):
            values.insert(key, gtsam.Pose2(*t.xyt[np.argmin(np.abs(t.stamps_s - stamp_s))]))
    problem = graph.batch_problem().graph
    scans = [problem.at(i) for i in range(problem.size())]
    scans = [f for f in scans if isinstance(f, gtsam.CustomFactor)]
    scans = [f for f in scans if spec_of(f)[0] == "graph.factors.rssi_scan_factor"]
    walls_db = np.concatenate([spec_of(f)[2]["wall_loss_db"] for f in scans])
    residuals_db = np.concatenate([f.unwhitenedError(values) for f in scans])
    assert len(residuals_db) > 500 and (walls_db > 0).sum() > 100  # one per reading
    # 4 dB over n readings: the mean is within 4 standard errors (0.67 dB) of zero. Without
    # the walls it is the mean wall loss: +6.8 dB on this run (565 readings, 329 through walls)
    assert abs(residuals_db.mean()) < 4 * 4.0 / np.sqrt(len(residuals_db))
    assert abs((residuals_db + walls_db).mean()) > 4 * 4.0 / np.sqrt(len(residuals_db))


@pytest.mark.parametrize("mode", ["drop", "censored"])
def test_unheard_beacons_enter_the_rssi_factors_only_when_censored(mode: str) -> None:
    # `fusion.rssi_below_floor`: under "censored" every beacon a scan did not hear (its reading
    # at the floor) is one row of that scan's factor, with its walls counted as for the heard
    # ones; under "drop" (the default) none is. At the true poses an unheard beacon is one the
    # model predicts near or below the floor: P(reading <= floor) is high on average.
    import gtsam
    from scipy.stats import norm

    from graph.factor_specs import spec_of
    from graph.factors import rssi_prediction

    run = simulate(
        SimConfig(world="mixed", agents=3, steps=150, seed=3, sensor="radio", known_start="all")
    )
    est = make_estimator(
        "odom-range", run.header.meta, _with_fusion(use_map=True, rssi_below_floor=mode)
    )
    for agent in run.header.agents:
        est.add_agent(agent)
    for packet in run.packets:
        est.ingest(packet)
    graph, truth = est.graph, run.truth_trajectories()
    problem = graph.batch_problem().graph
    scans = [problem.at(i) for i in range(problem.size())]
    scans = [f for f in scans if isinstance(f, gtsam.CustomFactor)]
    specs = [spec_of(f) for f in scans if spec_of(f)[0] == "graph.factors.rssi_scan_factor"]
    unheard = [s for s in specs if "unheard_xy_m" in s[2]]
    counted = est.stats()["counts"].get("rssi_unheard", 0)
    assert len(specs) > 40  # the map's RSSI factors: one per agent per second, 3 agents, 15 s
    if mode == "drop":
        assert not unheard and counted == 0
        return
    rows = sum(len(s[2]["unheard_xy_m"]) for s in unheard)
    assert rows == counted > 10
    true_pose = {}  # keyframe key -> the agent's true pose there
    for a, t in truth.items():
        for key, stamp_s in zip(graph.keyframe_keys(a), graph.trajectory(a).stamps_s, strict=True):
            true_pose[key] = gtsam.Pose2(*t.xyt[np.argmin(np.abs(t.stamps_s - stamp_s))])

    def below_floor(key: int, xy: np.ndarray, walls_db: np.ndarray, kw: dict) -> np.ndarray:
        """P(reading <= floor) of beacons `xy` at the agent's true pose at keyframe `key`."""
        h, _ = rssi_prediction(
            true_pose[key],
            np.asarray(xy),
            tx_power_dbm=kw["tx_power_dbm"],
            path_loss_exponent=kw["path_loss_exponent"],
        )
        return norm.cdf((kw["floor_dbm"] - (h - walls_db)) / kw["sigma_db"])

    p_unheard = [
        below_floor(a[0], k["unheard_xy_m"], k["unheard_wall_loss_db"], k) for _, a, k in unheard
    ]
    p_heard = [below_floor(a[0], a[1], k["wall_loss_db"], k) for _, a, k in unheard]
    # on this run 0.54 against 0.02
    assert np.mean(np.concatenate(p_unheard)) > 10 * np.mean(np.concatenate(p_heard))


def test_kiss_icp_odometry_replaces_wheel_odometry_for_lidar3d() -> None:
    run = simulate(SimConfig(agents=1, steps=40, seed=2, sensor="lidar3d", threads=1))
    res = run_method("odom-range", run, _with_fusion(odometry_source="kiss-icp"))
    assert res.stats["counts"]["odometry_kiss_icp"] == 40  # every packet after the first scan
    assert rmse_m(res.estimates, run.truth_trajectories()).rmse_m < 0.2


def test_windowed_reanchoring_bounds_the_graph(six_agent_run: RunLog) -> None:
    full = run_method("odom-range", six_agent_run, GPCConfig())
    windowed = run_method("odom-range", six_agent_run, _with_fusion(window_s=10.0))
    assert windowed.stats["counts"]["reanchors"] >= 2
    truth = six_agent_run.truth_trajectories()
    for agent, traj in windowed.estimates.items():
        np.testing.assert_array_equal(traj.stamps_s, truth[agent].stamps_s)
    assert rmse_m(windowed.estimates, truth).rmse_m < 2 * rmse_m(full.estimates, truth).rmse_m


def test_move_range_bearing_matches_geometry_and_monte_carlo() -> None:
    """A sighting moved into an earlier keyframe's frame (MRCLAM: no keyframe per sighting)."""
    from gpc_server import se2
    from gpc_server.methods.graph_method import move_range_bearing

    r, b = 3.0, 0.4
    assert move_range_bearing(r, b, 0.1, 0.02, np.zeros(3), np.zeros((3, 3)))[:2] == (
        pytest.approx(r),
        pytest.approx(b),
    )
    T = np.array([0.5, -0.2, 0.3])
    cov_T = np.diag([0.02, 0.01, 0.005]) ** 2
    r_a, b_a, sr, sb = move_range_bearing(r, b, 0.1, 0.02, T, cov_T)
    target = se2.compose(T, [r * np.cos(b), r * np.sin(b), 0.0])[:2]
    assert r_a == pytest.approx(np.hypot(*target)) and b_a == pytest.approx(
        np.arctan2(*target[::-1])
    )
    rng = np.random.default_rng(0)
    n = 20000
    rr, bb = r + 0.1 * rng.standard_normal(n), b + 0.02 * rng.standard_normal(n)
    xi = rng.multivariate_normal(np.zeros(3), cov_T, n)
    Ts = se2.compose(T, xi)  # right perturbation
    p = se2.compose(Ts, np.c_[rr * np.cos(bb), rr * np.sin(bb), np.zeros(n)])[:, :2]
    assert np.hypot(p[:, 0], p[:, 1]).std() == pytest.approx(sr, rel=0.05)
    assert np.arctan2(p[:, 1], p[:, 0]).std() == pytest.approx(sb, rel=0.05)


@pytest.mark.slow
def test_gate_rejected_factors_handed_to_the_final_gnc_stay_rejected(six_agent_run: RunLog) -> None:
    """`fusion.batch_rejected_loops`: the false relative poses the online gate refused go into
    the final GNC batch too; GNC must still drop them (the estimate stays near the clean one)."""
    clean = _rmse(six_agent_run, "odom-range", _with_fusion(batch="gnc"))
    cfg = _with_fusion(
        batch="gnc", batch_rejected_loops=True, false_factor_fraction=0.3, false_factor_seed=4
    )
    res = run_method("odom-range", six_agent_run, cfg)
    dirty = rmse_m(res.estimates, six_agent_run.truth_trajectories()).rmse_m
    assert res.stats["counts"]["batch_rejected_loops_added"] > 50
    assert dirty <= 1.10 * clean


def test_a_range_alignment_that_jumps_minima_does_not_merge() -> None:
    """Regression (radio, outdoor, seed 5002): a1 and a4 range along near-straight paths; at 20
    ranges their alignment jumped from (0.2, 7.9) m to (-6.1, -4.0) m, passed the gates and
    merged 3.7-6.0 m off. The fit without the newest ranges must now agree first."""
    from gpc_server.datasets import load_dataset
    from gpc_server.frontend.bench import FALSE_MERGE_M, merge_errors

    cfg = GPCConfig()
    run = load_dataset(
        "sim:world=outdoor,sensor=radio,agents=6,steps=300,known_start=first,seed=5002", cfg
    )
    assert run.header.agents[1].start_pose is None  # a1, a4 start in unknown frames
    res = run_method("odom-range", run, cfg)
    errors = merge_errors(res.estimates, run.truth_trajectories())
    assert {"a1", "a4"} <= set(errors)  # they still merge with each other, correctly
    assert max(errors.values()) < FALSE_MERGE_M, errors


def test_a_range_alignment_starts_from_the_fit_before_it() -> None:
    """Regression (radio, outdoor, seed 7001): a0 and a2 pass within 1-6 m; the 12-range fit was
    the truth, but at 16 and 20 ranges the heading grid found only a minimum 60 degrees off
    (cost 12.3; 7.2 at the truth), which merged a2 6.1 m off. Fits now start from the one before."""
    from gpc_server.datasets import load_dataset
    from gpc_server.frontend.bench import FALSE_MERGE_M, merge_errors

    cfg = GPCConfig()
    spec = "sim:world=outdoor,sensor=radio,agents=6,steps=300,known_start=first,seed=7001"
    run = load_dataset(spec, cfg)
    res = run_method("odom-range", run, cfg)
    assert res.stats["merge_state"]["a2"] == "merged"
    errors = merge_errors(res.estimates, run.truth_trajectories())
    assert max(errors.values()) < FALSE_MERGE_M, errors


def test_icp_candidates_are_the_newest_stored_scans_within_reach_of_the_same_frame() -> None:
    """`GraphEstimator._icp_candidates`: at most `icp_max_matches_per_scan` stored scans of the
    new scan's frame within `icp_radius_m` of it, newest first; the agent's own only when at
    least `icp_loop_min_age_s` old."""
    from types import SimpleNamespace

    from gpc_server.methods.graph_method import _ScanKeyframe

    run = simulate(SimConfig(agents=3, steps=5, seed=1, threads=1))
    est = make_estimator("odom-range-icp", run.header.meta, GPCConfig())
    fz = est._fusion
    assert (fz.icp_max_matches_per_scan, fz.icp_radius_m, fz.icp_loop_min_age_s) == (4, 4.0, 20.0)
    no_points = np.zeros((0, 2))

    def scan(agent: str, stamp_s: float, x_m: float) -> _ScanKeyframe:
        return _ScanKeyframe(agent, stamp_s, no_points, np.array([x_m, 0.0, 0.0]))

    stored = [
        scan("a0", 1.0, 0.5),  # own, old enough: a loop
        scan("a1", 2.0, 1.0),
        scan("a2", 3.0, 1.5),  # another frame
        scan("a1", 4.0, 9.0),  # beyond 4 m
        scan("a1", 5.0, 2.0),
        scan("a1", 6.0, 2.5),
        scan("a1", 7.0, 3.0),
        scan("a0", 25.0, 0.0),  # own, 5 s old
    ]
    est._scans = stored
    frames = {"a0": "world", "a1": "world", "a2": "start:a2"}
    estimates = {a: SimpleNamespace(frame=f) for a, f in frames.items()}
    new = scan("a0", 30.0, 0.0)
    assert est._icp_candidates(new, estimates) == [stored[6], stored[5], stored[4], stored[1]]
    est._fusion = fz.model_copy(update={"icp_max_matches_per_scan": 6})
    assert est._icp_candidates(new, estimates) == [stored[k] for k in (6, 5, 4, 1, 0)]


def test_two_way_ranges_become_their_inverse_variance_mean() -> None:
    from gpc_server.methods.graph_method import TWO_WAY_AGREE_SIGMAS, combine_two_way_ranges

    rng = np.random.default_rng(11)
    for _ in range(200):
        d, s1, s2 = rng.uniform(1, 30), rng.uniform(0.02, 0.3), rng.uniform(0.02, 0.3)
        d1, d2 = d + rng.normal(0, s1), d + rng.normal(0, s2)
        other = ("a0", "a2", rng.uniform(1, 30), 0.1)
        out = combine_two_way_ranges([("a0", "a1", d1, s1), other, ("a1", "a0", d2, s2)])
        assert out[1] == other  # another pair's range is left alone
        if abs(d1 - d2) > TWO_WAY_AGREE_SIGMAS * np.hypot(s1, s2):
            assert out == [("a0", "a1", d1, s1), other, ("a1", "a0", d2, s2)]
            continue
        assert out[2] is None
        a, b, mean_m, sigma_m = out[0]
        assert (a, b) == ("a0", "a1")  # the first range's direction
        # the maximum-likelihood distance: the whitened residuals' gradient vanishes there
        assert (mean_m - d1) / s1**2 + (mean_m - d2) / s2**2 == pytest.approx(0, abs=1e-9)
        assert sigma_m**-2 == pytest.approx(s1**-2 + s2**-2, rel=1e-12)
        assert min(d1, d2) <= mean_m <= max(d1, d2)
    # no overflow where the sigmas are tiny (the schema allows any positive sigma)
    tiny = combine_two_way_ranges([("a", "b", 5.0, 1e-200), ("b", "a", 5.0, 1e-200)])[0]
    assert tiny is not None and tiny[2] == 5.0 and tiny[3] == pytest.approx(1e-200 / np.sqrt(2))
    # three of one pair at one stamp: all that agree go into one
    out = combine_two_way_ranges([("a", "b", 5.0, 0.1), ("b", "a", 5.1, 0.1), ("a", "b", 4.9, 0.1)])
    assert out[1:] == [None, None]
    assert out[0] == pytest.approx(("a", "b", 5.0, 0.1 / np.sqrt(3)))


@pytest.mark.parametrize("two_way", ["combine", "combine_after_fit"])
def test_the_per_packet_path_combines_two_way_ranges_as_the_stamp_path_does(two_way: str) -> None:
    """`_apply_stamp` hands a stamp's ranges to the graph in one `add_step` unless something
    must come between them (a landmark range, here one to a landmark the run does not have, which
    adds nothing); then one call per range. Both give the same graph, bit for bit, the ranges'
    fit values (`combine_after_fit`) included: two agents start in unknown frames and merge on
    ranges."""
    from api.schemas import LandmarkRange

    sim = SimConfig(agents=3, steps=120, seed=5, sensor="radio", threads=1, known_start="first")
    run = simulate(sim)
    nowhere = [LandmarkRange(landmark_id="nowhere", range_m=1.0)]
    forced = RunLog(
        run.header,
        [p.model_copy(update={"landmark_ranges": nowhere}) for p in run.packets],
        run.truth,
    )
    combine = _with_fusion(two_way_ranges=two_way)
    stamp_path = run_method("odom-range", run, combine)
    packet_path = run_method("odom-range", forced, combine)
    counts, forced_counts = stamp_path.stats["counts"], packet_path.stats["counts"]
    assert counts["merges"] == forced_counts["merges"] == 2
    assert forced_counts["landmark_ranges_unknown_landmark"] == len(run.packets)
    assert counts["ranges_two_way_combined"] == forced_counts["ranges_two_way_combined"] > 100
    for agent, est in stamp_path.estimates.items():
        np.testing.assert_array_equal(packet_path.estimates[agent].xyt, est.xyt)
    first = run_method("odom-range", run, _with_fusion(two_way_ranges="first")).stats["counts"]
    assert "ranges_two_way_combined" not in first or first["ranges_two_way_combined"] == 0
