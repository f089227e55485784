"""Metrics as statements on seeded fleets: known offsets, known transforms, chi-square NEES."""

from __future__ import annotations

import io
import json
from collections.abc import Callable, Mapping

import gtsam
import numpy as np
import pytest
from numpy.typing import ArrayLike

from api.errors import InputError
from gpc_server import se2
from gpc_server.metrics import (
    CHI2_95_3DOF,
    align_xy,
    ape,
    evaluate,
    nees,
    nees_stats,
    nees_xyt,
    rmse_m,
    rpe,
    truth_in_world_of,
)
from gpc_server.trajectory import Trajectory, read_tum, write_tum

Fleet = dict[str, Trajectory]


def square_path(n: int, side_m: float, start_xy: tuple[float, float]) -> np.ndarray:
    """(n, 3) poses driving counter-clockwise round a square, heading along the path."""
    s = np.linspace(0.0, 4.0 * side_m, n, endpoint=False)
    leg, along = np.divmod(s, side_m)
    corners = np.array([[0, 0], [side_m, 0], [side_m, side_m], [0, side_m]], dtype=float)
    directions = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]], dtype=float)
    xy = corners[leg.astype(int)] + along[:, None] * directions[leg.astype(int)] + start_xy
    return np.column_stack([xy, se2.wrap_angle(leg * np.pi / 2)])


@pytest.fixture
def two_agent_square() -> Fleet:
    """Ground truth: two agents on 4 m squares, 80 poses each at 10 Hz."""
    stamps_s = 100.0 + 0.1 * np.arange(80)
    return {
        "a0": Trajectory(stamps_s, square_path(80, 4.0, (0.0, 0.0))),
        "a1": Trajectory(stamps_s, square_path(80, 4.0, (10.0, -3.0))),
    }


def with_poses(gt: Fleet, xyt_of: dict[str, np.ndarray], **kwargs: object) -> Fleet:
    return {a: Trajectory(gt[a].stamps_s, xyt_of[a], **kwargs) for a in gt}  # type: ignore[arg-type]


def test_rmse_of_a_constant_offset_equals_the_offset(two_agent_square: Fleet) -> None:
    offset = np.array([0.3, -0.4, 0.2])
    est = with_poses(two_agent_square, {a: t.xyt + offset for a, t in two_agent_square.items()})
    result = rmse_m(est, two_agent_square)
    assert result.rmse_m == pytest.approx(0.5, abs=1e-12)
    assert result.per_agent_m == pytest.approx({"a0": 0.5, "a1": 0.5}, abs=1e-12)
    assert result.n_poses == 160 and result.n_poses_own_frame == 0


def test_rmse_pools_squared_errors_over_agents_as_eq_20(two_agent_square: Fleet) -> None:
    xyt = {"a0": two_agent_square["a0"].xyt + [1.0, 0, 0], "a1": two_agent_square["a1"].xyt}
    result = rmse_m(with_poses(two_agent_square, xyt), two_agent_square)
    assert result.rmse_m == pytest.approx(np.sqrt(0.5), abs=1e-12)


def gaussian_fleet(seed: int, n: int, cov_scale: float = 1.0) -> tuple[Fleet, Fleet]:
    """Estimates with per-pose random SPD covariances P and T_gt = T_est Exp(xi), xi ~ N(0, P).

    The reported covariance is cov_scale * P, so cov_scale = 1 is a consistent estimator.
    """
    rng = np.random.default_rng(seed)
    stamps_s = np.arange(n, dtype=float)
    est_xyt = np.column_stack([rng.uniform(-20, 20, (n, 2)), rng.uniform(-np.pi, np.pi, n)])
    factor = rng.normal(0.0, 0.2, (n, 3, 3))
    cov = factor @ np.swapaxes(factor, 1, 2) + np.diag([0.01, 0.01, 0.001])
    xi = np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.standard_normal((n, 3)))
    gt_xyt = se2.compose(est_xyt, se2.exp(xi))
    est = {"a0": Trajectory(stamps_s, est_xyt, cov_scale * cov)}
    return est, {"a0": Trajectory(stamps_s, gt_xyt)}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_nees_of_gaussian_samples_is_chi_square_3(seed: int) -> None:
    est, gt = gaussian_fleet(seed, n=3000)
    stats, per_agent = nees(est, gt)
    assert stats.anees_bounds_95 is not None and stats.nees_mean is not None
    lo, hi = stats.anees_bounds_95
    assert lo < 3.0 < hi and hi - lo < 0.3
    assert lo <= stats.nees_mean <= hi
    assert stats.inside_7815_frac == pytest.approx(0.95, abs=0.015)
    assert per_agent["a0"].nees_mean == stats.nees_mean


