"""How well can one agent's ranges place it at all? `gpc bench placement`.

The best case of placing an agent whose start is unknown, from its UWB ranges to other agents
(eq. (3)) and its own odometry (eq. (1)): the other agents sit at their true positions (known
exactly), the agent's poses at every odometry packet are unknowns in the world frame with no
prior (its frame is what the ranges must fix), its odometry enters as between factors with the
covariance its `AgentSpec` declares (`odometry_increment`, the wheels), and its ranges to them
as range factors, thinned as the graph keeps ranges across frames (one per pair per
`range_interval_s`, default `graph.range_min_interval_across_frames_s`; a stamp's two-way pair
made one unless `fusion.two_way_ranges` is "first", as the graph commits them). Solved by
Levenberg-Marquardt from the truth; the marginals are the Gaussian bound of that problem (the
inverse Fisher information at the solution).

The graph's range merges gate on a translation sigma where the moved frame's agents ranged
(`graph.range_merge_max_sigma_m`, 0.5 m). Its fits see less than this problem: estimated
positions of the other agents, not true ones. So where this bound's sigmas are above that gate,
no range merge that models the odometry could pass it on the run's data. Radio mixed 10001's a4
(the README's "Not met") reads a median of 0.481 m over its 301 poses with the two-way pairs
combined (the default since session 28), 0.544 m with the first of each ("first").
"""

from __future__ import annotations

import bisect
import itertools
from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np

from api.errors import InputError
from gpc_server.config import GPCConfig
from gpc_server.methods.graph_method import combine_two_way_ranges
from gpc_server.metrics import truth_in_world_of, world_anchor_of
from gpc_server.odometry import odometry_increment
from gpc_server.runlog import RunLog
from graph import factors
from graph.lie import as_xyt, position_cov, positions_in_frame_of

_PCTS = (10, 50, 90)


@dataclass(frozen=True)
class PlacementBound:
    """Per pose of `agent` (stamps `stamps_s`): position error against the truth, position sigma
    (largest axis of the world-frame marginal) and heading sigma, after the solve."""

    agent: str
    ranged_to: tuple[str, ...]
    ranges: int
    stamps_s: np.ndarray
    error_xy_m: np.ndarray
    sigma_xy_m: np.ndarray
    sigma_theta_rad: np.ndarray
    gate_sigma_m: float

    def to_json(self) -> dict[str, Any]:
        def summary(values: np.ndarray) -> dict[str, float]:
            p10, p50, p90 = np.percentile(values, _PCTS)
            return {
                "start": round(float(values[0]), 4),
                "p10": round(float(p10), 4),
                "median": round(float(p50), 4),
                "p90": round(float(p90), 4),
                "end": round(float(values[-1]), 4),
            }

        return {
            "agent": self.agent,
            "ranged_to": list(self.ranged_to),
            "ranges": self.ranges,
            "poses": len(self.stamps_s),
            "span_s": [round(float(self.stamps_s[0]), 3), round(float(self.stamps_s[-1]), 3)],
            "error_xy_m": summary(self.error_xy_m),
            "sigma_xy_m": summary(self.sigma_xy_m),
            "sigma_theta_rad": summary(self.sigma_theta_rad),
            "gate_sigma_m": self.gate_sigma_m,
            "median_sigma_within_gate": bool(np.median(self.sigma_xy_m) <= self.gate_sigma_m),
        }


