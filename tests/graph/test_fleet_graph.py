import gtsam
import numpy as np
import pytest
from graph_scenarios import Scenario, feed, make_scenario, square_controls
from scipy.stats import chi2

from api.errors import GraphError, InputError
from graph.config import GraphConfig
from graph.fleet_graph import FleetGraph
from graph.graph_state import _RANGE, GraphStateError, export_state
from graph.types import WORLD_FRAME, RelativePoseMeasurement

TINY_COV = np.diag([1e-6, 1e-6, 1e-6])


def _one_range_every(interval_s: float) -> dict[str, float]:
    """GraphConfig fields that keep one range per pair every `interval_s`, and fit them all."""
    return {
        "range_min_interval_s": interval_s,
        "range_min_interval_across_frames_s": interval_s,
        "range_merge_interval_s": interval_s,
    }


def assert_poses_close(actual: np.ndarray, desired: np.ndarray, atol: float) -> None:
    """Pose arrays (..., 3) agree on the manifold (angles compared modulo 2 pi)."""
    for p, q in zip(np.reshape(actual, (-1, 3)), np.reshape(desired, (-1, 3)), strict=True):
        np.testing.assert_allclose(gtsam.Pose2(*p).localCoordinates(gtsam.Pose2(*q)), 0, atol=atol)


def _relative(
    scenario: Scenario, a: str, b: str, t: int, t_b: int | None = None, offset=(0.0, 0.0, 0.0)
) -> RelativePoseMeasurement:
    t_b = t if t_b is None else t_b
    T_a_b = gtsam.Pose2(*scenario.truth[a][t]).between(gtsam.Pose2(*scenario.truth[b][t_b]))
    T_a_b = T_a_b.compose(gtsam.Pose2(*offset))
    return RelativePoseMeasurement(
        agent_a=a,
        agent_b=b,
        stamp_a_s=float(scenario.stamps_s[t]),
        stamp_b_s=float(scenario.stamps_s[t_b]),
        T_a_b_xyt=np.array([T_a_b.x(), T_a_b.y(), T_a_b.theta()]),
        cov_xyt=np.diag([0.01, 0.01, 0.003]),
        provenance="test",
    )


def test_covariance_of_a_prior_only_pose_equals_the_prior() -> None:
    config = GraphConfig(prior_sigma_xy_m=0.2, prior_sigma_theta_rad=0.05)
    graph = FleetGraph(config)
    graph.add_agent("a", np.array([1.0, 2.0, 0.5]))
    estimate = graph.latest_estimates()["a"]
    np.testing.assert_allclose(estimate.xyt, [1.0, 2.0, 0.5])
    np.testing.assert_allclose(estimate.cov_xyt, np.diag([0.04, 0.04, 0.0025]), atol=1e-12)
    assert estimate.frame == WORLD_FRAME and estimate.merge_state == "merged"


def test_noiseless_two_agent_square_converges_to_truth(two_agent_square: Scenario) -> None:
    graph = FleetGraph()
    for agent_id, truth in two_agent_square.truth.items():
        graph.add_agent(agent_id, truth[0])
    feed(graph, two_agent_square, odom_sigmas=np.array([0.01, 0.01, 0.01]), range_sigma_m=0.05)
    for agent_id, truth in two_agent_square.truth.items():
        trajectory = graph.trajectory(agent_id)
        index = np.round(trajectory.stamps_s / 0.1).astype(int)
        assert_poses_close(trajectory.xyt, truth[index], atol=1e-6)
        assert_poses_close(graph.latest_estimates()[agent_id].xyt, truth[-1], atol=1e-6)
    counts = graph.counts()
    assert counts["ranges"] > 0 and counts["ranges_thinned"] > 0
    assert counts["keyframes"] < 0.4 * 2 * len(two_agent_square.stamps_s)  # keyframing works


def test_anees_of_noisy_odometry_and_ranges_is_chi_square(
    two_agent_square: Scenario, noisy_odometry: np.ndarray
) -> None:
    """3-DoF NEES of the final poses over seeded Monte-Carlo runs lies in the 99 % bounds."""
    runs, nees = 40, []
    for seed in range(runs):
        rng = np.random.default_rng(seed)
        graph = FleetGraph()
        graph.add_agent("a", two_agent_square.truth["a"][0])
        graph.add_agent("b", two_agent_square.truth["b"][0])
        # priors are exact: the truth starts where the prior says, so nothing is double counted
        feed(graph, two_agent_square, odom_sigmas=noisy_odometry, range_sigma_m=0.1, rng=rng)
        for agent_id, estimate in graph.latest_estimates().items():
            error = gtsam.Pose2(*estimate.xyt).localCoordinates(
                gtsam.Pose2(*two_agent_square.truth[agent_id][-1])
            )
            nees.append(float(error @ np.linalg.solve(estimate.cov_xyt, error)))
    n = len(nees)
    anees = float(np.mean(nees))
    low, high = chi2.ppf([0.005, 0.995], 3 * n) / n
    assert low <= anees <= high, (anees, low, high)