def test_overconfident_covariance_falls_above_the_anees_bounds() -> None:
    est, gt = gaussian_fleet(3, n=3000, cov_scale=0.5)
    stats, _ = nees(est, gt)
    assert stats.anees_bounds_95 is not None and stats.nees_mean is not None
    assert stats.nees_mean > stats.anees_bounds_95[1]
    assert stats.nees_mean == pytest.approx(6.0, rel=0.1)


def test_nees_uses_gtsam_logmap_of_the_between_pose() -> None:
    est, gt = gaussian_fleet(4, n=20)
    e, g = est["a0"], gt["a0"]
    assert e.cov_xyt is not None
    expected = []
    for p, q, cov in zip(e.xyt, g.xyt, e.cov_xyt, strict=True):
        err = gtsam.Pose2.Logmap(gtsam.Pose2(*p).between(gtsam.Pose2(*q)))
        expected.append(err @ np.linalg.solve(cov, err))
    np.testing.assert_allclose(nees_xyt(e.xyt, g.xyt, e.cov_xyt), expected, rtol=1e-9)


def test_nees_stats_bounds_and_threshold() -> None:
    assert abs(CHI2_95_3DOF - 7.815) < 1e-3
    stats = nees_stats(np.array([1.0, 7.8, 7.9, 3.3]))
    assert stats.inside_7815_frac == 0.75 and stats.n_poses == 4 and stats.dof == 3
    assert stats.anees_bounds_95 == pytest.approx((4.4 / 4, 23.337 / 4), abs=1e-3)
    assert nees_stats(np.zeros(0)).nees_mean is None


def rigidly_moved(
    gt: Fleet, T_est_world_xyt: Mapping[str, ArrayLike], frame: str = "world"
) -> Fleet:
    return {
        a: Trajectory(t.stamps_s, se2.compose(T_est_world_xyt[a], t.xyt), frame=frame)
        for a, t in gt.items()
    }


@pytest.mark.parametrize("seed", [0, 1])
def test_fleet_alignment_recovers_a_rigid_transform_of_the_whole_fleet(
    seed: int, two_agent_square: Fleet
) -> None:
    rng = np.random.default_rng(seed)
    T_est_world = np.array([*rng.uniform(-5, 5, 2), rng.uniform(-np.pi, np.pi)])
    est = rigidly_moved(two_agent_square, {"a0": T_est_world, "a1": T_est_world})
    result = ape(est, two_agent_square, alignment="fleet")
    T = result.T_world_est_xyt["a0"]
    assert T is not None
    np.testing.assert_allclose(se2.compose(T, T_est_world), 0.0, atol=1e-9)
    assert result.fleet is not None and result.fleet.max_m < 1e-9
    unaligned_m = rmse_m(est, two_agent_square).rmse_m
    assert unaligned_m is not None and unaligned_m > 0.1  # RMSE is never aligned


def test_per_agent_alignment_absorbs_what_fleet_alignment_cannot(two_agent_square: Fleet) -> None:
    transforms = {"a0": np.array([1.0, 2.0, 0.3]), "a1": np.array([-2.0, 0.5, -1.0])}
    est = rigidly_moved(two_agent_square, transforms)
    per_agent = ape(est, two_agent_square, alignment="per_agent")
    fleet = ape(est, two_agent_square, alignment="fleet")
    assert per_agent.fleet is not None and per_agent.fleet.max_m < 1e-9
    assert fleet.fleet is not None and fleet.fleet.rmse_m > 0.5


