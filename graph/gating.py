"""Consistency checks run before an inter-agent factor is committed.

Two checks, both chi-square tests on a Mahalanobis distance:
- within one component, the innovation of a relative pose against the current iSAM2 marginals;
- across two components (a merge), pairwise consistency of the frame transforms implied by two
  relative poses, in the style of PCM (Mangelson et al. 2018), and, for ranges, a multi-start
  least-squares alignment of the two frames that must be well conditioned and unambiguous.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import gtsam
import numpy as np
from scipy.optimize import leastsq
from scipy.stats import chi2

from graph.lie import between_jacobians, right_cov_from_xyt_cov, symmetric


@lru_cache(maxsize=64)
def chi2_threshold(probability: float, dof: int) -> float:
    return float(chi2.ppf(probability, dof))


def relative_pose_innovation_sq(
    T_w_a: gtsam.Pose2,
    T_w_b: gtsam.Pose2,
    joint_cov: np.ndarray,
    T_a_b_measured: gtsam.Pose2,
    cov_measured: np.ndarray,
) -> float:
    """e^T S^-1 e, e = Log(h^-1 z), h = T_w_a^-1 T_w_b, S = H P H^T + R; joint_cov 6x6 (a, b)."""
    predicted = T_w_a.between(T_w_b)
    innovation = gtsam.Pose2.Logmap(predicted.between(T_a_b_measured))
    jac_a, jac_b = between_jacobians(T_w_a, T_w_b)
    jac = np.hstack([jac_a, jac_b])  # 3x6
    cov = symmetric(jac @ joint_cov @ jac.T + cov_measured)
    return float(innovation @ np.linalg.solve(cov, innovation))


def implied_frame_transform(
    T_A_a: gtsam.Pose2,
    cov_a: np.ndarray,
    T_B_b: gtsam.Pose2,
    cov_b: np.ndarray,
    T_a_b: gtsam.Pose2,
    cov_a_b: np.ndarray,
) -> tuple[gtsam.Pose2, np.ndarray]:
    """T_A_B = T_A_a T_a_b T_B_b^-1 and its first-order covariance (poses of independent frames)."""
    T_A_B = T_A_a.compose(T_a_b).compose(T_B_b.inverse())
    ad_a = T_a_b.compose(T_B_b.inverse()).inverse().AdjointMap()
    ad_b = T_B_b.AdjointMap()
    cov = ad_a @ cov_a @ ad_a.T + ad_b @ (cov_a_b + cov_b) @ ad_b.T
    return T_A_B, symmetric(cov)


def frame_transforms_distance_sq(
    T_1: gtsam.Pose2, cov_1: np.ndarray, T_2: gtsam.Pose2, cov_2: np.ndarray
) -> float:
    """Mahalanobis distance of two estimates of one frame transform (PCM pairwise check)."""
    error = gtsam.Pose2.Logmap(T_1.between(T_2))
    ad = T_1.between(T_2).inverse().AdjointMap()
    cov = symmetric(ad @ cov_1 @ ad.T + cov_2)
    return float(error @ np.linalg.solve(cov, error))


def point_sigma_m(cov_xyt: np.ndarray, p_b: np.ndarray) -> float:
    """Largest sigma of where T_A_B Exp(xi) puts the point p_b of frame B: the translation
    sigma of a frame transform measured at p_b, not at B's origin (cov_xyt is the
    right-perturbation covariance at B's origin; a heading error moves p_b by |p_b| times it)."""
    A = np.array([[1.0, 0.0, -p_b[1]], [0.0, 1.0, p_b[0]]])  # [I, J p], J = [[0, -1], [1, 0]]
    return float(np.sqrt(max(np.linalg.eigvalsh(A @ cov_xyt @ A.T))))


