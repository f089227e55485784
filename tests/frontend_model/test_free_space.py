"""The free-space check of a frame hypothesis (`gpc_server/frontend/free_space.py`) and the tests
that a range-only frame hypothesis passes before it may merge (`frame_hypothesis.py`)."""

from __future__ import annotations

import numpy as np
from synthetic_scans import lidar2d_scan

from api.schemas import Lidar2DParams
from frontend_model.scans import lidar2d_points
from gpc_server import se2
from gpc_server.frontend.frame_hypothesis import (
    FrameHypothesis,
    agreeing,
    fit_verdict,
    free_space_verdict,
)
from gpc_server.frontend.free_space import free_space_consistency
from gpc_server.frontend.settings import FrameHypothesisSettings

# an L-shaped hall: 20 m x 8 m with a 8 m x 6 m wing on its left
HALL = np.array([[0.0, 0.0], [20.0, 0.0], [20.0, 8.0], [8.0, 8.0], [8.0, 14.0], [0.0, 14.0]])
PARAMS = Lidar2DParams()


def _scans(path_xyt: np.ndarray, T_frame: np.ndarray, rng: np.random.Generator) -> list:
    """Scans taken along a path (world poses), returned as (pose in a frame whose world pose is
    T_frame, sensor-frame points); ranges with 2 cm noise."""
    out = []
    for pose in path_xyt:
        r = lidar2d_scan(HALL, pose, PARAMS).astype(float)
        r = np.where(r > 0, r + rng.normal(0, 0.02, r.shape), 0.0)
        out.append((se2.between(T_frame, pose), lidar2d_points(r, PARAMS)[:, :2]))
    return out


def _paths() -> tuple[np.ndarray, np.ndarray]:
    """A in the wing's corner of the hall, B at the far end: never within 6 m of each other."""
    a = np.array([[2.0 + 0.5 * k, 4.0, 0.3 * k] for k in range(8)])
    b = np.array([[13.0 + 0.7 * k, 3.0 + 0.2 * k, np.pi - 0.2 * k] for k in range(8)])
    return a, b


def test_true_hypothesis_is_consistent_and_a_turned_one_is_not():
    rng = np.random.default_rng(0)
    path_a, path_b = _paths()
    T_w_B = np.array([5.0, -3.0, 1.1])  # frame B's origin in the world (= frame A)
    scans_a = _scans(path_a, np.zeros(3), rng)
    scans_b = _scans(path_b, T_w_B, rng)  # poses in frame B
    place = lambda T: [(se2.compose(T, p), pts) for p, pts in scans_b]  # noqa: E731
    true = free_space_consistency(scans_a, place(T_w_B))
    # the rotation by pi of B's path about its middle, which ranges from an agent on the path's
    # perpendicular bisector cannot tell from the truth (the "mirror" of a range-only fit)
    mid = path_b[:, :2].mean(axis=0)
    turn = se2.compose(np.array([*mid, np.pi]), np.array([*-mid, 0.0]))
    turned = free_space_consistency(scans_a, place(se2.compose(turn, T_w_B)))
    shifted = free_space_consistency(scans_a, place(se2.compose(np.array([3.0, 2.0, 0]), T_w_B)))
    s = FrameHypothesisSettings()
    assert true.support >= s.min_support and true.violation_frac <= 0.02
    assert free_space_verdict(true, s) == "passed"
    assert turned.violation_frac > 0.3 and free_space_verdict(turned, s) == "free"
    assert shifted.violation_frac > 0.3 and free_space_verdict(shifted, s) == "free"


def test_disjoint_views_give_no_support():
    rng = np.random.default_rng(1)
    path_a, path_b = _paths()
    scans_a = _scans(path_a, np.zeros(3), rng)
    scans_b = [
        (se2.compose(np.array([200.0, 0.0, 0.0]), p), q)
        for p, q in _scans(path_b, np.zeros(3), rng)
    ]
    check = free_space_consistency(scans_a, scans_b)
    assert check.support == 0 and check.violations == 0
    assert free_space_verdict(check, FrameHypothesisSettings()) == "support"