def placement_bound(
    run: RunLog,
    agent: str,
    cfg: GPCConfig,
    *,
    ranged_to: tuple[str, ...] | None = None,
    range_interval_s: float | None = None,
    until_s: float | None = None,
) -> PlacementBound:
    """The bound described in the module docstring, for `agent` against `ranged_to` (default:
    the agents whose start pose the run registers)."""
    truth = run.truth_trajectories()
    specs = {a.agent_id: a for a in run.header.agents}
    if agent not in specs or agent not in truth:
        raise InputError(
            f"agent {agent!r}: the run has {', '.join(sorted(specs))}; name one with ground truth"
        )
    if ranged_to is None:
        ranged_to = tuple(
            a.agent_id
            for a in run.header.agents
            if a.start_pose is not None and a.agent_id != agent
        )
        if not ranged_to:
            raise InputError(
                f"the run registers no start pose but {agent}'s: name the agents with --to"
            )
    missing = [a for a in ranged_to if a not in truth or a == agent]
    if missing:
        raise InputError(f"--to {','.join(missing)}: other agents of the run with ground truth")
    if range_interval_s is None:
        range_interval_s = cfg.graph.range_min_interval_across_frames_s
    interval_us = round(range_interval_s * 1e6)
    spec = specs[agent]

    def truth_at(a: str, stamp_s: float) -> np.ndarray:
        return truth[a].xyt[truth[a].nearest_index(stamp_s)]

    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    stamps: list[float] = []
    ranges: list[tuple[str, float, float, float]] = []  # (other, stamp_s, range_m, sigma_m)
    for p in run.packets:
        if until_s is not None and p.stamp_s > until_s + 1e-9:
            break
        if p.agent_id == agent:
            if stamps and p.odometry is not None:
                delta, cov = odometry_increment(p.odometry, spec.odometry_noise)
                graph.add(factors.odometry_factor(len(stamps) - 1, len(stamps), delta, cov))
            if not stamps or p.odometry is not None:
                values.insert(len(stamps), gtsam.Pose2(*truth_at(agent, p.stamp_s)))
                stamps.append(p.stamp_s)
            ranges += [
                (r.to_agent, p.stamp_s, r.range_m, r.sigma_m or spec.range_sigma_m)
                for r in p.ranges
                if r.to_agent in ranged_to
            ]
        elif p.agent_id in ranged_to:
            sigma_m = specs[p.agent_id].range_sigma_m
            ranges += [
                (p.agent_id, p.stamp_s, r.range_m, r.sigma_m or sigma_m)
                for r in p.ranges
                if r.to_agent == agent
            ]
    if cfg.fusion.two_way_ranges != "first":  # a stamp's pair made one, as the graph commits it
        by_stamp = itertools.groupby(ranges, key=lambda r: r[1])
        ranges = []
        for stamp_s, group in by_stamp:
            rows = [(other, agent, range_m, sigma_m) for other, _, range_m, sigma_m in group]
            ranges += [(r[0], stamp_s, r[2], r[3]) for r in combine_two_way_ranges(rows) if r]
    last_us: dict[str, int] = {}
    n_ranges = 0
    for other, stamp_s, range_m, sigma_m in sorted(ranges, key=lambda r: r[1]):
        key = bisect.bisect_right(stamps, stamp_s + 1e-9) - 1  # the agent's pose at the stamp
        stamp_us = round(stamp_s * 1e6)
        if key < 0 or (other in last_us and stamp_us - last_us[other] < interval_us):
            continue  # before the agent's first pose, or thinned as `FleetGraph.add_range` does
        last_us[other] = stamp_us
        other_xy = truth_at(other, stamp_s)[:2]
        graph.add(factors.landmark_range_factor(key, other_xy, range_m, sigma_m=sigma_m))
        n_ranges += 1
    if n_ranges < 3:
        raise InputError(
            f"{agent} has {n_ranges} ranges to {','.join(ranged_to)} in the span: at least 3"
            " are needed to fix a frame (another --to, or a later --until-s)"
        )
    solution = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    try:
        marginals = gtsam.Marginals(graph, solution)
    except RuntimeError as exc:  # an indeterminate system: the ranges leave the frame free
        raise InputError(
            f"{agent}'s {n_ranges} ranges to {','.join(ranged_to)} do not fix its frame ({exc})"
        ) from exc
    error, sigma_xy, sigma_theta = [], [], []
    for k, stamp_s in enumerate(stamps):
        pose, cov = solution.atPose2(k), marginals.marginalCovariance(k)
        c, s = np.cos(pose.theta()), np.sin(pose.theta())
        rotation = np.array([[c, -s], [s, c]])  # body-frame marginal -> world (same eigenvalues)
        sigma_xy.append(np.sqrt(max(np.linalg.eigvalsh(rotation @ cov[:2, :2] @ rotation.T))))
        sigma_theta.append(np.sqrt(cov[2, 2]))
        error.append(np.hypot(*(np.array([pose.x(), pose.y()]) - truth_at(agent, stamp_s)[:2])))
    return PlacementBound(
        agent=agent,
        ranged_to=tuple(ranged_to),
        ranges=n_ranges,
        stamps_s=np.array(stamps),
        error_xy_m=np.array(error),
        sigma_xy_m=np.array(sigma_xy),
        sigma_theta_rad=np.array(sigma_theta),
        gate_sigma_m=cfg.graph.range_merge_max_sigma_m,
    )