def test_align_xy_is_none_for_a_single_position() -> None:
    assert align_xy(np.zeros((5, 2)), np.ones((5, 2))) is None


def test_rpe_ignores_a_rigid_offset_and_measures_a_scale_error() -> None:
    stamps_s = np.arange(41, dtype=float)
    gt_xyt = np.column_stack([0.25 * np.arange(41), np.zeros(41), np.zeros(41)])
    gt = {"a0": Trajectory(stamps_s, gt_xyt)}
    shifted = {"a0": Trajectory(stamps_s, se2.compose([3.0, -1.0, 0.7], gt_xyt))}
    stretched = {"a0": Trajectory(stamps_s, gt_xyt * [1.1, 1.0, 1.0])}
    zero, ten_pct = rpe(shifted, gt, delta_m=1.0).fleet, rpe(stretched, gt, delta_m=1.0).fleet
    assert zero is not None and zero.max_m < 1e-9 and zero.n == 10
    assert ten_pct is not None and ten_pct.rmse_m == pytest.approx(0.1, abs=1e-9)
    assert rpe(stretched, gt, delta_m=100.0).fleet is None  # path shorter than delta


def test_own_frame_agents_are_left_out_of_rmse_and_nees_but_scored_per_agent(
    two_agent_square: Fleet,
) -> None:
    cov = np.tile(np.eye(3) * 0.01, (80, 1, 1))
    est = {
        "a0": Trajectory(two_agent_square["a0"].stamps_s, two_agent_square["a0"].xyt, cov),
        "a1": rigidly_moved({"a1": two_agent_square["a1"]}, {"a1": [5.0, 5.0, 1.0]}, "a1/odom")[
            "a1"
        ],
    }
    out = evaluate(est, two_agent_square).to_json()
    assert out["n_poses"] == 80 and out["n_poses_own_frame"] == 80
    assert out["rmse_m"] == pytest.approx(0.0, abs=1e-12)
    assert out["per_agent"]["a1"]["rmse_m"] is None and out["per_agent"]["a1"]["frame"] == "a1/odom"
    assert out["per_agent"]["a1"]["ape"]["fleet"]["rmse_m"] is None
    assert out["per_agent"]["a1"]["ape"]["per_agent"]["max_m"] < 1e-9
    assert out["ape"]["fleet"]["n"] == 80 and out["ape"]["per_agent"]["n"] == 160


def test_to_json_has_the_contract_keys_and_is_plain_json(two_agent_square: Fleet) -> None:
    rng = np.random.default_rng(5)
    est = with_poses(
        two_agent_square,
        {a: t.xyt + rng.normal(0, 0.05, t.xyt.shape) for a, t in two_agent_square.items()},
    )
    metrics = evaluate(est, two_agent_square, alignment="per_agent", rpe_delta_m=2.0)
    out = json.loads(json.dumps(metrics.to_json()))
    keys = {"rmse_m", "nees_mean", "anees_bounds_95", "inside_7815_frac", "n_poses", "ape", "rpe"}
    assert keys <= out.keys() and "per_agent" in out
    assert out["ape"]["default"] == "per_agent" and {"fleet", "per_agent"} <= out["ape"].keys()
    assert out["rpe"]["delta_m"] == 2.0 and out["rpe"]["rmse_m"] > 0.0
    assert out["nees_mean"] is None and out["anees_bounds_95"] is None  # no covariance given
    assert "not divided by the dimension" in out["nees_note"] and out["nees_dof"] == 3
    for agent_id in ("a0", "a1"):
        assert keys <= out["per_agent"][agent_id].keys()
    assert isinstance(out["rmse_m"], float) and out["n_poses"] == 160