def test_a_path_through_a_wall_is_a_violation():
    rng = np.random.default_rng(2)
    path_a, _ = _paths()
    scans_a = _scans(path_a, np.zeros(3), rng)
    # one B pose on the hall's left wall (x = 0), with no points of its own
    check = free_space_consistency(scans_a, [(np.array([0.0, 4.0, 0.0]), np.zeros((0, 2)))])
    assert check.pose_in_wall == 1 and check.violations == 1


def test_fit_gates():
    s = FrameHypothesisSettings()
    assert fit_verdict(1.0, 0.3, 0.05, 50.0, s) == "passed"
    assert fit_verdict(3.0, 0.3, 0.05, 50.0, s) == "rms"
    assert fit_verdict(1.0, 2.0, 0.05, 50.0, s) == "sigma"
    assert fit_verdict(1.0, 0.3, 0.5, 50.0, s) == "sigma"
    assert fit_verdict(1.0, 0.3, 0.05, 2.0, s) == "gap"


def _hyp(stamp_s: float, T: np.ndarray) -> FrameHypothesis:
    return FrameHypothesis(
        "world", "B", stamp_s, T, np.eye(3) * 0.01, 30, 1.0, 0.3, 0.05, 50.0, None, "passed"
    )


def test_agreement_over_time_needs_distinct_agreeing_fits():
    s = FrameHypothesisSettings(min_agreeing=3)
    ref = np.array([10.0, 0.0, 0.0])
    T = np.array([1.0, 2.0, 0.1])
    good = [_hyp(t, T + [0.1 * k, 0, 0.01 * k]) for k, t in enumerate((10.0, 12.0, 14.0))]
    assert len(agreeing(good, ref, s)) == 3
    # fits less than every_s apart count once
    crowded = [_hyp(t, T) for t in (13.0, 13.5, 14.0)]
    assert agreeing(crowded, ref, s) == []
    # a heading 10 degrees off moves B's reference pose 1.7 m at 10 m: it does not agree
    off = [good[0], _hyp(12.0, T + [0, 0, np.radians(10)]), good[2]]
    assert agreeing(off, ref, s) == []
    # too old
    old = [_hyp(0.0, T), _hyp(2.0, T), _hyp(14.0, T)]
    assert agreeing(old, ref, s) == []
    # the default asks for two: one passed fit alone never merges
    default = FrameHypothesisSettings()
    assert agreeing(good[:1], ref, default) == [] and len(agreeing(good[:2], ref, default)) == 2


B_FAR = ((15.5, 7.5, 0.0), 0.35, -0.1)  # circles about (15.5, 4): 5.7 m from a's at the least