def _xy_rows(at: list[int]) -> list[int]:
    return [2 * u + d for u in at for d in (0, 1)]


def _truth_at(truth: Any, stamp_us: int) -> gtsam.Pose2:
    return gtsam.Pose2(*truth.xyt[truth.nearest_index(stamp_us * 1e-6)])


def graph_frame_fit(
    run: RunLog,
    agent: str,
    cfg: GPCConfig,
    method: str = "gpc",
    *,
    until_s: float | None = None,
) -> dict[str, Any]:
    """What the graph's own data say of `agent`'s frame at the run's end (or after the packets
    up to `until_s`), where it is still unmerged: every range the graph holds between that
    frame and the world (the merge buffer, the ranges between its fits and those pushed out of
    it, as committed), the positions at their keyframes as the graph estimates them, and their
    joint marginals. Two fits of T_world_frame: the rigid one
    (`gating.align_frames_from_ranges`, the positions exact) and the drift-aware one
    (`gating.align_frames_from_ranges_gls`, from the rigid answer), each against the truth in
    the estimate's world frame (with no known start, the anchor's: `truth_in_world_of`; the
    frame's origin is its owner's first keyframe, the agent's own or that of the agent whose
    frame it joined) at the frame's ranged centroid, where the merge gates read the sigma. A
    third, `drift_aware_relative`, fits the frame against the world side's positions in the
    body frame of the median (by stamp) of its ranged keyframes (`positions_in_frame_of`),
    against that keyframe's truth: what the world side's poses share, their group's own place
    in the world, drops out of the sigma. Radio mixed 10001's a4: 0.64 m there against 0.74 m
    in the world (docs/frontend.md, session 29)."""
    from gpc_server.methods import make_estimator
    from graph import gating
    from graph.types import WORLD_FRAME, own_frame

    est = make_estimator(method, run.header.meta, cfg)
    for spec in run.header.agents:
        est.add_agent(spec)
    for p in run.packets:
        if until_s is not None and p.stamp_s > until_s + 1e-9:
            break
        est.ingest(p)
    graph = getattr(est, "_graph", None)  # a bench reads the graph's buffers
    if graph is None:
        raise InputError(f"method {method!r} has no fleet graph: name a graph method (gpc)")
    graph.update()
    agents = graph._agents
    if agent not in agents:
        raise InputError(f"agent {agent!r}: the run has {', '.join(sorted(agents))}")
    frame = agents[agent].frame
    if frame == WORLD_FRAME:
        raise InputError(f"{agent} merged into the world during the run: nothing left to fit")
    held = graph._pending_ranges + graph._unfitted_ranges + graph._overflow_ranges
    ranges = [
        r
        for r in held
        if {agents[r.agent_a].frame, agents[r.agent_b].frame} == {WORLD_FRAME, frame}
    ]
    if len(ranges) < 3:
        raise InputError(f"{agent}'s frame holds {len(ranges)} ranges with the world: too few")
    isam = graph._isam

    def sides(r: Any) -> tuple[int, int]:
        return (r.key_a, r.key_b) if agents[r.agent_a].frame == WORLD_FRAME else (r.key_b, r.key_a)

    def marginals(keys: list[int]) -> tuple[list[int], np.ndarray, np.ndarray, list[int]]:
        """The distinct keys, their poses (n, 3) and joint marginal (3n, 3n), and where each
        of `keys` is among them."""
        unique = list(dict.fromkeys(keys))
        poses = np.array([as_xyt(isam.calculateEstimatePose2(k)) for k in unique])
        joint = isam.jointMarginalCovariance(gtsam.KeyVector(unique)).fullMatrix()
        return unique, poses, joint, [unique.index(k) for k in keys]

    keys_a = [sides(r)[0] for r in ranges]
    unique_a, poses_a, joint_a, at_a = marginals(keys_a)
    p_a = poses_a[at_a, :2]
    cov_a = position_cov(poses_a, joint_a)[np.ix_(_xy_rows(at_a), _xy_rows(at_a))]
    _, poses_b, joint_b, at_b = marginals([sides(r)[1] for r in ranges])
    p_b = poses_b[at_b, :2]
    cov_b = position_cov(poses_b, joint_b)[np.ix_(_xy_rows(at_b), _xy_rows(at_b))]
    ranges_m = np.array([r.range_m for r in ranges])
    sigmas_m = np.array([r.sigma_m for r in ranges])
    rigid = gating.align_frames_from_ranges(p_a, p_b, ranges_m, sigmas_m)
    gls = gating.align_frames_from_ranges_gls(
        p_a, cov_a, p_b, cov_b, ranges_m, sigmas_m, rigid.T_A_B
    )
    # the truth in the estimate's world frame (a fleet with no known start: its anchor's);
    # the frame's origin is its owner's first keyframe (`own_frame`): the agent's own, or the
    # agent's whose frame it joined while both were unmerged
    truth = truth_in_world_of(run.truth_trajectories(), world_anchor_of(est.stats()))
    owner = next(a for a in agents if own_frame(a) == frame)
    T_true = _truth_at(truth[owner], agents[owner].keyframe_stamps_us[0])
    centroid = p_b.mean(axis=0)

    # the world side seen from its ranged keyframe at their median stamp
    stamp_of = {
        k: (a, stamp_us)
        for a in agents
        if agents[a].frame == WORLD_FRAME
        for k, stamp_us in zip(graph.keyframe_keys(a), agents[a].keyframe_stamps_us, strict=True)
    }
    by_stamp = sorted(unique_a, key=lambda k: stamp_of[k][1])
    ref_key = by_stamp[len(by_stamp) // 2]
    ref_agent, ref_us = stamp_of[ref_key]
    q, cov_q = positions_in_frame_of(poses_a, joint_a, unique_a.index(ref_key))
    relative = gating.align_frames_from_ranges_gls(
        q[at_a],
        cov_q[np.ix_(_xy_rows(at_a), _xy_rows(at_a))],
        p_b,
        cov_b,
        ranges_m,
        sigmas_m,
        isam.calculateEstimatePose2(ref_key).between(gls.T_A_B),
    )
    T_ref_true = _truth_at(truth[ref_agent], ref_us)

    def scored(
        T: gtsam.Pose2, cov_xyt: np.ndarray, T_true: gtsam.Pose2 = T_true
    ) -> dict[str, float]:
        off = T.transformFrom(gtsam.Point2(*centroid)) - T_true.transformFrom(
            gtsam.Point2(*centroid)
        )
        return {
            "error_at_centroid_m": round(float(np.hypot(*off)), 4),
            "heading_error_deg": round(float(np.degrees(abs(T_true.between(T).theta()))), 3),
            "sigma_at_centroid_m": round(gating.point_sigma_m(cov_xyt, centroid), 4),
            "sigma_theta_rad": round(float(np.sqrt(cov_xyt[2, 2])), 4),
        }

    return {
        "agent": agent,
        "frame": frame,
        "ranges": len(ranges),
        "rigid": {
            **scored(rigid.T_A_B, rigid.cov_xyt),
            "rms_whitened": round(rigid.rms_whitened, 3),
        },
        "drift_aware": {
            **scored(gls.T_A_B, gls.cov_xyt),
            "chi2_per_range": round(gls.chi2 / len(ranges), 3),
            "converged": gls.converged,
        },
        "drift_aware_relative": {
            **scored(relative.T_A_B, relative.cov_xyt, T_ref_true.between(T_true)),
            "chi2_per_range": round(relative.chi2 / len(ranges), 3),
            "converged": relative.converged,
            "reference": f"{ref_agent} at {ref_us * 1e-6:.3f} s",
        },
        "gate_sigma_m": cfg.graph.range_merge_max_sigma_m,
        "gate_sigma_rad": cfg.graph.range_merge_max_sigma_rad,
    }
