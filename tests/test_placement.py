"""`gpc bench placement`: the best an agent's ranges and odometry can place it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from api.errors import InputError
from gpc_server.bench.placement import placement_bound
from gpc_server.config import GPCConfig
from gpc_server.datasets import load_dataset

SPEC = "sim:world=indoor,sensor=radio,agents=3,steps=200,known_start=first"


@pytest.fixture(scope="module")
def run():
    return load_dataset(f"{SPEC},seed=1", GPCConfig())


def test_more_ranges_place_an_agent_more_tightly(run) -> None:
    cfg = GPCConfig(fusion={"two_way_ranges": "first"})  # a stamp's second range is thinned
    every, graph_rate, merge_rate = (
        placement_bound(run, "a1", cfg, range_interval_s=s) for s in (0.0, None, 0.5)
    )
    # every range of the pair, either direction, within the span
    raw = sum(1 for p in run.packets for r in p.ranges if {p.agent_id, r.to_agent} == {"a0", "a1"})
    assert every.ranges == raw > graph_rate.ranges > merge_rate.ranges >= 3
    assert graph_rate.ranged_to == ("a0",)  # the known start, by default
    medians = [float(np.median(b.sigma_xy_m)) for b in (every, graph_rate, merge_rate)]
    assert medians[0] < medians[1] < medians[2]
    assert len(every.stamps_s) == len(every.sigma_xy_m) == len(every.error_xy_m)
    out = graph_rate.to_json()
    assert out["poses"] == len(graph_rate.stamps_s)
    assert out["gate_sigma_m"] == cfg.graph.range_merge_max_sigma_m
    assert out["sigma_xy_m"]["median"] == pytest.approx(medians[1], abs=1e-4)
    assert out["median_sigma_within_gate"] == (medians[1] <= out["gate_sigma_m"])
    # "combine" and the default "combine_after_fit" commit a stamp's two-way pair as one range
    # (`combine_two_way_ranges`): as many ranges as one direction at the graph's rate, the
    # information of both
    for two_way in ("combine", "combine_after_fit"):
        combined = placement_bound(run, "a1", GPCConfig(fusion={"two_way_ranges": two_way}))
        assert combined.ranges == graph_rate.ranges
        assert float(np.median(combined.sigma_xy_m)) < medians[1]
    assert GPCConfig().fusion.two_way_ranges == "combine_after_fit"


def test_bad_requests_say_what_to_name(run) -> None:
    cfg = GPCConfig()
    with pytest.raises(InputError, match="the run has a0, a1, a2"):
        placement_bound(run, "a9", cfg)
    with pytest.raises(InputError, match="--to a1"):
        placement_bound(run, "a1", cfg, ranged_to=("a1",))
    with pytest.raises(InputError, match="at least 3"):
        placement_bound(run, "a1", cfg, until_s=0.05)
    unknown = load_dataset(f"{SPEC.replace('first', 'none')},seed=1", cfg)
    with pytest.raises(InputError, match="--to"):
        placement_bound(unknown, "a1", cfg)


def test_the_cli_prints_the_bound(tmp_path: Path) -> None:
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "gpc_server.cli",
            "bench",
            "placement",
            "--agent",
            "a1",
            "--seed",
            "1",
            "--spec",
            SPEC.removeprefix("sim:"),
            "--json",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["agent"] == "a1" and out["ranged_to"] == ["a0"] and out["seed"] == 1
    assert set(out["sigma_xy_m"]) == {"start", "p10", "median", "p90", "end"}
    bad = subprocess.run(
        [sys.executable, "-m", "gpc_server.cli", "bench", "placement", "--agent", "zz", "--json"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert bad.returncode != 0 and "agent 'zz'" in bad.stderr


def test_the_graph_fit_of_an_unmerged_frame_reads_the_graphs_own_ranges() -> None:
    """`graph_frame_fit` (`gpc bench placement --graph-fit`): after 10 s a2 is still in its own
    frame with 101 ranges to the world. The drift-aware fit counts its dead reckoning, so it is
    less sure than the rigid fit of the same ranges, and its residuals match their covariance."""
    from gpc_server.bench.placement import graph_frame_fit

    cfg = GPCConfig()
    run = load_dataset(
        "sim:world=indoor,sensor=radio,agents=3,steps=100,known_start=first,seed=1", cfg
    )
    fit = graph_frame_fit(run, "a2", cfg)
    assert fit["frame"] == "start:a2" and fit["ranges"] == 101
    rigid, gls = fit["rigid"], fit["drift_aware"]
    assert gls["sigma_at_centroid_m"] > rigid["sigma_at_centroid_m"]
    assert gls["sigma_theta_rad"] > rigid["sigma_theta_rad"]
    assert 0.8 < gls["chi2_per_range"] < 1.25
    assert gls["error_at_centroid_m"] < 3 * gls["sigma_at_centroid_m"]
    # relative to a0's keyframe at the ranges' median stamp (5 s): on this run T is less
    # uncertain there than in the world, whose own uncertainty a0's poses share
    relative = fit["drift_aware_relative"]
    assert relative["reference"] == "a0 at 5.000 s" and relative["converged"]
    assert relative["sigma_at_centroid_m"] < gls["sigma_at_centroid_m"]
    assert relative["error_at_centroid_m"] < 3 * relative["sigma_at_centroid_m"]
    # after 5 s (--until-s) the graph holds half the ranges and knows the frame far less
    early = graph_frame_fit(run, "a2", cfg, until_s=5.0)
    assert early["ranges"] == 51
    assert early["drift_aware"]["sigma_at_centroid_m"] > 2 * gls["sigma_at_centroid_m"]
    with pytest.raises(InputError, match="merged into the world"):
        graph_frame_fit(run, "a0", cfg)
    with pytest.raises(InputError, match="no fleet graph"):
        graph_frame_fit(run, "a2", cfg, method="dead-reckoning")


def test_position_cov_moves_each_body_frame_block_to_the_frames_axes() -> None:
    """GTSAM's Pose2 marginals are right perturbations, T Exp(xi): a small xi moves the position
    by R xi_xy (checked on gtsam itself), so two poses' joint position covariance is
    R_i C_ij R_j^T, cross terms included."""
    import gtsam

    from gpc_server.bench.placement import position_cov

    poses = np.array([[1.0, 2.0, 0.7], [-3.0, 0.5, -2.2]])
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6))
    joint = A @ A.T
    for xyt in poses:  # the convention, on gtsam: d position / d xi_xy = R
        T, eps = gtsam.Pose2(*xyt), 1e-7
        moved = [(T.retract(eps * e).translation() - T.translation()) / eps for e in np.eye(3)]
        c, s = np.cos(xyt[2]), np.sin(xyt[2])
        np.testing.assert_allclose(np.array(moved).T, [[c, -s, 0], [s, c, 0]], atol=1e-6)
    cov = position_cov(poses, joint)
    for i, j in ((0, 0), (0, 1), (1, 1)):
        ci, si, cj, sj = (f(poses[k, 2]) for k in (i, j) for f in (np.cos, np.sin))
        R_i, R_j = np.array([[ci, -si], [si, ci]]), np.array([[cj, -sj], [sj, cj]])
        want = R_i @ joint[3 * i : 3 * i + 2, 3 * j : 3 * j + 2] @ R_j.T
        np.testing.assert_allclose(cov[2 * i : 2 * i + 2, 2 * j : 2 * j + 2], want, atol=1e-12)


def _seeded_poses(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """n poses spread over 10 m with any heading, and a random joint covariance (3n, 3n)."""
    poses = np.column_stack([rng.uniform(-5, 5, (n, 2)), rng.uniform(-np.pi, np.pi, n)])
    A = rng.normal(size=(3 * n, 3 * n)) * 0.1
    return poses, A @ A.T


def test_positions_in_the_frame_of_a_pose_linearise_what_gtsam_retract_does() -> None:
    """q_i = T_ref^-1 t_i: its Jacobian in every pose's tangent (T Exp(xi)), by central
    differences of gtsam's own retract, gives the same covariance J C J^T; q_ref is 0 and so is
    its covariance."""
    import gtsam

    from gpc_server.bench.placement import positions_in_frame_of

    rng = np.random.default_rng(3)
    n, ref, eps = 4, 2, 1e-6
    poses, joint = _seeded_poses(rng, n)
    q, cov = positions_in_frame_of(poses, joint, ref)

    def positions(xyt: np.ndarray) -> np.ndarray:
        T_ref = gtsam.Pose2(*xyt[ref])
        return np.concatenate([T_ref.transformTo(gtsam.Point2(x, y)) for x, y, _ in xyt])

    jac = np.zeros((2 * n, 3 * n))
    for i in range(n):
        for d in range(3):
            moved = []
            for sign in (1.0, -1.0):
                xyt = poses.copy()
                xi = np.zeros(3)
                xi[d] = sign * eps
                T = gtsam.Pose2(*poses[i]).retract(xi)
                xyt[i] = [T.x(), T.y(), T.theta()]
                moved.append(positions(xyt))
            jac[:, 3 * i + d] = (moved[0] - moved[1]) / (2 * eps)
    np.testing.assert_allclose(q.ravel(), positions(poses), atol=1e-12)
    np.testing.assert_allclose(cov, jac @ joint @ jac.T, atol=1e-7)
    np.testing.assert_allclose(q[ref], 0.0, atol=1e-12)
    np.testing.assert_allclose(cov[2 * ref : 2 * ref + 2, :], 0.0, atol=1e-12)


def test_a_drift_aware_fit_in_a_poses_frame_is_consistent_about_that_frame() -> None:
    """The world side's estimated positions as seen from one of its poses, with the covariance
    `positions_in_frame_of` gives them: over seeded trials whose true poses are drawn about the
    estimates from their joint marginal (gtsam's retract), the drift-aware fit's T_ref_B has a
    mean NEES near 3 against the truth's T_ref^-1 T_world_B. With the reference's own term
    left out of the covariance (a mutation) it is overconfident; the world fit's NEES against
    T_world_B is near 3 too."""
    import gtsam

    from gpc_server.bench.placement import position_cov, positions_in_frame_of
    from graph import gating

    rng = np.random.default_rng(5)
    n, ref, trials = 30, 7, 200
    poses = np.column_stack([rng.uniform(-10, 10, (n, 2)), rng.uniform(-np.pi, np.pi, n)])
    # three shared factors (x, y loadings 0.1 m, heading 0.01 rad) and each pose's own noise
    A = rng.normal(size=(3 * n, 3)) * np.tile([0.1, 0.1, 0.01], n)[:, None]
    joint = A @ A.T + np.kron(np.eye(n), np.diag([0.03, 0.03, 0.003]) ** 2)
    lower = np.linalg.cholesky(joint)
    T_wb = gtsam.Pose2(1.0, -2.0, 0.4)
    p_b = np.column_stack([np.linspace(0, 6, n), 0.2 * np.arange(n)])
    cov_b = np.zeros((2 * n, 2 * n))
    sigmas = np.full(n, 0.1)
    q, cov_q = positions_in_frame_of(poses, joint, ref)
    jac_own = np.zeros((2 * n, 3 * n))  # only each pose's own term: the reference's left out
    for i, (_, _, theta) in enumerate(poses):
        c, s = np.cos(theta - poses[ref, 2]), np.sin(theta - poses[ref, 2])
        jac_own[2 * i : 2 * i + 2, 3 * i : 3 * i + 2] = [[c, -s], [s, c]]
    mutated = jac_own @ joint @ jac_own.T
    T_ref = gtsam.Pose2(*poses[ref])
    p_a, cov_a = poses[:, :2], position_cov(poses, joint)
    nees: dict[str, list[float]] = {"relative": [], "mutated": [], "world": []}

    def error(T: gtsam.Pose2, truth: gtsam.Pose2, cov: np.ndarray) -> float:
        xi = gtsam.Pose2.Logmap(truth.between(T))
        return float(xi @ np.linalg.solve(cov, xi))

    for _ in range(trials):
        xi = (lower @ rng.normal(size=3 * n)).reshape(n, 3)
        true_poses = [gtsam.Pose2(*poses[i]).retract(xi[i]) for i in range(n)]
        world_b = np.array([T_wb.transformFrom(gtsam.Point2(*p)) for p in p_b])
        true_a = np.array([[P.x(), P.y()] for P in true_poses])
        ranges = np.linalg.norm(true_a - world_b, axis=1) + rng.normal(0, sigmas)
        rigid = gating.align_frames_from_ranges(p_a, p_b, ranges, sigmas)
        world = gating.align_frames_from_ranges_gls(
            p_a, cov_a, p_b, cov_b, ranges, sigmas, rigid.T_A_B
        )
        truth_rel = true_poses[ref].between(T_wb)
        nees["world"].append(error(world.T_A_B, T_wb, world.cov_xyt))
        for name, cov in (("relative", cov_q), ("mutated", mutated)):
            fit = gating.align_frames_from_ranges_gls(
                q, cov, p_b, cov_b, ranges, sigmas, T_ref.between(world.T_A_B)
            )
            nees[name].append(error(fit.T_A_B, truth_rel, fit.cov_xyt))
    mean = {name: float(np.mean(v)) for name, v in nees.items()}
    assert 2.4 < mean["relative"] < 3.6, mean
    assert 2.4 < mean["world"] < 3.6, mean
    assert mean["mutated"] > 6, mean