def test_nees_json_with_covariance_is_in_bounds_form() -> None:
    est, gt = gaussian_fleet(6, n=200)
    out = evaluate(est, gt).to_json()
    lo, hi = out["anees_bounds_95"]
    assert lo < 3.0 < hi and 0.0 <= out["inside_7815_frac"] <= 1.0
    assert out["per_agent"]["a0"]["nees_mean"] == out["nees_mean"]


def test_rmse_from_tum_files_equals_rmse_in_json(two_agent_square: Fleet) -> None:
    rng = np.random.default_rng(8)
    est = with_poses(
        two_agent_square,
        {a: t.xyt + rng.normal(0, 0.1, t.xyt.shape) for a, t in two_agent_square.items()},
    )
    reread: dict[str, Fleet] = {"est": {}, "gt": {}}
    for name, fleet in (("est", est), ("gt", two_agent_square)):
        for agent_id, traj in fleet.items():
            buffer = io.StringIO()
            write_tum(buffer, traj)
            buffer.seek(0)
            reread[name][agent_id] = read_tum(buffer)
    direct = evaluate(est, two_agent_square).to_json()["rmse_m"]
    assert rmse_m(reread["est"], reread["gt"]).rmse_m == pytest.approx(direct, abs=1e-9)


def test_stamps_match_within_a_microsecond_only(two_agent_square: Fleet) -> None:
    gt = {"a0": two_agent_square["a0"]}
    stamps_s = gt["a0"].stamps_s + np.where(np.arange(80) < 40, 5e-7, 1e-5)
    est = {"a0": Trajectory(stamps_s, gt["a0"].xyt)}
    out = evaluate(est, gt).to_json()
    assert out["n_poses"] == 40 and out["n_poses_unmatched"] == 40


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda est, gt: rmse_m({**est, "ghost": est["a0"]}, gt), r"no ground truth.*ghost"),
        (lambda est, gt: evaluate(est, gt, alignment="best"), r"alignment must be one of"),
        (lambda est, gt: evaluate(est, gt, rpe_delta_m=0.0), r"delta_m must be > 0"),
        (
            lambda est, gt: rmse_m(est, rigidly_moved(gt, dict.fromkeys(gt, np.zeros(3)), "map")),
            r"ground truth of 'a0' is in frame 'map'",
        ),
    ],
)
def test_bad_input_raises_input_error(
    two_agent_square: Fleet, call: Callable[[Fleet, Fleet], object], message: str
) -> None:
    with pytest.raises(InputError, match=message):
        call(two_agent_square, two_agent_square)


def test_truth_in_world_of_an_anchor_is_the_truth_seen_from_its_start() -> None:
    """T_anchor0 o (truth in the anchor's frame) is the truth again, and the anchor's own pose
    at its start is the origin; with no anchor the truth is returned as it is."""
    rng = np.random.default_rng(7)
    stamps = np.arange(20) * 0.1
    truth = {
        a: Trajectory(stamps, np.column_stack([rng.normal(0, 30, (20, 2)), rng.uniform(-3, 3, 20)]))
        for a in ("a0", "a1")
    }
    out = truth_in_world_of(truth, {"agent": "a1", "stamp_s": 0.5})
    np.testing.assert_allclose(out["a1"].xyt[5], [0.0, 0.0, 0.0], atol=1e-12)
    origin = truth["a1"].xyt[5]
    for a in truth:
        back = se2.compose(origin, out[a].xyt)
        np.testing.assert_allclose(back[:, :2], truth[a].xyt[:, :2], atol=1e-9)
        np.testing.assert_allclose(se2.wrap_angle(back[:, 2] - truth[a].xyt[:, 2]), 0.0, atol=1e-12)
    assert truth_in_world_of(truth, None) == truth
    with pytest.raises(InputError, match="world anchor 'a9'"):
        truth_in_world_of(truth, {"agent": "a9", "stamp_s": 0.0})
    with pytest.raises(InputError, match="no pose at its start"):
        truth_in_world_of(truth, {"agent": "a0", "stamp_s": 0.55})
