"""Is a run's estimate its graph's MAP, and is the graph's model true at the truth?
`gpc bench map-check`.

When a change of the factors (a range's sigma, a second range per stamp) makes a run worse,
two causes look alike in the RMSE: the incremental solver stopped short of the factors'
minimum, or the minimum itself moved away from the truth. This runs a graph method over a run,
takes its committed factors (`FleetGraph.batch_problem`), and over the keyframes of the agents
merged into the world frame reports:

- the aligned keyframe RMSE (one SE(2) fit of the positions to the truth, `metrics.align_xy`),
  what LM minimises (`objective`, twice GTSAM's error, robust kernels in) and the chi-square
  without the kernels (`chi2`), at the iSAM2 estimate, at batch Levenberg-Marquardt from it,
  and at batch LM from the truth (in the estimate's world frame, `metrics.truth_in_world_of`;
  the unmerged agents' keyframes as estimated). The three agree when iSAM2 found the one
  minimum there is;
- the chi-square per residual dimension at the truth for each kind of factor among those
  merged keyframes (robust kernels stripped), with their dimensions and count: about 1 for a
  kind whose noise model is right. The wheels' twist covariance has rank 2 plus a small floor,
  so a one-packet odometry factor reads about 2 of its 3 dimensions
  (`odometry_chi2_by_packets` splits them by the packets they span).

Radio mixed 25002 (`known_start=none`), worse with the combined two-way ranges: iSAM2, LM from
it and LM from the truth reach one minimum under either setting, ranges read 1.01 and 1.06 per
dimension at the truth, so that run's minimum moved (docs/frontend.md, session 29).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Mapping
from typing import Any

import gtsam
import numpy as np

from api.errors import InputError
from gpc_server.config import GPCConfig
from gpc_server.metrics import align_xy, truth_in_world_of, world_anchor_of
from gpc_server.runlog import RunLog
from gpc_server.trajectory import Trajectory
from graph.batch import BatchProblem, solve_lm
from graph.fleet_graph import FleetGraph
from graph.types import WORLD_FRAME


def _aligned_rmse_m(values: gtsam.Values, keys: list[int], truth_xy: np.ndarray) -> float:
    est_xy = np.array([[values.atPose2(k).x(), values.atPose2(k).y()] for k in keys])
    T = align_xy(est_xy, truth_xy)
    if T is None:
        raise InputError("the merged agents' keyframes are degenerate: nothing to align")
    c, s = np.cos(T[2]), np.sin(T[2])
    moved = est_xy @ np.array([[c, -s], [s, c]]).T + T[:2]
    return float(np.sqrt(np.mean(np.sum((moved - truth_xy) ** 2, axis=1))))


def map_check(
    run: RunLog, cfg: GPCConfig, method: str = "gpc", *, max_iterations: int = 200
) -> dict[str, Any]:
    """See the module docstring; a JSON-ready dict."""
    from gpc_server.methods import make_estimator

    est = make_estimator(method, run.header.meta, cfg)
    for spec in run.header.agents:
        est.add_agent(spec)
    for p in run.packets:
        est.ingest(p)
    graph = getattr(est, "_graph", None)  # a bench reads the graph's factors
    if graph is None:
        raise InputError(f"method {method!r} has no fleet graph: name a graph method (gpc)")
    # the truth in the estimate's world frame (a fleet with no known start: its anchor's start)
    truth = truth_in_world_of(run.truth_trajectories(), world_anchor_of(est.stats()))
    return {
        "method": method,
        **check_graph(graph, truth, run.header.meta.dt_s, max_iterations=max_iterations),
    }


def check_graph(
    graph: FleetGraph,
    truth: Mapping[str, Trajectory],
    dt_s: float | None,
    *,
    max_iterations: int = 200,
) -> dict[str, Any]:
    """`map_check` on a graph and the truth in its world frame (`dt_s`: the packets' period,
    for `odometry_chi2_by_packets`; None leaves that split out)."""
    problem = graph.batch_problem()
    merged = sorted(a for a, ag in graph._agents.items() if ag.frame == WORLD_FRAME)
    keys: list[int] = []
    truth_xyt: list[np.ndarray] = []
    stamp_us_of: dict[int, int] = {}
    for a in merged:
        stamps_us = graph._agents[a].keyframe_stamps_us
        for k, stamp_us in zip(graph.keyframe_keys(a), stamps_us, strict=True):
            keys.append(k)
            stamp_us_of[k] = stamp_us
            truth_xyt.append(truth[a].xyt[truth[a].nearest_index(stamp_us * 1e-6)])
    if len(keys) < 2:
        raise InputError(f"{len(keys)} merged keyframes: the run merged too little to check")
    gt = np.array(truth_xyt)
    at_truth = gtsam.Values(problem.initial)  # the unmerged agents' keyframes as estimated
    for k, xyt in zip(keys, gt, strict=True):
        at_truth.update(k, gtsam.Pose2(*xyt))

    lm = solve_lm(problem, max_iterations=max_iterations, relative_error_tol=1e-8)
    lm_truth = solve_lm(
        BatchProblem(graph=problem.graph, initial=at_truth),
        max_iterations=max_iterations,
        relative_error_tol=1e-8,
    )

    gaussian = problem.gaussian_graph if problem.gaussian_graph is not None else problem.graph

    def row(values: gtsam.Values) -> dict[str, float]:
        return {
            "aligned_keyframe_rmse_m": round(_aligned_rmse_m(values, keys, gt[:, :2]), 5),
            # what LM minimises (robust kernels in), and the chi-square without them
            "objective": round(2.0 * problem.graph.error(values), 2),
            "chi2": round(2.0 * gaussian.error(values), 2),
        }

    at_truth_row = row(at_truth)
    merged_keys = set(keys)
    kinds: dict[str, list[float]] = defaultdict(lambda: [0.0, 0, 0])
    by_packets: dict[int, list[float]] = defaultdict(lambda: [0.0, 0])
    dt_us = round(dt_s * 1e6) if dt_s else None
    for record in graph._records:
        factor_keys = list(record.factor.keys())  # gtsam's KeyVector
        if record.removed or not all(k in merged_keys for k in factor_keys):
            continue
        factor = record.gaussian if record.gaussian is not None else record.factor
        chi2 = 2.0 * factor.error(at_truth)
        acc = kinds[record.kind]
        acc[0] += chi2
        acc[1] += record.factor.dim()
        acc[2] += 1
        if record.kind == "odometry" and dt_us:
            k0, k1 = factor_keys[0], factor_keys[-1]
            n = min(round((stamp_us_of[k1] - stamp_us_of[k0]) / dt_us), 5)
            by_packets[n][0] += chi2
            by_packets[n][1] += 1
    return {
        "merged": merged,
        "keyframes": len(keys),
        "factors": int(problem.graph.size()),
        "isam2": row(problem.initial),
        "lm_from_isam2": {**row(lm.values), "iterations": lm.iterations},
        "lm_from_truth": {**row(lm_truth.values), "iterations": lm_truth.iterations},
        "chi2_at_truth": at_truth_row["chi2"],
        "objective_at_truth": at_truth_row["objective"],
        "chi2_per_dim_at_truth": {
            kind: {"per_dim": round(c / d, 3), "dims": int(d), "factors": int(n)}
            for kind, (c, d, n) in sorted(kinds.items())
            if d
        },
        "odometry_chi2_by_packets": {
            f"{n}+" if n == 5 else str(n): {"per_factor": round(c / m, 3), "factors": int(m)}
            for n, (c, m) in sorted(by_packets.items())
        },
    }
