"""graph.lie: identities on seeded poses and covariances."""

import gtsam
import numpy as np
import pytest
from scipy.stats import chi2

from graph import gating
from graph.lie import inverse_cov_xyt, position_cov, positions_in_frame_of, right_cov_from_xyt_cov


def _pose_and_cov(seed: int) -> tuple[gtsam.Pose2, np.ndarray]:
    rng = np.random.default_rng(seed)
    T = gtsam.Pose2(*rng.uniform(-50, 50, 2), rng.uniform(-np.pi, np.pi))
    L = rng.normal(size=(3, 3))
    return T, L @ L.T + 0.1 * np.eye(3)


@pytest.mark.parametrize("seed", range(5))
def test_inverse_cov_maps_a_right_perturbation_of_t_to_that_of_its_inverse(seed: int) -> None:
    """(T Exp(xi))^-1 = T^-1 Exp(eta) with eta = -Ad_T xi to first order, so cov(eta) is
    Ad_T cov Ad_T^T; and the inverse's inverse gives the covariance back."""
    T, cov = _pose_and_cov(seed)
    xi = 1e-6 * np.random.default_rng(seed + 100).normal(size=3)
    eta = gtsam.Pose2.Logmap(T.inverse().between(T.compose(gtsam.Pose2.Expmap(xi)).inverse()))
    np.testing.assert_allclose(eta, -T.AdjointMap() @ xi, rtol=0, atol=1e-10)
    back = inverse_cov_xyt(T.inverse(), inverse_cov_xyt(T, cov))
    np.testing.assert_allclose(back, cov, rtol=1e-9, atol=1e-9)
    assert inverse_cov_xyt(T, cov)[2, 2] == pytest.approx(cov[2, 2])  # heading: unchanged


@pytest.mark.parametrize("seed", range(5))
def test_a_parameter_covariance_maps_to_the_right_perturbation_of_the_pose(seed: int) -> None:
    """Pose2(p + d) = T Exp(xi) with xi = M d to first order: the map under
    `right_cov_from_xyt_cov`, checked on finite differences; the heading is unchanged."""
    T, cov = _pose_and_cov(seed)
    p, eps = np.array([T.x(), T.y(), T.theta()]), 1e-7
    M = np.column_stack(
        [gtsam.Pose2.Logmap(T.between(gtsam.Pose2(*(p + eps * e)))) / eps for e in np.eye(3)]
    )
    np.testing.assert_allclose(right_cov_from_xyt_cov(T, cov), M @ cov @ M.T, rtol=1e-5, atol=1e-6)
    assert right_cov_from_xyt_cov(T, cov)[2, 2] == pytest.approx(cov[2, 2])


def test_position_cov_moves_each_body_frame_block_to_the_frames_axes() -> None:
    """GTSAM's Pose2 marginals are right perturbations, T Exp(xi): a small xi moves the position
    by R xi_xy (checked on gtsam itself), so two poses' joint position covariance is
    R_i C_ij R_j^T, cross terms included."""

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


@pytest.mark.parametrize("seed", [5, 6])
def test_a_drift_aware_fit_in_a_poses_frame_is_consistent_about_that_frame(seed: int) -> None:
    """The world side's estimated positions as seen from one of its poses, with the covariance
    `positions_in_frame_of` gives them: over seeded trials whose true poses are drawn about the
    estimates from their joint marginal (gtsam's retract), the drift-aware fit's T_ref_B has a
    mean NEES against the truth's T_ref^-1 T_world_B inside chi2(3 N) / N's 99.9 % interval,
    widened by 10 % for the fit's linearisation (seed 6 is the highest of seeds 1-10); so has
    the world fit against T_world_B. With the reference's own term left out of the covariance
    (a mutation) the relative fit is overconfident, far above that interval."""
    rng = np.random.default_rng(seed)
    n, ref, trials = 30, 7, 300
    poses = np.column_stack([rng.uniform(-10, 10, (n, 2)), rng.uniform(-np.pi, np.pi, n)])
    # three shared factors (x, y loadings 0.05 m, heading 0.005 rad) and each pose's own noise
    A = rng.normal(size=(3 * n, 3)) * np.tile([0.05, 0.05, 0.005], n)[:, None]
    joint = A @ A.T + np.kron(np.eye(n), np.diag([0.02, 0.02, 0.002]) ** 2)
    lower = np.linalg.cholesky(joint)
    T_wb = gtsam.Pose2(1.0, -2.0, 0.4)
    p_b = np.column_stack([np.linspace(0, 6, n), 0.2 * np.arange(n)])
    world_b = np.array([T_wb.transformFrom(gtsam.Point2(*p)) for p in p_b])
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
        true_a = np.array([[P.x(), P.y()] for P in true_poses])
        ranges = np.linalg.norm(true_a - world_b, axis=1) + rng.normal(0, sigmas)
        rigid = gating.align_frames_from_ranges(p_a, p_b, ranges, sigmas)
        world = gating.align_frames_from_ranges_gls(
            p_a, cov_a, p_b, cov_b, ranges, sigmas, rigid.T_A_B
        )
        nees["world"].append(error(world.T_A_B, T_wb, world.cov_xyt))
        for name, cov in (("relative", cov_q), ("mutated", mutated)):
            fit = gating.align_frames_from_ranges_gls(
                q, cov, p_b, cov_b, ranges, sigmas, T_ref.between(world.T_A_B)
            )
            nees[name].append(error(fit.T_A_B, true_poses[ref].between(T_wb), fit.cov_xyt))
    mean = {name: float(np.mean(v)) for name, v in nees.items()}
    low = chi2.ppf(0.0005, 3 * trials) / trials * 0.9
    high = chi2.ppf(0.9995, 3 * trials) / trials * 1.1
    assert low < mean["relative"] < high, mean
    assert low < mean["world"] < high, mean
    assert mean["mutated"] > 2 * high, mean