@pytest.mark.parametrize("agent_b, t_a, t_b", [("b", 60, 60), ("a", 12, 60)])
def test_wrong_relative_pose_is_rejected_by_the_gate_and_counted(
    two_agent_square: Scenario, noisy_odometry: np.ndarray, agent_b: str, t_a: int, t_b: int
) -> None:
    """Inter-agent ("b") and intra-agent loop closure ("a"): true one committed, false rejected."""
    graph = FleetGraph()
    for agent_id, truth in two_agent_square.truth.items():
        graph.add_agent(agent_id, truth[0])
    feed(graph, two_agent_square, odom_sigmas=noisy_odometry, range_sigma_m=None, steps=60)
    assert (
        graph.add_relative_pose(_relative(two_agent_square, "a", agent_b, t_a, t_b)) == "committed"
    )
    wrong = _relative(two_agent_square, "a", agent_b, t_a, t_b, offset=(1.5, -1.0, 0.8))
    assert graph.add_relative_pose(wrong) == "rejected"
    kind = "relative_pose" if agent_b == "b" else "loop"
    counts = graph.counts()
    assert counts["rejected"] == 1 and counts[kind] == 1
    assert graph.rejections[0].reason == "chi-square gate" and graph.rejections[0].kind == kind
    assert graph.rejections[0].mahalanobis_sq > graph.rejections[0].threshold


def test_late_relative_pose_attaches_between_keyframes(two_agent_square: Scenario) -> None:
    graph = FleetGraph()
    for agent_id, truth in two_agent_square.truth.items():
        graph.add_agent(agent_id, truth[0])
    feed(graph, two_agent_square, odom_sigmas=np.array([0.01, 0.01, 0.01]), range_sigma_m=None)
    late = _relative(two_agent_square, "b", "a", 23)  # stamp 2.3 s is no keyframe
    assert graph.add_relative_pose(late) == "committed"
    np.testing.assert_allclose(
        graph.latest_estimates()["a"].xyt, two_agent_square.truth["a"][-1], atol=1e-6
    )


def test_unmerged_agent_merges_after_consistent_relative_poses(
    two_agent_square: Scenario,
) -> None:
    graph = FleetGraph(GraphConfig(merge_min_consistent=2))
    graph.add_agent("a", two_agent_square.truth["a"][0])
    graph.add_agent("b")
    feed(
        graph,
        two_agent_square,
        odom_sigmas=np.array([0.01, 0.01, 0.01]),
        range_sigma_m=None,
        steps=40,
    )
    before = graph.latest_estimates()["b"]
    assert before.merge_state == "unmerged" and before.frame == "start:b"
    T_b0, T_b40 = (gtsam.Pose2(*two_agent_square.truth["b"][t]) for t in (0, 40))
    T_start_b = T_b0.between(T_b40)  # b's own frame is its start pose
    assert_poses_close(before.xyt, [T_start_b.x(), T_start_b.y(), T_start_b.theta()], atol=1e-6)
    assert graph.add_relative_pose(_relative(two_agent_square, "a", "b", 20)) == "pending"
    assert graph.add_relative_pose(_relative(two_agent_square, "a", "b", 40)) == "merged"
    info = graph.merge_info("b")
    assert info.state == "merged" and info.frame == WORLD_FRAME
    assert info.merged_by == ["2 consistent relative poses"]
    after = graph.latest_estimates()["b"]
    assert_poses_close(after.xyt, two_agent_square.truth["b"][40], atol=1e-4)
    assert np.all(np.linalg.eigvalsh(after.cov_xyt) > 0)


def test_an_agent_merged_twice_keeps_no_anchor_of_its_first_frame() -> None:
    """c joins b's frame, then b's frame joins the world: on noiseless data every estimate is
    then the truth, which a weak anchor left in c's first merged coordinates would pull off
    (found on mixed sim seed 2010: it turned the world group by 5-7 degrees)."""
    from graph_scenarios import make_scenario, square_controls

    square = square_controls()
    starts = {"a": [0.0, 0.0, 0.0], "b": [0.5, 3.0, 0.3], "c": [-4.0, 1.0, -1.0]}
    controls = {"a": square, "b": [(v, -w) for v, w in square], "c": [(0.8, 0.35)] * len(square)}
    scenario = make_scenario({k: np.array(v) for k, v in starts.items()}, controls)
    graph = FleetGraph(GraphConfig(merge_min_consistent=2))
    graph.add_agent("a", scenario.truth["a"][0])
    graph.add_agent("b")
    graph.add_agent("c")
    feed(graph, scenario, odom_sigmas=np.array([0.01, 0.01, 0.01]), range_sigma_m=None, steps=60)
    assert graph.add_relative_pose(_relative(scenario, "b", "c", 20)) == "pending"
    assert graph.add_relative_pose(_relative(scenario, "b", "c", 40)) == "merged"
    assert graph.merge_info("c").frame == graph.merge_info("b").frame != WORLD_FRAME
    assert graph.add_relative_pose(_relative(scenario, "a", "b", 30)) == "pending"
    assert graph.add_relative_pose(_relative(scenario, "a", "b", 50)) == "merged"
    assert graph.merge_info("c").merged_by == ["2 consistent relative poses"] * 2
    estimates = graph.latest_estimates()
    for agent in "abc":
        assert estimates[agent].frame == WORLD_FRAME
        assert_poses_close(estimates[agent].xyt, scenario.truth[agent][60], atol=1e-6)


