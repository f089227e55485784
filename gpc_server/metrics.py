"""Fleet localization metrics: RMSE eq. (20), NEES eq. (21), and APE / RPE through `evo`.

Estimates and ground truth are `dict[agent_id, Trajectory]`. Poses are paired by stamp (the
nearest ground-truth stamp within `MAX_STAMP_DIFF_S`, `evo.core.sync`); unpaired estimates
are dropped and counted.

Choices where the paper (sect. 5.2) is vague, made once here:

- NEES, eq. (21), is *not* divided by the dimension: a consistent 3-DoF estimator scores 3
  (the paper's tables, near 1, read as if divided; ours are not). The error is the body-frame
  tangent e = Log(T_est^-1 T_gt) = (vx, vy, omega), angle wrapped, not the raw difference
  x_hat - x, so that it lives in the same frame as `Trajectory.cov_xyt`.
- The ANEES bounds are the two-sided 95 % interval of the mean of n independent chi2(3)
  variables, chi2.ppf([0.025, 0.975], 3 n) / n. Poses of one trajectory are correlated, so
  the interval is narrower than the truth: read it as a guide, not as a test.
- A fleet whose world frame is its first agent's start (`fusion.world_anchor`: no agent knew
  its start pose) is scored against the truth seen from that agent's true pose at that stamp
  (`truth_in_world_of`), evo's `--align_origin` with the anchor's start as the origin. No fit
  to the estimate is involved, so a merge that is off stays off.
- RMSE and NEES use no alignment, and only agents whose estimate is in the world frame;
  agents still in their own frame are counted as `n_poses_own_frame`. APE is reported under
  two alignment policies side by side, an SE(2) Umeyama fit (no scale) for the whole fleet
  ("fleet": world-frame agents only) and one per agent ("per_agent": every agent). RPE is
  invariant to a rigid transform of the estimate, so it needs no alignment and scores every
  agent.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from evo.core import metrics as evo_metrics
from evo.core import sync
from evo.core.filters import FilterException
from evo.core.geometry import GeometryException, umeyama_alignment
from scipy.stats import chi2

from api.errors import InputError
from gpc_server import se2
from gpc_server.trajectory import Trajectory, to_evo

WORLD_FRAME = "world"
MAX_STAMP_DIFF_S = 1e-6
NEES_DOF = 3
CHI2_95_3DOF = float(chi2.ppf(0.95, NEES_DOF))  # 7.815
ALIGNMENTS = ("fleet", "per_agent")
NEES_NOTE = (
    "NEES is eq. (21) not divided by the dimension: a consistent 3-DoF estimator scores 3; "
    "anees_bounds_95 assume independent poses"
)

Fleet = Mapping[str, Trajectory]


def world_anchor_of(stats: Any) -> Mapping[str, Any] | None:
    """The agent whose start is an estimate's world frame, as its method's stats give it
    (`stats()["world_anchor"]`), or None: known start poses define the world."""
    return stats.get("world_anchor") if isinstance(stats, dict) else None


def truth_in_world_of(
    truth: Fleet, world_anchor: Mapping[str, Any] | None
) -> dict[str, Trajectory]:
    """The ground truth in the estimate's world frame: unchanged, or, when an agent's start
    defined it (`stats()["world_anchor"]` = {"agent", "stamp_s"}), every pose seen from that
    agent's true pose at that stamp, T_anchor^-1 T (module docstring)."""
    if world_anchor is None:
        return dict(truth)
    agent, stamp_s = str(world_anchor["agent"]), float(world_anchor["stamp_s"])
    if agent not in truth:
        raise InputError(f"no ground truth for the world anchor {agent!r}: pass its trajectory")
    t = truth[agent]
    k = t.nearest_index(stamp_s)
    if abs(float(t.stamps_s[k]) - stamp_s) > MAX_STAMP_DIFF_S:
        raise InputError(
            f"ground truth of the world anchor {agent!r} has no pose at its start, {stamp_s} s"
        )
    origin_inv = se2.inverse(t.xyt[k])
    return {
        a: Trajectory(g.stamps_s, se2.compose(origin_inv, g.xyt), g.cov_xyt, g.frame)
        for a, g in truth.items()
    }