def _run_front_end(
    b_world: np.ndarray, b_motion: tuple = B_FAR
) -> tuple[list, dict, dict[str, np.ndarray]]:
    """Agent a (known start) and b (unknown frame) circle 9-15 m apart in the hall for 40 s,
    ranging at 10 Hz; scans every 2 s, b's taken in `b_world` (the hall, or a contradicting
    room); the world group's estimate is the truth, b's its dead reckoning. The learned, ring
    and hypothesis searches are off: only the frame hypotheses can emit anything."""
    from two_agent_evidence import DT_S, unicycle_truth

    from api.schemas import AgentSpec, MeasurementPacket, Odometry, Pose2D, RangeMeasurement, Scan
    from gpc_server.config import GPCConfig
    from gpc_server.frontend.pipeline import GPCFrontEnd
    from gpc_server.frontend.settings import FrontEndSettings
    from graph.types import WORLD_FRAME, PoseEstimate

    motion = {"a": ((4.0, 5.0, 0.0), 0.3, 0.1), "b": b_motion}
    truth = unicycle_truth(motion, 400)
    off = dict(top_k=0, in_reach_k=0, ring_k=0, hypothesis_k=0, prior_k=0)
    settings = FrontEndSettings(frame_hypothesis=FrameHypothesisSettings(enabled=True), **off)
    fe = GPCFrontEnd(GPCConfig(frontend=settings))
    specs = {
        "a": AgentSpec(agent_id="a", sensor=PARAMS, start_pose=Pose2D(x=4.0, y=5.0, theta=0.0)),
        "b": AgentSpec(agent_id="b", sensor=PARAMS),
    }
    for spec in specs.values():
        fe.add_agent(spec)
    now = [0.0]

    def estimates() -> dict:
        t = now[0]
        k = int(round(t / DT_S))
        xyt = {"a": truth["a"][k], "b": fe.evidence.pose("b", t)}
        frame = {"a": WORLD_FRAME, "b": "start:b"}
        return {x: PoseEstimate(x, t, xyt[x], np.eye(3), frame[x], "unmerged") for x in xyt}

    fe.estimates = estimates
    emitted = []
    for k in range(len(truth["a"])):
        now[0] = t = k * DT_S
        for x, other in (("a", "b"), ("b", "a")):
            d = float(np.hypot(*(truth[x][k, :2] - truth[other][k, :2])))
            odo = Odometry(v_mps=motion[x][1], omega_radps=motion[x][2], dt_s=DT_S) if k else None
            fe.record(
                MeasurementPacket(
                    agent_id=x,
                    seq=k,
                    stamp_s=t,
                    odometry=odo,
                    ranges=[RangeMeasurement(to_agent=other, range_m=d)],
                )
            )
        if k % 20 == 0:
            for x, world in (("a", HALL), ("b", b_world)):
                r = lidar2d_scan(world, truth[x][k], PARAMS)
                emitted += fe.observe(x, t, Scan(kind="lidar2d", ranges_m=r), specs[x])
    return emitted, fe.counts, truth


def test_a_ranged_agent_that_shares_no_view_merges_when_free_space_agrees():
    emitted, counts, truth = _run_front_end(HALL)
    assert counts.get("frame_passed", 0) >= FrameHypothesisSettings().min_agreeing
    assert len(emitted) >= 2 and {m.provenance for m in emitted} == {"gpc:range+free_space"}
    for m in emitted:
        k = int(round(m.stamp_a_s / 0.1))
        true = se2.between(truth["a"][k], truth["b"][k])
        assert np.hypot(*(m.T_a_b_xyt[:2] - true[:2])) < 0.3
        assert abs(float(se2.wrap_angle(m.T_a_b_xyt[2] - true[2]))) < np.radians(2.0)


def test_the_same_ranges_do_not_merge_when_the_scans_contradict_them():
    # b's scans come from the hall turned by 90 degrees about b's circle: the ranges fit as well
    # as before, but b's walls then stand where a saw through
    turn = se2.compose(np.array([15.5, 4.0, np.pi / 2]), np.array([-15.5, -4.0, 0.0]))
    turned = se2.compose(turn, np.column_stack([HALL, np.zeros(len(HALL))]))[:, :2]
    emitted, counts, _ = _run_front_end(turned)
    assert emitted == []
    assert counts.get("frame_free", 0) >= 3 and counts.get("frame_passed", 0) == 0


def test_a_hypothesis_that_brings_the_views_together_is_left_to_the_scans():
    # b circles about (6, 4.4), a about (4, 8): their keyframes come within the learned search's
    # reach, where a verified scan match is the more exact evidence
    emitted, counts, _ = _run_front_end(HALL, ((6.0, 6.5, 0.0), 0.25, -0.12))
    assert emitted == [] and counts.get("frame_passed", 0) == 0
    # every fit past the gates is left to the scans. Two circles leave a rival minimum: its
    # gap stays under the gate's 11.34 until about 60 ranges, so the gate refuses most of the 16
    # fits first (`gating._translation_starts` finds that rival since session 17; before, 3 or
    # more fits went on to "near")
    gated = sum(counts.get(f"frame_{v}", 0) for v in ("rms", "sigma", "gap"))
    assert counts.get("frame_near", 0) == counts["frame_fits"] - gated >= 2