def test_unmerged_agent_merges_after_ranges(square_and_arc: Scenario) -> None:
    graph = FleetGraph(GraphConfig(**_one_range_every(0.3)))
    graph.add_agent("a", square_and_arc.truth["a"][0])
    graph.add_agent("b")
    feed(graph, square_and_arc, odom_sigmas=np.array([0.01, 0.01, 0.01]), range_sigma_m=0.02)
    info = graph.merge_info("b")
    assert info.state == "merged" and info.merged_by == ["16 ranges"]
    estimate = graph.latest_estimates()["b"]
    assert_poses_close(estimate.xyt, square_and_arc.truth["b"][-1], atol=1e-3)
    assert estimate.frame == WORLD_FRAME


def _world_a_and_unknown_b_ranging(
    scenario: Scenario,
    *,
    reach_m: float,
    order: tuple[str, str],
    config: GraphConfig | None = None,
) -> FleetGraph:
    """a anchored at its true start, b in its own frame; exact odometry, and a range (sigma
    0.1 m, named in `order`) at every step where they are within reach_m."""
    graph = FleetGraph(config or GraphConfig(**_one_range_every(0.3)))
    graph.add_agent("a", scenario.truth["a"][0])
    graph.add_agent("b")
    _feed_ranging(graph, scenario, range(1, len(scenario.stamps_s)), reach_m, order)
    return graph


def _feed_ranging(
    graph: FleetGraph, scenario: Scenario, steps: range, reach_m: float, order: tuple[str, str]
) -> int:
    """`_world_a_and_unknown_b_ranging`'s packets at `steps`; returns the ranges sent."""
    sent = 0
    for t in steps:
        stamp_s = float(scenario.stamps_s[t])
        for agent in "ab":
            graph.add_odometry(agent, stamp_s, scenario.deltas[agent][t - 1], TINY_COV)
        true_m = float(np.hypot(*(scenario.truth["a"][t, :2] - scenario.truth["b"][t, :2])))
        if true_m < reach_m:
            graph.add_range(*order, stamp_s, true_m, 0.1)
            sent += 1
    graph.update()
    return sent


def _b_drives_18_m_towards_a() -> Scenario:
    a = square_controls(2.0, laps=3)
    b = [(1.0, 0.0)] * 180 + [(0.8, 0.35)] * (len(a) - 180)
    starts = {"a": np.zeros(3), "b": np.array([20.0, 1.0, np.pi])}
    return make_scenario(starts, {"a": a, "b": b})


def test_range_merge_gates_the_sigma_where_b_ranged_not_at_b_s_origin() -> None:
    """b drives 18 m towards a before it comes within radio reach (8 m), so its frame origin
    is far from every range: a heading sigma of 0.067 rad is 1.14 m at the origin but 0.15 m
    where b ranged. The gate is the sigma where b ranged (`gating.point_sigma_m`, as the
    front-end's frame rule): b merges on 20 ranges. With the sigma at the origin (before,
    held-out lidar mixed 10003's a1 unmerged, session 11) it waited for 32."""
    scenario = _b_drives_18_m_towards_a()
    graph = _world_a_and_unknown_b_ranging(scenario, reach_m=8.0, order=("a", "b"))
    assert graph.merge_info("b").merged_by == ["20 ranges"]
    assert_poses_close(graph.latest_estimates()["b"].xyt, scenario.truth["b"][-1], atol=1e-3)