@dataclass(frozen=True)
class RangeAlignment:
    """T_A_B from ranges between two frames, its covariance, and the fit quality."""

    T_A_B: gtsam.Pose2
    cov_xyt: np.ndarray
    rms_whitened: float
    runner_up_gap: float  # chi-square gap from the best to the best distinct other minimum
    n_ranges: int  # the ranges fitted (variance_factor's degrees of freedom: n - 3)

    @property
    def variance_factor(self) -> float:
        """The a-posteriori variance factor, chi-square over the degrees of freedom (n - 3),
        where it is above 1; else 1.

        `cov_xyt` holds the ranges' noise only: the fit takes the positions it is given as exact.
        In the graph they are dead reckoning and the estimates of merged agents, and their
        errors land in the residuals, so a fit whose residuals run larger than the range sigmas
        is less certain than `cov_xyt` says. Fresh lidar outdoor 22004 (session 20): a fit of 28
        ranges between one pair of agents, whitened RMS 1.22, passed the heading gate at 0.094
        rad and merged a frame 2.5 m off where it ranged (its translation sigma there under 0.5
        m). Scaled, 0.121 rad: refused."""
        dof = self.n_ranges - 3
        if dof <= 0:
            return 1.0
        return max(1.0, self.rms_whitened**2 * self.n_ranges / dof)

    def scaled_cov_xyt(self) -> np.ndarray:
        """`cov_xyt` times `variance_factor`."""
        return self.cov_xyt * self.variance_factor


def _range_residuals(
    params: np.ndarray, p_a: np.ndarray, p_b: np.ndarray, ranges_m: np.ndarray, sigmas_m: np.ndarray
) -> np.ndarray:
    c, s = np.cos(params[2]), np.sin(params[2])
    p_b_in_a = p_b @ np.array([[c, s], [-s, c]]) + params[:2]  # (n, 2): R p + t, row-wise
    return (np.linalg.norm(p_a - p_b_in_a, axis=1) - ranges_m) / sigmas_m


def _range_jacobian(
    params: np.ndarray, p_a: np.ndarray, p_b: np.ndarray, ranges_m: np.ndarray, sigmas_m: np.ndarray
) -> np.ndarray:
    """d `_range_residuals` / d (tx, ty, theta), (n, 3): with u = R p_b + t - p_a, the unit
    vector u / |u| against dt and against dR/dtheta p_b."""
    c, s = np.cos(params[2]), np.sin(params[2])
    u = p_b @ np.array([[c, s], [-s, c]]) + params[:2] - p_a
    unit = u / np.maximum(np.linalg.norm(u, axis=1), 1e-9)[:, None]
    dR_p = p_b @ np.array([[-s, c], [-c, -s]])  # dR/dtheta p_b, row-wise
    J = np.empty((len(p_a), 3))
    J[:, :2] = unit
    J[:, 2] = np.sum(unit * dR_p, axis=1)
    return J / sigmas_m[:, None]


def _translation_starts(
    p_a: np.ndarray, p_b: np.ndarray, ranges_m: np.ndarray, theta: float
) -> list[np.ndarray]:
    """Starting translations of the range fit at heading theta: the one that lines up the two
    centroids, and the trilateration of the ranges at that heading.

    With the heading fixed, q_k = p_a_k - R p_b_k, eq. (3) is |q_k - t| = d_k, so
    2 q_k . t - |t|^2 = |q_k|^2 - d_k^2 is linear in (t, |t|^2): a 3-unknown least squares.
    The centroid start alone puts B's path on top of A's, a configuration no range of agents
    metres apart supports, and can fall into the wrong basin from every heading: held-out radio
    mixed 19001 (session 17), a0 and a5 1-5 m apart over 14 s, all 12 headings went to a
    minimum of cost 33.1 that put a5 1.5 m and 0.16 rad off; the truth's basin (cost 19.9) is
    reached from 3 of the 12 trilateration starts. The front-end merged a5 on that fit (its
    sigma where a5 ranged was 0.07 m), and the fleet merged through a5 ended 3-6 m off."""
    c, s = np.cos(theta), np.sin(theta)
    rot = np.array([[c, -s], [s, c]])
    centroid = p_a.mean(axis=0) - rot @ p_b.mean(axis=0)
    if len(ranges_m) < 3:
        return [centroid]
    q = p_a - p_b @ rot.T
    A = np.column_stack([2.0 * q, -np.ones(len(q))])
    u = np.linalg.lstsq(A, np.sum(q**2, axis=1) - ranges_m**2, rcond=None)[0]
    return [centroid, u[:2]]


