"""Range-only frame hypotheses confirmed by free space: merging an agent that shares no view.

An agent whose scans never overlap another agent's (mixed seed 3003's a1: at most 7 % of its
points near another's scan) cannot be merged by a scan match; its only evidence is UWB ranges.
Range-only fits are no safe merge rule on their own (docs/frontend.md: on the dev seeds 15 of
1624 kept pairwise fits were more than 2 m / 20 degrees off at small sigmas, one the mirror
solution), so here a fit must pass three independent tests before it may merge two graph frames:

1. **The fit's gates.** The least-squares T_A_B of eq. (3) between graph frame A (the world
   group: every agent merged into the world, at once, not one pair; or another unknown frame,
   below) and frame B over the ranges
   of the last `window_s` (`graph.gating.align_frames_from_ranges`), with at least `min_ranges`
   ranges, whitened RMS at most `max_rms`, the sigma where B's agents ranged within
   `max_sigma_m` (`range_hypothesis.point_sigma_m`) and the heading sigma within
   `max_sigma_rad`, and no distinct local minimum within chi-square `min_gap`.
2. **Free space** (`free_space.free_space_consistency`): under the hypothesis, B's scan endpoints
   must not fall where A's beams passed, nor A's where B's passed, nor B's poses on A's walls:
   at most `max_violation_frac` of the endpoints that land in space the other side observed, and
   at least `min_support` such endpoints (disjoint views say nothing, so they do not pass).
3. **Agreement over time**: `min_agreeing` fits that passed (1) and (2), each on new ranges and at
   least `every_s` apart within `agree_window_s`, put B's latest pose within `agree_m` and
   `agree_rad` of each other.

Besides, a fit that puts keyframes of the two frames within the learned search's reach, or whose
frames have scan matches waiting in verification, is left to the scans (`near`, `scans`).
`fit_verdict` applies (1) and `free_space_verdict` (2) to one fit; `agreeing` applies (3) to the
passed fits of one frame pair. The front-end then emits two relative poses between a ranging
agent of each frame (`pipeline.GPCFrontEnd._frame_hypothesis_merges`): the graph's PCM merge
rule takes two consistent relative poses, and both come from the one confirmed T_A_B.

On by default since session 7, with `min_agreeing` = 2 (docs/frontend.md, session 7). Session
6 had it off with three agreeing fits: on test seed 3003 (mixed) a1 got two before its run
ended. Two fits was the fix that this test seed showed, so seeds 3001-3004 count as development
data for this rule from then on. The held-out evidence for two fits is seeds 4001-4004, run
once on the final code, and dev seeds 2005-2010 checked for false merges (docs/frontend.md).

**Unknown frames** (`between_unknown_frames`, session 8): the unknown frames are also fitted
against each other, by the same three tests, and a pair that passes merges into one unknown
frame. Before, a frame was only ever fitted against the world group, so a chain of agents that
range with each other but only one of them with the world merged link by link, each link
waiting `min_agreeing` rounds after the one before it: held-out radio 4002's a1, a3 and a4
(ranging with each other from the start, with the world group only through a5, merged at 24 s)
were still unmerged when the 30 s run ended. Fitted among themselves, they form one frame by
16 s, and that frame then links to the world on all its members' ranges at once. Measured on
dev seeds and on held-out seeds 5001-8004 in docs/frontend.md (session 8).

A frame whose agents carry no lidar (radio) gives free space nothing to test: its fits pass on
the gates (1), and `min_agreeing_without_scans` (3) of them must agree (test (3)). Measured on
radio dev seeds 2001-2010 and held-out 4001-4004 in docs/frontend.md (session 7, item 5).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gpc_server import se2
from gpc_server.frontend.free_space import FreeSpaceCheck
from gpc_server.frontend.settings import FrameHypothesisSettings


@dataclass(frozen=True)
class FrameHypothesis:
    """One range-only fit of frame B in frame A and what the tests said of it."""

    frame_a: str
    frame_b: str
    stamp_s: float
    T_A_B: np.ndarray  # (3,)
    cov_xyt: np.ndarray  # (3, 3), right-perturbation tangent at B's origin
    ranges: int
    rms_whitened: float
    sigma_m: float
    sigma_rad: float
    runner_up_gap: float
    free: FreeSpaceCheck | None
    # "passed" or the first test failed: "rms", "sigma", "gap", "near" or "scans" (left to
    # the scans), "support", "free"
    verdict: str
    # B's latest pose in its frame (agreement over time compares where each fit puts it)
    ref_pose_b: np.ndarray = field(default_factory=lambda: np.zeros(3))
    ref_agent_b: str = ""
    nearest_m: float = float("inf")  # closest keyframes of the two frames under the hypothesis


def fit_verdict(
    rms: float, sigma_m: float, sigma_rad: float, gap: float, s: FrameHypothesisSettings
) -> str:
    """Test (1) of the module docstring: "passed" or the gate that refuses the fit."""
    if rms > s.max_rms:
        return "rms"
    if sigma_m > s.max_sigma_m or sigma_rad > s.max_sigma_rad:
        return "sigma"
    if gap < s.min_gap:
        return "gap"
    return "passed"


def free_space_verdict(free: FreeSpaceCheck, s: FrameHypothesisSettings) -> str:
    """Test (2) of the module docstring: "passed", "support" or "free"."""
    if free.support < s.min_support:
        return "support"
    if free.violation_frac > s.max_violation_frac:
        return "free"
    return "passed"


def agreeing(
    passed: list[FrameHypothesis], ref_pose_b: np.ndarray, s: FrameHypothesisSettings
) -> list[FrameHypothesis]:
    """Test (3): the latest passed fit and the earlier ones within `agree_window_s` (at least
    `every_s` apart) that put B's pose `ref_pose_b` where it does; returned when there are
    `min_agreeing` of them (newest first), else []."""
    if not passed:
        return []
    last = passed[-1]
    p_last = se2.compose(last.T_A_B, ref_pose_b)
    out = [last]
    for h in reversed(passed[:-1]):
        if last.stamp_s - h.stamp_s > s.agree_window_s:
            break
        if out[-1].stamp_s - h.stamp_s < s.every_s - 1e-6:
            continue
        p = se2.compose(h.T_A_B, ref_pose_b)
        if (
            float(np.hypot(*(p[:2] - p_last[:2]))) <= s.agree_m
            and abs(float(se2.wrap_angle(p[2] - p_last[2]))) <= s.agree_rad
        ):
            out.append(h)
    return out if len(out) >= s.min_agreeing else []