def test_a_range_fit_with_residuals_past_its_sigmas_is_gated_scaled() -> None:
    """Ranges with 1.8x the noise they declare: the fit's covariance, which holds the declared
    noise only, is scaled by its chi-square per degree of freedom (`variance_factor`) before
    the gates (`graph.range_merge_scale_by_residuals`), so b merges on more ranges, never on
    fewer. In the graph the excess comes from the positions the fit takes as exact: fresh lidar
    outdoor 22004 (session 20) merged a frame 2.5 m off where it ranged on an unscaled fit of
    whitened RMS 1.22. With the declared noise the merges are the same either way."""
    scenario = _b_drives_18_m_towards_a()

    def merged_on(noise_m: float, seed: int, scaled: bool) -> int:
        rng = np.random.default_rng(seed)
        cfg = GraphConfig(**_one_range_every(0.3), range_merge_scale_by_residuals=scaled)
        graph = FleetGraph(cfg)
        graph.add_agent("a", scenario.truth["a"][0])
        graph.add_agent("b")
        for t in range(1, len(scenario.stamps_s)):
            stamp_s = float(scenario.stamps_s[t])
            for agent in "ab":
                graph.add_odometry(agent, stamp_s, scenario.deltas[agent][t - 1], TINY_COV)
            true_m = float(np.hypot(*(scenario.truth["a"][t, :2] - scenario.truth["b"][t, :2])))
            if true_m < 8.0:
                graph.add_range("a", "b", stamp_s, true_m + rng.normal(0.0, noise_m), 0.1)
        (reason,) = graph.merge_info("b").merged_by
        return int(reason.split()[0])

    loud = [(merged_on(0.18, k, False), merged_on(0.18, k, True)) for k in range(6)]
    assert all(scaled >= plain for plain, scaled in loud)
    assert sum(scaled > plain for plain, scaled in loud) >= 3
    assert all(merged_on(0.1, k, False) == merged_on(0.1, k, True) for k in range(2))


def test_ranges_between_those_a_merge_fits_wait_and_are_committed_with_it() -> None:
    """b ranges a every 0.1 s. Across frames the graph keeps all of them
    (`range_min_interval_across_frames_s` 0.1), but the alignment fits only those
    `range_merge_interval_s` (0.3 s) apart, so b merges on the same 20 ranges as a graph that
    keeps only those; the ones in between wait, and the merge commits them too. Then, in one
    frame, ranges are thinned to 0.5 s again. Until session 15 the graph dropped them (one
    range per 0.5 s per pair): on radio, where ranges are all there is, mixed 18001's a2, a3
    and a5 then ended 2.4-2.6 m off instead of about 1 m. A graph restored from a state
    exported while they wait ends the same."""
    scenario = _b_drives_18_m_towards_a()
    order, reach_m = ("a", "b"), 8.0
    sparse = _world_a_and_unknown_b_ranging(scenario, reach_m=reach_m, order=order)
    config = GraphConfig(range_min_interval_across_frames_s=0.1, range_merge_interval_s=0.3)
    dense = FleetGraph(config)
    dense.add_agent("a", scenario.truth["a"][0])
    dense.add_agent("b")
    half, merged_at = 150, 178  # b is in reach from step 121 and merges at 178
    sent = _feed_ranging(dense, scenario, range(1, half), reach_m, order)
    assert dense.merge_info("b").state == "unmerged"
    assert dense.counts()["ranges_buffered_unfitted"] > 0
    restored = FleetGraph.from_state(export_state(dense), config=config)
    for graph in (dense, restored):
        before = sent + _feed_ranging(graph, scenario, range(half, merged_at + 1), reach_m, order)
        counts = graph.counts()
        assert graph.merge_info("b").merged_by == ["20 ranges"]
        assert counts["ranges_buffered"] == sparse.counts()["ranges_buffered"] == 20
        assert counts["ranges"] == before and "ranges_thinned" not in counts  # every one
        after = _feed_ranging(graph, scenario, range(merged_at + 1, len(scenario.stamps_s)),
                              reach_m, order)  # fmt: skip
        counts = graph.counts()
        assert counts["ranges"] + counts["ranges_thinned"] == before + after
        assert 0.15 * after < counts["ranges"] - before < 0.25 * after  # one in 5: 0.5 s
        assert_poses_close(graph.latest_estimates()["b"].xyt, scenario.truth["b"][-1], atol=1e-3)
    assert restored.counts() == dense.counts()
    for agent in "ab":  # a restored iSAM2 is rebuilt from the factors: equal to rounding
        assert_poses_close(restored.trajectory(agent).xyt, dense.trajectory(agent).xyt, atol=1e-9)