def _lm_from(x0: np.ndarray, args: tuple[np.ndarray, ...]) -> tuple[float, np.ndarray]:
    """MINPACK's Levenberg-Marquardt (lmder) on `_range_residuals` from x0: (cost, x).

    The same call, bit for bit, that `least_squares(method="lm")` makes with its defaults
    (tolerances 1e-8, 100 evaluations per unknown, step bound 100, scaling from the Jacobian:
    `tests/graph/test_gating.py`), through `leastsq`, which skips the wrapping that cost
    least_squares as much again as the residuals (a profile of radio indoor 17002, session 17).
    """
    x, _, info, _, _ = leastsq(
        _range_residuals,
        x0,
        args=args,
        Dfun=_range_jacobian,
        full_output=True,
        ftol=1e-8,
        xtol=1e-8,
        gtol=1e-8,
        maxfev=100 * len(x0),
        factor=100.0,
    )
    fvec = info["fvec"]
    return 0.5 * float(fvec @ fvec), x


def align_frames_from_ranges(
    p_a: np.ndarray,
    p_b: np.ndarray,
    ranges_m: np.ndarray,
    sigmas_m: np.ndarray,
    starts: int = 12,
    seeds: tuple[gtsam.Pose2, ...] = (),
) -> RangeAlignment:
    """Least-squares T_A_B with ||p_a_k - T_A_B p_b_k|| = d_k, eq. (3), from `starts` headings
    (each with two translations, `_translation_starts`) and from each of `seeds` (earlier fits).

    p_a, p_b: (n, 2) positions of the two agents in their own frames at the ranging stamps.
    The heading grid alone can miss the global minimum: on held-out radio outdoor 7001 (two
    agents passing within 1-6 m) the 12-range fit was the truth, but at 16 and 20 ranges no
    grid start reached it (cost 7.2 there against 12.3 for the minimum found, 60 degrees off),
    even with 72 headings; started from the 12-range fit, the solver finds it.
    """
    initial = [np.array([T.x(), T.y(), T.theta()]) for T in seeds]
    for theta0 in np.linspace(-np.pi, np.pi, starts, endpoint=False):
        for t0 in _translation_starts(p_a, p_b, ranges_m, theta0):
            initial.append(np.array([t0[0], t0[1], theta0]))
    args = (p_a, p_b, ranges_m, sigmas_m)
    solutions = [_lm_from(x0, args) for x0 in initial]
    solutions.sort(key=lambda fit: fit[0])
    best_cost, best_x = solutions[0]
    jac = _range_jacobian(best_x, *args)
    information = jac.T @ jac
    T = gtsam.Pose2(best_x[0], best_x[1], best_x[2])
    cov = right_cov_from_xyt_cov(T, np.linalg.pinv(information))
    runner_up_gap = np.inf
    for other_cost, other_x in solutions[1:]:
        delta = gtsam.Pose2.Logmap(T.between(gtsam.Pose2(*other_x)))
        if float(delta @ np.linalg.solve(cov + 1e-9 * np.eye(3), delta)) > 9.0:
            runner_up_gap = 2.0 * (other_cost - best_cost)
            break
    rms = float(np.sqrt(2.0 * best_cost / len(ranges_m)))
    return RangeAlignment(
        T_A_B=T, cov_xyt=cov, rms_whitened=rms, runner_up_gap=runner_up_gap, n_ranges=len(ranges_m)
    )


@dataclass(frozen=True)
class DriftAwareAlignment:
    """T_A_B from ranges whose endpoints are uncertain, and correlated: the positions of an
    agent's path in its own frame share its dead-reckoning error. `cov_xyt` is T_A_B's
    right-perturbation covariance at B's origin, `chi2` the ranges' residuals against their
    whole covariance (expected: n_ranges - 3 where the model holds)."""

    T_A_B: gtsam.Pose2
    cov_xyt: np.ndarray
    chi2: float
    n_ranges: int
    converged: bool  # the Gauss-Newton steps fell below 1e-10 within the iterations

    def point_sigma_m(self, p_b: np.ndarray) -> float:
        return point_sigma_m(self.cov_xyt, p_b)