@dataclass(frozen=True, eq=False)
class MatchedPoses:
    """One agent's estimate paired with ground truth at equal stamps (n, ...) arrays."""

    agent_id: str
    frame: str
    stamps_s: np.ndarray
    est_xyt: np.ndarray
    gt_xyt: np.ndarray
    est_cov_xyt: np.ndarray | None
    n_unmatched: int

    @property
    def in_world(self) -> bool:
        return self.frame == WORLD_FRAME


def match_poses(
    est: Fleet, gt: Fleet, *, max_diff_s: float = MAX_STAMP_DIFF_S
) -> dict[str, MatchedPoses]:
    """Pair each estimated pose with the nearest ground-truth stamp within `max_diff_s`.

    Every estimated agent needs ground truth; ground-truth agents without an estimate are
    not scored.
    """
    missing = sorted(set(est) - set(gt))
    if missing:
        raise InputError(f"no ground truth for agents {missing}; pass a gt trajectory for each")
    matched = {}
    for agent_id, e in est.items():
        g = gt[agent_id]
        if g.frame != WORLD_FRAME:
            raise InputError(f"ground truth of {agent_id!r} is in frame {g.frame!r}, not 'world'")
        i_est, i_gt = sync.matching_time_indices(e.stamps_s, g.stamps_s, max_diff=max_diff_s)
        cov = None if e.cov_xyt is None else e.cov_xyt[i_est]
        matched[agent_id] = MatchedPoses(
            agent_id,
            e.frame,
            e.stamps_s[i_est],
            e.xyt[i_est],
            g.xyt[i_gt],
            cov,
            len(e) - len(i_est),
        )
    return matched


@dataclass(frozen=True)
class RmseResult:
    """Eq. (20) over world-frame positions, pooled over all agents and stamps, no alignment."""

    rmse_m: float | None
    n_poses: int
    n_poses_own_frame: int
    per_agent_m: dict[str, float | None]


def rmse_m(est: Fleet, gt: Fleet) -> RmseResult:
    """Eq. (20): sqrt(1/(NT) sum_i sum_t |p_hat - p|^2) over world-frame agents."""
    return _rmse_of(match_poses(est, gt))


def _rmse_of(matched: dict[str, MatchedPoses]) -> RmseResult:
    world = [m for m in matched.values() if m.in_world]
    squared = [np.sum((m.est_xyt[:, :2] - m.gt_xyt[:, :2]) ** 2, axis=1) for m in world]
    per_agent = {m.agent_id: _root_mean(sq) for m, sq in zip(world, squared, strict=True)}
    return RmseResult(
        rmse_m=_root_mean(np.concatenate(squared)) if squared else None,
        n_poses=sum(len(m.stamps_s) for m in world),
        n_poses_own_frame=sum(len(m.stamps_s) for m in matched.values() if not m.in_world),
        per_agent_m={a: per_agent.get(a) for a in matched},
    )


def _root_mean(squared: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(squared))) if squared.size else None


def nees_xyt(est_xyt: np.ndarray, gt_xyt: np.ndarray, cov_xyt: np.ndarray) -> np.ndarray:
    """Per-pose summand of eq. (21), e^T P^-1 e with e = Log(T_est^-1 T_gt); shape (n,).

    Not divided by the dimension: chi2(3) distributed, mean 3, for a consistent estimator.
    """
    e = se2.log(se2.between(est_xyt, gt_xyt))  # (n, 3) body-frame tangent, angle wrapped
    p_inv_e = np.linalg.solve(cov_xyt, e[..., None])[..., 0]  # (n, 3)
    return np.einsum("ni,ni->n", e, p_inv_e)