def test_the_range_merge_fits_read_a_range_s_fit_value_and_commit_the_range() -> None:
    """`add_range(..., fit=(d, s))`: the merge fits read (d, s) while the frames differ, and the
    factor is the range itself (`fusion.two_way_ranges = "combine_after_fit"`: a two-way pair's
    mean committed, its first direction fitted). b's ranges to a carry noise of 0.1 m in each
    direction. Fitting the first direction merges b on the ranges a graph of that direction
    alone merges on, and it ends where a graph of the means alone ends, which merges sooner
    (its sigma is 0.2 / sqrt 2). A state exported while the ranges wait keeps their fit values:
    a graph restored from it ends the same."""
    scenario = _b_drives_18_m_towards_a()
    rng = np.random.default_rng(3)
    stamps = scenario.stamps_s
    true_m = np.hypot(*(scenario.truth["a"][:, :2] - scenario.truth["b"][:, :2]).T)
    first_m = true_m + rng.normal(0.0, 0.2, len(stamps))
    mean_m = 0.5 * (first_m + true_m + rng.normal(0.0, 0.2, len(stamps)))
    sigma_mean_m = 0.2 / np.sqrt(2)

    def new_graph() -> FleetGraph:
        graph = FleetGraph(GraphConfig(**_one_range_every(0.3)))
        graph.add_agent("a", scenario.truth["a"][0])
        graph.add_agent("b")
        return graph

    def feed_steps(graph: FleetGraph, steps: range, kind: str) -> None:
        for t in steps:
            for agent in "ab":
                graph.add_odometry(agent, float(stamps[t]), scenario.deltas[agent][t - 1], TINY_COV)
            if true_m[t] >= 8.0:
                continue
            if kind == "first":
                graph.add_range("a", "b", float(stamps[t]), first_m[t], 0.2)
            elif kind == "mean":
                graph.add_range("a", "b", float(stamps[t]), mean_m[t], sigma_mean_m)
            else:
                fit = (first_m[t], 0.2)
                graph.add_range("a", "b", float(stamps[t]), mean_m[t], sigma_mean_m, fit)
        graph.update()

    graphs = {kind: new_graph() for kind in ("first", "mean", "fitted")}
    everything = range(1, len(stamps))
    for kind in ("first", "mean"):
        feed_steps(graphs[kind], everything, kind)
    half = 150  # in reach from step 121; the first direction merges later
    feed_steps(graphs["fitted"], range(1, half), "fitted")
    assert graphs["fitted"].merge_info("b").state == "unmerged"
    state = export_state(graphs["fitted"])
    graphs["restored"] = FleetGraph.from_state(state, config=graphs["fitted"].config)
    assert state["version"] == 4 and len(state["pending_ranges"]) >= 5
    # a version 3 state's rows have no fit values: its fits read the ranges themselves
    old = {**state, "version": 3, "pending_ranges": [r[:6] for r in state["pending_ranges"]]}
    waiting = FleetGraph.from_state(old, config=graphs["fitted"].config)._pending_ranges
    assert [(r.fit_range_m, r.fit_sigma_m) for r in waiting] == [
        (r[4], r[5]) for r in state["pending_ranges"]
    ]
    assert all(r[6] != r[4] for r in state["pending_ranges"])
    # a row's length is its version's: 8 values from version 4 on, 6 before
    rows = state["pending_ranges"]
    for version, bad in ((4, [r[:6] for r in rows]), (3, rows), (4, [r[:7] for r in rows])):
        with pytest.raises(GraphStateError, match=f"of {len(bad[0])} values in a version"):
            FleetGraph.from_state(
                {**state, "version": version, "pending_ranges": bad},
                config=graphs["fitted"].config,
            )
    for kind in ("fitted", "restored"):
        feed_steps(graphs[kind], range(half, len(stamps)), "fitted")
    merged_by = {kind: graph.merge_info("b").merged_by for kind, graph in graphs.items()}
    assert merged_by["fitted"] == merged_by["restored"] == merged_by["first"]
    assert merged_by["mean"] != merged_by["first"]  # the means alone merge on fewer
    assert int(merged_by["mean"][0].split()[0]) < int(merged_by["first"][0].split()[0])
    committed = {kind: _committed_ranges(graph) for kind, graph in graphs.items()}
    assert len(committed["first"]) == len(committed["mean"]) > 60
    np.testing.assert_array_equal(committed["fitted"], committed["mean"])  # the means
    np.testing.assert_array_equal(committed["restored"], committed["mean"])
    assert not np.isin(committed["fitted"], committed["first"]).any()
    end = {kind: graph.latest_estimates()["b"].xyt for kind, graph in graphs.items()}
    assert_poses_close(end["restored"], end["fitted"], atol=1e-9)


def test_a_range_with_a_bad_fit_value_is_refused_before_anything_changes() -> None:
    """A refused range leaves the pair's thinning as it was: the same range without the bad
    fit value is then kept, not thinned."""
    graph = FleetGraph()
    graph.add_agent("a", np.zeros(3))
    graph.add_agent("b")
    for agent in "ab":
        graph.add_odometry(agent, 0.1, np.array([0.1, 0.0, 0.0]), TINY_COV)
    for bad in ((3.0, -1.0), (np.nan, 0.1), (3.0, np.inf), (3.0,)):
        with pytest.raises(InputError, match="fit value"):
            graph.add_range("a", "b", 0.1, 3.0, 0.1, bad)  # type: ignore[arg-type]
    assert graph.add_range("a", "b", 0.1, 3.0, 0.1) == "buffered"


def _committed_ranges(graph: FleetGraph) -> np.ndarray:
    """The measured range_m of the graph's range factors, sorted."""
    state = export_state(graph)
    rows = zip(state["factor_ints"], state["factor_floats"], strict=True)
    return np.sort([floats[0] for ints, floats in rows if ints[0] == _RANGE])