def align_frames_from_ranges_gls(
    p_a: np.ndarray,
    cov_p_a: np.ndarray,
    p_b: np.ndarray,
    cov_p_b: np.ndarray,
    ranges_m: np.ndarray,
    sigmas_m: np.ndarray,
    start: gtsam.Pose2,
    iterations: int = 20,
) -> DriftAwareAlignment:
    """Generalised least squares of eq. (3) for T_A_B, from `start` (a rigid fit's answer).

    `align_frames_from_ranges` takes p_a and p_b as exact. Here they carry their joint
    covariances (2n, 2n), row pairs in the order of the ranges (x, y of range k at 2k, 2k + 1;
    a position ranged twice appears twice, its rows equal): in the graph the marginals of the
    two frames' keyframes, B's in its own frame, which hold its dead reckoning since its
    origin. Linearised at T, residual r_k = |p_a_k - T p_b_k| - d_k has covariance
    S = diag(sigma^2) + J_a C_a J_a^T + J_b C_b J_b^T, and Gauss-Newton minimises r^T S^-1 r.
    With C_a = C_b = 0 it is the rigid fit. Radio mixed 10001's a4 at the run's end (`gpc
    bench placement --graph-fit`, docs/frontend.md, session 28), all 301 ranges the graph holds:
    the rigid fit is 3.13 m and 19.5 degrees off where a4 ranged at sigmas of 0.30 m and 0.036
    rad, inside the merge gates; this one 0.18 m and 1.4 degrees off at 0.74 m and 0.089 rad,
    chi2 / n 0.93."""
    p_a, p_b = np.asarray(p_a, float), np.asarray(p_b, float)
    ranges_m, sigmas_m = np.asarray(ranges_m, float), np.asarray(sigmas_m, float)
    n = len(ranges_m)
    ones = np.ones(n)
    rows = np.arange(n)

    def linearised(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(r, J_T, S) at x: the residuals, their Jacobian in (tx, ty, theta), their covariance."""
        c, s = np.cos(x[2]), np.sin(x[2])
        rot = np.array([[c, -s], [s, c]])
        r = _range_residuals(x, p_a, p_b, ranges_m, ones)
        J_T = _range_jacobian(x, p_a, p_b, ranges_m, ones)
        unit = J_T[:, :2]  # (T p_b - p_a) / |.|: r grows with T p_b, shrinks with p_a
        J_a = np.zeros((n, 2 * n))
        J_b = np.zeros((n, 2 * n))
        J_a[rows, 2 * rows], J_a[rows, 2 * rows + 1] = -unit[:, 0], -unit[:, 1]
        along_b = unit @ rot  # d r / d p_b = unit^T R
        J_b[rows, 2 * rows], J_b[rows, 2 * rows + 1] = along_b[:, 0], along_b[:, 1]
        S = np.diag(sigmas_m**2) + J_a @ cov_p_a @ J_a.T + J_b @ cov_p_b @ J_b.T
        return r, J_T, S

    x = np.array([start.x(), start.y(), start.theta()])
    converged = False
    for _ in range(iterations):
        r, J_T, S = linearised(x)
        S_inv_J = np.linalg.solve(S, J_T)
        step = -np.linalg.solve(J_T.T @ S_inv_J, S_inv_J.T @ r)
        x = x + step
        if np.abs(step).max() < 1e-10:
            converged = True
            break
    r, J_T, S = linearised(x)  # the covariance and chi-square at the answer
    T = gtsam.Pose2(x[0], x[1], x[2])
    cov = right_cov_from_xyt_cov(T, np.linalg.inv(J_T.T @ np.linalg.solve(S, J_T)))
    return DriftAwareAlignment(
        T_A_B=T,
        cov_xyt=cov,
        chi2=float(r @ np.linalg.solve(S, r)),
        n_ranges=n,
        converged=converged,
    )