@dataclass(frozen=True, eq=False)
class NeesStats:
    """NEES of a set of poses, eq. (21) not divided by the dimension (consistent: 3).

    `nees_mean` is the ANEES; values are None when `n_poses == 0` (no covariance).
    """

    nees: np.ndarray  # (n_poses,) per-pose NEES, chi2(3) for a consistent estimator
    nees_mean: float | None
    anees_bounds_95: tuple[float, float] | None
    inside_7815_frac: float | None
    n_poses: int
    dof: int = NEES_DOF


def nees_stats(nees: np.ndarray) -> NeesStats:
    """ANEES, its two-sided 95 % chi-square bounds (independent poses assumed) and the
    fraction of poses with NEES <= chi2_0.95(3) = 7.815."""
    n = int(nees.size)
    if n == 0:
        return NeesStats(nees, None, None, None, 0)
    lo, hi = chi2.ppf([0.025, 0.975], NEES_DOF * n) / n
    inside = float(np.mean(nees <= CHI2_95_3DOF))
    return NeesStats(nees, float(np.mean(nees)), (float(lo), float(hi)), inside, n)


def nees(est: Fleet, gt: Fleet) -> tuple[NeesStats, dict[str, NeesStats]]:
    """Fleet and per-agent NEES over world-frame agents that carry a covariance."""
    return _nees_of(match_poses(est, gt))


def _nees_of(matched: dict[str, MatchedPoses]) -> tuple[NeesStats, dict[str, NeesStats]]:
    values = {a: _agent_nees(m) for a, m in matched.items()}
    pooled = np.concatenate([np.zeros(0), *values.values()])
    return nees_stats(pooled), {a: nees_stats(v) for a, v in values.items()}


def _agent_nees(m: MatchedPoses) -> np.ndarray:
    if not m.in_world or m.est_cov_xyt is None:
        return np.zeros(0)
    return nees_xyt(m.est_xyt, m.gt_xyt, m.est_cov_xyt)


@dataclass(frozen=True)
class ErrorStats:
    """Statistics of an evo translation-error array, in metres."""

    rmse_m: float
    mean_m: float
    median_m: float
    max_m: float
    n: int

    @classmethod
    def of(cls, error_m: np.ndarray) -> ErrorStats | None:
        if error_m.size == 0:
            return None
        rmse = float(np.sqrt(np.mean(error_m**2)))
        mean, median = float(np.mean(error_m)), float(np.median(error_m))
        return cls(rmse, mean, median, float(np.max(error_m)), int(error_m.size))


@dataclass(frozen=True, eq=False)
class ApeResult:
    """Translation APE under one alignment policy; None where alignment is undefined."""

    alignment: str
    fleet: ErrorStats | None
    per_agent: dict[str, ErrorStats | None]
    T_world_est_xyt: dict[str, np.ndarray | None]  # the SE(2) alignment applied to each agent


def align_xy(est_xy: np.ndarray, gt_xy: np.ndarray) -> np.ndarray | None:
    """SE(2) `T_world_est` (x, y, theta) minimising sum |T p_est - p_gt|^2 (Umeyama, no scale).

    None when the points are degenerate (fewer than two distinct positions).
    """
    try:
        rot, trans, _ = umeyama_alignment(est_xy.T, gt_xy.T, with_scale=False)
    except GeometryException:
        return None
    return np.array([trans[0], trans[1], np.arctan2(rot[1, 0], rot[0, 0])])


def ape(est: Fleet, gt: Fleet, *, alignment: str = "fleet") -> ApeResult:
    """Translation APE (evo) after SE(2) alignment: one fleet transform, or one per agent."""
    return _ape_of(match_poses(est, gt), alignment)