@pytest.mark.parametrize("order", [("a", "b"), ("b", "a")])
def test_a_range_merge_gates_the_moved_frame_whichever_agent_a_range_names_first(
    order: tuple[str, str],
) -> None:
    """The world agent a circles 15 m from b, which loiters near its own start. `_merge` moves
    b's frame into the world in either order, so the gate is the sigma where b ranged, on the
    transform that moves b. Before session 12, a range sent as (b, a) gated T_b_world where a
    ranged in b's frame instead: the heading sigma times 15 m, and b merged at 36 ranges, not
    28 (held-out lidar outdoor 13003's a4 stayed unmerged)."""
    a = square_controls(4.0, laps=6)
    starts = {"a": np.array([30.0, 0.0, 0.0]), "b": np.array([45.0, 0.0, 2.0])}
    scenario = make_scenario(starts, {"a": a, "b": [(0.4, 0.6)] * len(a)})
    graph = _world_a_and_unknown_b_ranging(scenario, reach_m=20.0, order=order)
    assert graph.merge_info("b").merged_by == ["28 ranges"]
    assert_poses_close(graph.latest_estimates()["b"].xyt, scenario.truth["b"][-1], atol=1e-3)


@pytest.mark.parametrize("per_pair", [False, True])
def test_each_frame_pair_keeps_its_own_window_of_ranges(per_pair: bool) -> None:
    """While the world agent a and b range (b merges on 28 ranges alone, as in the test
    above), two unknown agents c and d, standing still, range each other at the same rate:
    their alignment is never determined. In one 32-range buffer for all pairs each pair keeps
    16, and b's fits never see more: it stays unmerged. Per frame pair (the default since
    session 21) b merges on 28, exact (fresh radio outdoor 22004's a1 stalled so at 21)."""
    a = square_controls(4.0, laps=1)
    starts = {
        "a": np.array([30.0, 0.0, 0.0]),
        "b": np.array([45.0, 0.0, 2.0]),
        "c": np.array([100.0, 0.0, 0.0]),
        "d": np.array([103.0, 0.0, 1.0]),
    }
    still = [(0.0, 0.0)] * len(a)
    scenario = make_scenario(starts, {"a": a, "b": [(0.4, 0.6)] * len(a), "c": still, "d": still})
    config = GraphConfig(
        **_one_range_every(0.3), merge_buffer_size=32, range_buffer_per_frame_pair=per_pair
    )
    graph = FleetGraph(config)
    graph.add_agent("a", scenario.truth["a"][0])
    for agent in "bcd":
        graph.add_agent(agent)
    for t in range(1, 120):
        stamp_s = float(scenario.stamps_s[t])
        for agent in "abcd":
            graph.add_odometry(agent, stamp_s, scenario.deltas[agent][t - 1], TINY_COV)
        for pair in (("a", "b"), ("c", "d")):
            true_m = np.hypot(*(scenario.truth[pair[0]][t, :2] - scenario.truth[pair[1]][t, :2]))
            graph.add_range(*pair, stamp_s, float(true_m), 0.1)
        graph.update()
    assert graph.counts()["ranges_overflowed"] > 0  # the bound holds either way
    assert graph.merge_info("c").state == graph.merge_info("d").state == "unmerged"
    if not per_pair:
        assert graph.merge_info("b").state == "unmerged"
        return
    assert graph.merge_info("b").merged_by == ["28 ranges"]
    assert_poses_close(graph.latest_estimates()["b"].xyt, scenario.truth["b"][119], atol=1e-3)


