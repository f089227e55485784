"""Range-only hypotheses of an agent pair's frame transform, to aim a scan search (never to merge).

The graph merges two frames on ranges alone only when the range-only fit is well conditioned
(`FleetGraph._try_range_merge`: Fisher-information sigmas within 0.5 m where b ranged and 0.1
rad, no rival minimum), and even those gates are not a safe merge rule (docs/frontend.md,
session 4: a looser variant passed 12 dev runs and merged a test run 5 m off). A fit just
outside them is still a good guess of *where* agent b is in agent a's frame. This module makes
that guess per agent pair from what the front-end already records (`verification.FleetEvidence`:
own-frame dead reckoning and the thinned ranges): the least-squares H_a_b of eq. (3) over the
ranges of the last `window_s` (`graph.gating.align_frames_from_ranges`, 24 starts),
kept as a hypothesis when its whitened RMS is at most `max_rms`, its sigmas where the agents
ranged are within `max_sigma_m` / `max_sigma_rad`, and no distinct local minimum comes within
`min_gap` of it (parallel straight paths leave a circle of solutions; the Fisher information's
pseudo-inverse gives its flat direction a zero sigma, so the sigma test alone passes them).

The front-end then searches scan pairs that the hypothesis puts within the scans' reach, in a box
around the pose it predicts (`wide_search.ring_search(around=...)`), and every match found goes
through the same verification as all others (three mutually consistent matches from two
keyframes of each agent, the ranges agree, no rival). So a wrong hypothesis costs searches, not a
merge: the scans must overlap where it says they do, several times over.

Sigma where the agents ranged: the fit's covariance is in GTSAM's right-perturbation tangent at
b's frame origin (T_true = T Exp(xi)); the point p of b's frame moves by R (v + omega J p), so its
covariance is R A cov A^T R^T with A = [I, J p]. At b's mean ranging position this does not grow
with the distance from b's origin, which a heading sigma turns into translation there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gpc_server.frontend.settings import HypothesisSettings
from gpc_server.frontend.verification import FleetEvidence
from graph.gating import align_frames_from_ranges, point_sigma_m


@dataclass(frozen=True)
class RangeHypothesis:
    """H_a_b: agent b's own odometry frame in agent a's (x_m, y_m, theta_rad), from ranges."""

    agent_a: str
    agent_b: str
    H_a_b: np.ndarray  # (3,)
    sigma_m: float  # largest translation sigma at b's mean ranging position
    sigma_rad: float
    rms_whitened: float
    runner_up_gap: float
    ranges: int
    last_stamp_s: float


def fit_range_hypothesis(
    ev: FleetEvidence,
    agent_a: str,
    agent_b: str,
    now_s: float,
    settings: HypothesisSettings = HypothesisSettings(),
) -> RangeHypothesis | None:
    """The range-only H_a_b over the last `window_s` of ranges between a and b, or None when
    there are too few or the fit is outside the settings' gates."""
    s = settings
    stamps, values = ev.ranges_between(agent_a, agent_b)
    keep = (stamps >= now_s - s.window_s) & (stamps <= now_s + 1e-6)
    if keep.sum() < s.min_ranges:
        return None
    stamps, values = stamps[keep], values[keep]
    p_a = ev.poses_at(agent_a, stamps)[:, :2]
    p_b = ev.poses_at(agent_b, stamps)[:, :2]
    sigma = 0.5 * (ev.tracks[agent_a].spec.range_sigma_m + ev.tracks[agent_b].spec.range_sigma_m)
    fit = align_frames_from_ranges(p_a, p_b, values, np.full(len(values), sigma))
    sigma_m = point_sigma_m(fit.cov_xyt, p_b.mean(axis=0))
    sigma_rad = float(np.sqrt(fit.cov_xyt[2, 2]))
    if (
        fit.rms_whitened > s.max_rms
        or sigma_m > s.max_sigma_m
        or sigma_rad > s.max_sigma_rad
        or fit.runner_up_gap < s.min_gap
    ):
        return None
    T = fit.T_A_B
    return RangeHypothesis(
        agent_a=agent_a,
        agent_b=agent_b,
        H_a_b=np.array([T.x(), T.y(), T.theta()]),
        sigma_m=sigma_m,
        sigma_rad=sigma_rad,
        rms_whitened=fit.rms_whitened,
        runner_up_gap=float(fit.runner_up_gap),
        ranges=int(len(values)),
        last_stamp_s=float(stamps[-1]),
    )