def _ape_of(matched: dict[str, MatchedPoses], alignment: str) -> ApeResult:
    if alignment not in ALIGNMENTS:
        raise InputError(f"alignment must be one of {ALIGNMENTS}, got {alignment!r}")
    scored = {a: m for a, m in matched.items() if len(m.stamps_s) > 0}
    if alignment == "fleet":
        world = [m for m in scored.values() if m.in_world]
        fleet_T = None
        if world:
            est_xy = np.vstack([m.est_xyt[:, :2] for m in world])
            fleet_T = align_xy(est_xy, np.vstack([m.gt_xyt[:, :2] for m in world]))
        transforms = {a: fleet_T if m.in_world else None for a, m in scored.items()}
    else:
        transforms = {a: align_xy(m.est_xyt[:, :2], m.gt_xyt[:, :2]) for a, m in scored.items()}
    errors = {a: _ape_error_m(scored[a], T) for a, T in transforms.items() if T is not None}
    return ApeResult(
        alignment=alignment,
        fleet=ErrorStats.of(np.concatenate([np.zeros(0), *errors.values()])),
        per_agent={a: ErrorStats.of(errors[a]) if a in errors else None for a in matched},
        T_world_est_xyt={a: transforms.get(a) for a in matched},
    )


def _evo_pair(m: MatchedPoses, est_xyt: np.ndarray) -> tuple[Any, Any]:
    """(reference, estimate) evo trajectories of the matched poses."""
    return to_evo(Trajectory(m.stamps_s, m.gt_xyt)), to_evo(Trajectory(m.stamps_s, est_xyt))


def _ape_error_m(m: MatchedPoses, T_world_est_xyt: np.ndarray) -> np.ndarray:
    metric = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    metric.process_data(_evo_pair(m, se2.compose(T_world_est_xyt, m.est_xyt)))
    return np.asarray(metric.error)


@dataclass(frozen=True)
class RpeResult:
    """Translation RPE (evo) over consecutive pairs `delta_m` of ground-truth path apart."""

    delta_m: float
    fleet: ErrorStats | None
    per_agent: dict[str, ErrorStats | None]


def rpe(est: Fleet, gt: Fleet, *, delta_m: float = 1.0) -> RpeResult:
    """Translation RPE of every agent, own-frame agents included (it needs no alignment)."""
    return _rpe_of(match_poses(est, gt), delta_m)


def _rpe_of(matched: dict[str, MatchedPoses], delta_m: float) -> RpeResult:
    if not delta_m > 0.0:
        raise InputError(f"rpe delta_m must be > 0 metres, got {delta_m}")
    errors = {a: _rpe_error_m(m, delta_m) for a, m in matched.items() if len(m.stamps_s) >= 2}
    return RpeResult(
        delta_m=delta_m,
        fleet=ErrorStats.of(np.concatenate([np.zeros(0), *errors.values()])),
        per_agent={a: ErrorStats.of(errors[a]) if a in errors else None for a in matched},
    )


def _rpe_error_m(m: MatchedPoses, delta_m: float) -> np.ndarray:
    metric = evo_metrics.RPE(
        evo_metrics.PoseRelation.translation_part,
        delta=delta_m,
        delta_unit=evo_metrics.Unit.meters,
        pairs_from_reference=True,
    )
    try:
        metric.process_data(_evo_pair(m, m.est_xyt))
    except FilterException:  # the ground-truth path is shorter than delta_m: nothing to score
        return np.zeros(0)
    return np.asarray(metric.error)