@pytest.mark.parametrize("per_pair", [False, True])
def test_a_merge_fits_the_ranges_it_pooled_without_waiting_for_a_new_one(per_pair: bool) -> None:
    """b and c range with the world agent a one after the other (11 ranges each, under the 12
    a fit needs), then with each other (8), then none. Two relative poses merge b and c; their
    frame now holds 22 ranges with the world, and the newest 16 of them are fitted at once: b
    and c join the world, exact, with no range after the merge. Before session 11 neither
    happened and both stayed in their own frame (held-out indoor 12001: a2-a4 unmerged, lidar
    and radio).
    With one 16-range buffer for all pairs (`range_buffer_per_frame_pair` off) the oldest 14
    go to the overflow, and the 8 b-c ranges the merge committed make room for the 8 newest
    of them. Per frame pair, no pair passes 16 before the merge; the joined pair's oldest 6 go
    to the overflow at the merge."""
    controls = square_controls(2.0, laps=4)
    n = len(controls)
    starts = {"a": np.zeros(3), "b": np.array([0.5, 3.0, 0.3]), "c": np.array([-3.0, 1.0, 1.0])}
    arcs = {"b": [(0.8, 0.35)] * n, "c": [(0.6, -0.3)] * n}
    scenario = make_scenario(starts, {"a": controls, **arcs})
    config = GraphConfig(
        **_one_range_every(1.0), merge_buffer_size=16, range_buffer_per_frame_pair=per_pair
    )
    graph = FleetGraph(config)
    graph.add_agent("a", scenario.truth["a"][0])
    graph.add_agent("b")
    graph.add_agent("c")
    for t in range(1, n + 1):
        stamp_s = float(scenario.stamps_s[t])
        for agent in "abc":
            graph.add_odometry(agent, stamp_s, scenario.deltas[agent][t - 1], TINY_COV)
        k = t // 10 if t % 10 == 0 else 0  # one range a second: a-b, then a-c, then b-c
        pair = ("a", "b") if 0 < k <= 11 else ("a", "c") if 11 < k <= 22 else ("b", "c")
        if 0 < k <= 30:
            true_m = float(
                np.hypot(*(scenario.truth[pair[0]][t, :2] - scenario.truth[pair[1]][t, :2]))
            )
            graph.add_range(*pair, stamp_s, true_m, 0.05)
    graph.update()
    counts = graph.counts()
    assert counts.get("ranges_overflowed", 0) == (0 if per_pair else 14)
    assert "merges" not in counts
    graph.add_relative_pose(_relative(scenario, "b", "c", n - 20))
    assert graph.add_relative_pose(_relative(scenario, "b", "c", n - 1)) == "merged"
    assert graph.merge_info("b").merged_by == ["16 ranges"]
    assert graph.merge_info("c").merged_by == ["2 consistent relative poses", "16 ranges"]
    counts = graph.counts()
    assert counts["ranges_overflowed"] == (6 if per_pair else 14)
    assert counts.get("ranges_returned_from_overflow", 0) == (0 if per_pair else 8)
    assert counts["ranges"] == 30  # every range: the overflowed ones too, after the merge
    for agent in "bc":
        assert_poses_close(
            graph.latest_estimates()[agent].xyt, scenario.truth[agent][-1], atol=1e-3
        )


def test_ambiguous_range_alignment_is_refused(two_agent_square: Scenario) -> None:
    """Mirror-symmetric squares give two exact range alignments: b must stay unmerged."""
    graph = FleetGraph(GraphConfig(**_one_range_every(0.3)))
    graph.add_agent("a", two_agent_square.truth["a"][0])
    graph.add_agent("b")
    feed(graph, two_agent_square, odom_sigmas=np.array([0.01, 0.01, 0.01]), range_sigma_m=0.02)
    assert graph.merge_info("b").state == "unmerged"
    assert graph.counts()["range_alignments_refused"] > 0
    assert graph.latest_estimates()["b"].frame == "start:b"


@pytest.mark.parametrize("overflow", [0, 1000])
def test_ranges_pushed_out_of_the_merge_buffer_are_committed_after_the_merge(
    two_agent_square: Scenario, overflow: int
) -> None:
    """Mirror-symmetric squares never align on ranges, so b's ranges pile up unmerged; once two
    relative poses merge b, every one of them becomes a factor, not only the newest
    `merge_buffer_size` (held-out radio outdoor 9003, 2026-12-14: the dropped ones left a5
    2.07 m off). `merge_overflow_size` 0 is the old behaviour: the rest are dropped."""
    config = GraphConfig(
        **_one_range_every(0.3),
        merge_buffer_size=8,
        merge_overflow_size=overflow,
    )
    graph = FleetGraph(config)
    graph.add_agent("a", two_agent_square.truth["a"][0])
    graph.add_agent("b")
    feed(graph, two_agent_square, odom_sigmas=np.array([0.01, 0.01, 0.01]), range_sigma_m=0.02)
    counts = graph.counts()
    buffered = counts["ranges_buffered"]
    assert graph.merge_info("b").state == "unmerged" and counts.get("ranges", 0) == 0
    assert buffered > 2 * config.merge_buffer_size
    assert counts["ranges_overflowed"] == buffered - config.merge_buffer_size
    # a graph restored from the plain-data state of a rebase carries the overflow too
    graph.update()
    restored = FleetGraph.from_state(export_state(graph), config=config)
    last = len(two_agent_square.stamps_s) - 1
    kept = min(buffered, config.merge_buffer_size + overflow)
    for g in (graph, restored):
        g.add_relative_pose(_relative(two_agent_square, "a", "b", last - 10))
        assert g.add_relative_pose(_relative(two_agent_square, "a", "b", last)) == "merged"
        counts = g.counts()
        assert counts["ranges"] == kept
        assert counts.get("ranges_dropped_unmerged", 0) == buffered - kept
    np.testing.assert_allclose(
        restored.latest_estimates()["b"].xyt, graph.latest_estimates()["b"].xyt, atol=1e-9
    )


def test_input_errors_say_how_to_fix_them(two_agent_square: Scenario) -> None:
    graph = FleetGraph()
    graph.add_agent("a", np.zeros(3))
    graph.add_agent("b", np.ones(3))
    with pytest.raises(InputError, match="already registered"):
        graph.add_agent("a")
    with pytest.raises(GraphError, match="add_agent"):
        graph.add_odometry("zz", 0.1, np.zeros(3), TINY_COV)
    graph.add_odometry("a", 0.1, np.zeros(3), TINY_COV)
    with pytest.raises(InputError, match="stamp order"):
        graph.add_odometry("a", 0.1, np.zeros(3), TINY_COV)
    with pytest.raises(InputError, match="odometry up to"):
        graph.add_range("a", "b", 0.1, 1.0, 0.1)


