"""Batch re-optimisation of the same factors: Levenberg-Marquardt and GNC (gtsam 4.3 names)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal

import gtsam


@dataclass
class BatchProblem:
    """Factors and a good initial guess; `known_inliers` index odometry, priors and ranges.

    `gaussian_graph` holds the same factors with robust kernels stripped: GNC robustifies itself.
    """

    graph: gtsam.NonlinearFactorGraph
    initial: gtsam.Values
    gaussian_graph: gtsam.NonlinearFactorGraph | None = None
    known_inliers: list[int] = field(default_factory=list)


@dataclass(frozen=True)
class BatchResult:
    """Solution; chi2 is 2x GTSAM's graph error (sum of squared whitened residuals)."""

    values: gtsam.Values
    initial_chi2: float
    chi2: float
    iterations: int | None  # None for GNC: the binding does not expose its iteration count
    wall_s: float
    weights: list[float] | None = None  # GNC weights per factor, 1 inlier, 0 outlier


def solve_lm(
    problem: BatchProblem, *, max_iterations: int = 100, relative_error_tol: float = 1e-5
) -> BatchResult:
    """Levenberg-Marquardt from the problem's initial guess."""
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(relative_error_tol)
    start = time.perf_counter()
    optimizer = gtsam.LevenbergMarquardtOptimizer(problem.graph, problem.initial, params)
    values = optimizer.optimize()
    wall_s = time.perf_counter() - start
    return BatchResult(
        values=values,
        initial_chi2=2.0 * problem.graph.error(problem.initial),
        chi2=2.0 * problem.graph.error(values),
        iterations=optimizer.iterations(),
        wall_s=wall_s,
    )


def solve_gnc(
    problem: BatchProblem, *, loss: Literal["tls", "gm"] = "tls", max_iterations: int = 100
) -> BatchResult:
    """Graduated non-convexity over LM, with odometry, priors and ranges marked known inliers."""
    graph = problem.gaussian_graph if problem.gaussian_graph is not None else problem.graph
    params = gtsam.GncLMParams()
    params.setLossType(gtsam.GncLossType.TLS if loss == "tls" else gtsam.GncLossType.GM)
    if max_iterations != params.maxIterations:  # GTSAM prints a warning to stdout on every call
        params.setMaxIterations(max_iterations)
    params.setKnownInliers(problem.known_inliers)
    start = time.perf_counter()
    optimizer = gtsam.GncLMOptimizer(graph, problem.initial, params)
    values = optimizer.optimize()
    wall_s = time.perf_counter() - start
    return BatchResult(
        values=values,
        initial_chi2=2.0 * graph.error(problem.initial),
        chi2=2.0 * graph.error(values),
        iterations=None,
        wall_s=wall_s,
        weights=[float(w) for w in optimizer.getWeights()],
    )