@dataclass(frozen=True, eq=False)
class FleetMetrics:
    """Everything `evaluate` computes; `to_json()` is the plain-float view of it."""

    alignment: str  # the default APE policy, one of ALIGNMENTS
    rmse: RmseResult
    nees: NeesStats
    nees_per_agent: dict[str, NeesStats]
    ape: dict[str, ApeResult]  # by policy: every one of ALIGNMENTS
    rpe: RpeResult
    matched: dict[str, MatchedPoses]

    def to_json(self) -> dict[str, Any]:
        """Keys: rmse_m, nees_mean, nees_dof, nees_note, anees_bounds_95 ([lo, hi]),
        inside_7815_frac, n_poses, n_poses_nees, n_poses_own_frame, n_poses_unmatched,
        ape {default, fleet, per_agent} with {rmse_m, mean_m, median_m, max_m, n} each, rpe
        {delta_m, rmse_m, mean_m, median_m, max_m, n}, ape_T_world_est_xyt {policy: {id: [x, y,
        theta] or None}}, per_agent {id: the same keys but ape_T_world_est_xyt, plus frame}.
        Plain floats and ints; None where undefined (no covariance, own frame, no pairs)."""
        out = self._summary(
            self.rmse.rmse_m,
            self.rmse.n_poses,
            self.rmse.n_poses_own_frame,
            sum(m.n_unmatched for m in self.matched.values()),
            self.nees,
            {p: r.fleet for p, r in self.ape.items()},
            self.rpe.fleet,
        )
        out["ape_T_world_est_xyt"] = {
            p: {a: _floats(T) for a, T in r.T_world_est_xyt.items()} for p, r in self.ape.items()
        }
        out["per_agent"] = {a: self._agent_json(m) for a, m in self.matched.items()}
        return out

    def _agent_json(self, m: MatchedPoses) -> dict[str, Any]:
        n = len(m.stamps_s)
        out = self._summary(
            self.rmse.per_agent_m[m.agent_id],
            n if m.in_world else 0,
            0 if m.in_world else n,
            m.n_unmatched,
            self.nees_per_agent[m.agent_id],
            {p: r.per_agent[m.agent_id] for p, r in self.ape.items()},
            self.rpe.per_agent[m.agent_id],
        )
        out["frame"] = m.frame
        return out

    def _summary(
        self,
        rmse: float | None,
        n_poses: int,
        n_own_frame: int,
        n_unmatched: int,
        nees: NeesStats,
        ape_by_policy: dict[str, ErrorStats | None],
        rpe: ErrorStats | None,
    ) -> dict[str, Any]:
        bounds = nees.anees_bounds_95
        return {
            "rmse_m": rmse,
            "nees_mean": nees.nees_mean,
            "nees_dof": NEES_DOF,
            "nees_note": NEES_NOTE,
            "anees_bounds_95": None if bounds is None else [bounds[0], bounds[1]],
            "inside_7815_frac": nees.inside_7815_frac,
            "n_poses": n_poses,
            "n_poses_nees": nees.n_poses,
            "n_poses_own_frame": n_own_frame,
            "n_poses_unmatched": n_unmatched,
            "ape": {
                "default": self.alignment,
                **{p: _stats_json(s) for p, s in ape_by_policy.items()},
            },
            "rpe": {"delta_m": self.rpe.delta_m, **_stats_json(rpe)},
        }


def _stats_json(stats: ErrorStats | None) -> dict[str, Any]:
    """The same keys whether or not the statistic is defined (None values when not)."""
    names = ("rmse_m", "mean_m", "median_m", "max_m", "n")
    return {name: None if stats is None else getattr(stats, name) for name in names}


def _floats(values: np.ndarray | None) -> list[float] | None:
    return None if values is None else [float(v) for v in values]


def evaluate(
    est: Fleet, gt: Fleet, *, alignment: str = "fleet", rpe_delta_m: float = 1.0
) -> FleetMetrics:
    """RMSE (20), NEES (21), APE under both alignment policies (`alignment` names the default)
    and RPE over `rpe_delta_m` of path, for a fleet of estimates against ground truth."""
    if alignment not in ALIGNMENTS:
        raise InputError(f"alignment must be one of {ALIGNMENTS}, got {alignment!r}")
    matched = match_poses(est, gt)
    fleet_nees, nees_per_agent = _nees_of(matched)
    return FleetMetrics(
        alignment=alignment,
        rmse=_rmse_of(matched),
        nees=fleet_nees,
        nees_per_agent=nees_per_agent,
        ape={policy: _ape_of(matched, policy) for policy in ALIGNMENTS},
        rpe=_rpe_of(matched, rpe_delta_m),
        matched=matched,
    )