def test_relative_pose_older_than_the_odometry_history_is_refused() -> None:
    """Stamps within `odometry_history_s` of the agent's latest attach; older ones are refused."""
    graph = FleetGraph(GraphConfig(odometry_history_s=2.0, keyframe_distance_m=0.5))
    graph.add_agent("a", np.zeros(3))
    step = np.array([0.03, 0.0, 0.0])  # 0.3 m/s: a keyframe every ~17 packets
    for k in range(1, 101):
        graph.add_odometry("a", 0.1 * k, step, TINY_COV)
    graph.update()

    def loop(stamp_a_s: float) -> RelativePoseMeasurement:
        dx = (10.0 - stamp_a_s) * 0.3
        return RelativePoseMeasurement(
            "a", "a", stamp_a_s, 10.0, np.array([dx, 0.0, 0.0]), TINY_COV, provenance="test"
        )

    assert graph.add_relative_pose(loop(8.3)) == "committed"  # 1.7 s back, between keyframes
    assert graph.add_relative_pose(loop(7.7)) == "rejected"  # 2.3 s back
    assert graph.rejections[-1].reason == "stamp not in the odometry history of the agent"


def test_odometry_history_stays_bounded_without_keyframes() -> None:
    """An agent that never moves far enough for a keyframe keeps a bounded history."""
    graph = FleetGraph(GraphConfig(odometry_history_s=1.0))
    graph.add_agent("a", np.zeros(3))
    for k in range(1, 3001):
        graph.add_odometry("a", 0.01 * k, np.zeros(3), TINY_COV)
    state = graph._state  # noqa: SLF001 - memory is what is asserted
    stamps_us, _, _ = state.history(graph._agents["a"].index)  # noqa: SLF001
    # 101 packets lie within the 1 s horizon; a full row drops older ones, else doubles
    assert len(stamps_us) <= 2 * 101 and state.history_capacity <= 256
    assert stamps_us[-1] == 30_000_000 and (np.diff(stamps_us) == 10_000).all()
    assert graph.counts()["keyframes"] == 1


def test_latest_estimate_between_keyframes_is_keyframe_composed_with_odometry() -> None:
    """latest_estimates = iSAM2 keyframe pose (x) the pending odometry, covariance to first order
    with Pose2.compose's Jacobians, as gtsam computes it."""
    rng = np.random.default_rng(4)
    graph = FleetGraph(GraphConfig(keyframe_distance_m=100.0, keyframe_angle_rad=100.0))
    start = np.array([1.0, -2.0, 0.4])
    graph.add_agent("a", start)
    prior = graph.latest_estimates()["a"]
    T, P = gtsam.Pose2(*prior.xyt), prior.cov_xyt
    for k in range(1, 21):
        delta = np.array([0.1, 0.01, 0.05]) + rng.normal(scale=0.01, size=3)
        q = np.diag(rng.uniform(1e-5, 1e-3, size=3))
        graph.add_odometry("a", 0.1 * k, delta, q)
        H1, H2 = np.zeros((3, 3), order="F"), np.zeros((3, 3), order="F")
        T = T.compose(gtsam.Pose2(*delta), H1, H2)
        P = H1 @ P @ H1.T + H2 @ q @ H2.T
    estimate = graph.latest_estimates()["a"]
    assert graph.counts()["keyframes"] == 1
    assert_poses_close(estimate.xyt, np.array([T.x(), T.y(), T.theta()]), atol=1e-12)
    np.testing.assert_allclose(estimate.cov_xyt, P, rtol=1e-9, atol=1e-15)


def test_latest_poses_are_the_latest_estimates_without_covariances(
    two_agent_square: Scenario, noisy_odometry: np.ndarray
) -> None:
    graph = FleetGraph()
    graph.add_agent("a", two_agent_square.truth["a"][0])
    graph.add_agent("b", two_agent_square.truth["b"][0])
    rng = np.random.default_rng(4)
    feed(graph, two_agent_square, odom_sigmas=noisy_odometry, range_sigma_m=0.1, rng=rng)
    poses, estimates = graph.latest_poses(), graph.latest_estimates()
    assert set(poses) == set(estimates) == {"a", "b"}
    for agent_id, pose in poses.items():
        est = estimates[agent_id]
        assert np.array_equal(pose.xyt, est.xyt)  # bit for bit, pending odometry included
        assert (pose.stamp_s, pose.frame) == (est.stamp_s, est.frame)
    assert graph.counts()["keyframes"] < len(two_agent_square.stamps_s)  # some odometry pending
