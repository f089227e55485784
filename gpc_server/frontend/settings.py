"""The front-end's settings: the `frontend` section of the one config tree (`GPCConfig`).

Each class belongs to one stage and is documented next to its code: `FreeSpaceSettings`
(`free_space.py`), `RingSearchSettings` (`wide_search.py`), `VerifySettings` (`verification.py`),
`HypothesisSettings` (`range_hypothesis.py`), `FrameHypothesisSettings` (`frame_hypothesis.py`)
and `FrontEndSettings` (`pipeline.py`), which holds the others. They live here, apart from that
code, so that `gpc_server.config` can hold them without importing torch or GTSAM; the stage
modules re-export them. Set them like any other section: `GPC_FRONTEND__MIN_CONFIDENCE=0.9`,
`GPC_FRONTEND__VERIFY__MIN_SUPPORT=4`, or a `frontend:` mapping in the YAML file (`GPC_CONFIG`).
Until 2026-12-14 they were frozen dataclasses outside the tree: not settable from the
environment or a config file, and absent from `gpc config dump` and result folders.
"""

from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict


class _Settings(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class FreeSpaceSettings(_Settings):
    cell_m: float = 0.5
    endpoint_clear_m: float = 0.75  # the end of each beam is not counted as free (noise, grazing)
    max_beams: int = 90  # per scan, evenly subsampled


class RingSearchSettings(_Settings):
    arc_step_m: float = 1.0  # bearing step along the ring, as an arc length
    radial_step_m: float = 0.75
    yaw_bins: int = 90
    cell_m: float = 0.5  # occupancy grid of scan a (dilated by one cell)
    max_points: int = 120  # of scan b, evenly subsampled
    top_k: int = 6  # distinct hypotheses refined by ICP
    distinct_m: float = 2.0  # hypotheses closer than this (and `distinct_rad`) are one
    distinct_rad: float = math.radians(15.0)
    min_overlap: float = 0.25  # fraction of b's points on a's cells, before ICP
    icp_min_fitness: float = 0.35  # far scans share less: ICP's matched fraction to accept


class VerifySettings(_Settings):
    min_support: int = 3
    min_support_without_ranges: int = 5
    agree_m: float = 0.6
    agree_rad: float = math.radians(6.0)
    drift_frac: float = 0.05  # of the path walked between two matches' keyframes
    min_ranges: int = 10
    range_window_s: float = 20.0  # ranges this close to the matches' stamps are checked
    max_range_median_m: float = 0.35
    range_inlier_m: float = 0.75
    min_range_inlier_frac: float = 0.8
    range_every_s: float = 0.5  # ranges kept per agent pair (thinning)
    # cliques tried per verification: one the ranges refute is set aside and the largest of the
    # rest is tried (an aliased clique may outnumber the true one: `verify`)
    max_cliques: int = 4
    # silence (agents that declare `AgentSpec.range_reach_m`): a hypothesis that puts the two
    # within `silence_reach_frac` of the shorter reach at `min_ranges` or more stamps (one per
    # `range_every_s`, within `range_window_s` of the matches), while at `silence_refute_frac`
    # of them no range joined the two, is refuted
    silence_reach_frac: float = 0.7
    silence_refute_frac: float = 0.8


class HypothesisSettings(_Settings):
    window_s: float = 30.0  # ranges this recent (dead-reckoning drift stays small)
    min_ranges: int = 12
    max_rms: float = 2.0  # whitened RMS, as the graph's `range_merge_max_rms`
    max_sigma_m: float = 1.0  # at b's mean ranging position (module docstring)
    max_sigma_rad: float = 0.25
    # a distinct local minimum within this chi-square of the best (the mirror, or a flat
    # direction that the Fisher information's pseudo-inverse reports as certain) refuses the fit
    min_gap: float = 11.34  # chi-square, 3 dof, 99 %


class FrameHypothesisSettings(_Settings):
    enabled: bool = True  # module docstring: the measured cost and gain, docs/frontend.md
    every_s: float = 2.0  # refit a frame pair at most this often (when it has new ranges)
    window_s: float = 30.0  # ranges this recent
    scan_window_s: float = 30.0  # keyframe scans this recent, for the free-space check
    min_ranges: int = 20
    max_rms: float = 2.0
    max_sigma_m: float = 0.5
    max_sigma_rad: float = 0.15
    min_gap: float = 11.34  # chi-square, 3 dof, 99 %
    # a fit that puts keyframes of the two frames within the learned search's reach ("near"),
    # or whose frames have kept scan matches waiting in verification ("scans"), is left to the
    # scans (the range-hypothesis box searches aim there, and a verified scan match is more
    # exact): this path is for agents that share no view. Measured on dev indoor 2003 without
    # "scans": a2 merged on a fit 3.9 degrees off and the run's RMSE went 0.071 -> 0.134 m
    leave_shared_views_to_scans: bool = True
    min_support: int = 100
    max_violation_frac: float = 0.1
    # fits that passed (1) and (2) and agree; 2 since session 7 (3 left mixed seed 3003's a1,
    # whose ranges come in its last 10 s, one fit short: module docstring)
    min_agreeing: int = 2
    # a frame whose agents carry no lidar (radio: RSSI to beacons, no shared view) leaves free
    # space nothing to test: its fits pass on the gates, and this many must agree
    min_agreeing_without_scans: int = 3
    # also fit the unknown frames against each other, not only against the world group
    # (module docstring, "Unknown frames"): a chain of them merges into one, which then links
    # to the world on all its ranges at once
    between_unknown_frames: bool = True
    agree_window_s: float = 12.0
    agree_m: float = 1.0
    agree_rad: float = math.radians(5.0)
    cov_inflation: float = 25.0  # x the fit covariance: it merges, ranges and scans refine
    free_space: FreeSpaceSettings = FreeSpaceSettings()


class FrontEndSettings(_Settings):
    # the checkpoint the front-end runs: "main" (the shipped `gpc.pt`), "adapted" (the shipped
    # `gpc_carmen.pt`, fine-tuned on the Intel lab laser's odometry, `gpc train --adapt`), or a
    # path to one `gpc train` wrote
    weights: str = "main"
    keyframe_every_s: float = 2.0
    window: int = 40  # keyframes kept per agent
    top_k: int = 2  # pairs queued per new keyframe, best cosine first
    # and beyond those, the best-cosine pairs that the ranges prove within reach (`_matches`)
    in_reach_k: int = 2
    # the budget of eq. (14) searches per second, whole fleet; on dev seeds 2001-2003 (6 agents,
    # 60 s) 3/s merged as many agents as 5/s with a third fewer searches
    calibrations_per_s: float = 3.0
    queue_max_age_s: float = 10.0
    min_confidence: float = 0.85  # g of the alignment; measured: pair precision 0.66 -> 0.81
    # stop a search after its coarse level below this g: on 292 searches of two unseen runs it
    # cut 28 % of the searches that ended below min_confidence and lost 1 of 109 that passed
    min_coarse_g: float = 0.72
    icp_gate_m: float = 0.5
    icp_gate_rad: float = math.radians(5.0)
    cov_inflation: float = 10.0
    min_sigma_xy_m: float = 0.05
    min_sigma_rad: float = math.radians(1.0)
    max_pending: int = 30  # unverified matches kept per agent pair
    radio_factors: bool = False  # translation-only radio relative poses (module docstring)
    # Beyond the learned search's reach: the range ring search (`wide_search.py`) for keyframe
    # pairs whose distance the ranges bound to a band of at most `ring_max_band_m`, up to a
    # reach that scales with the sensor and the place: `ring_reach_frac` of the sensor's
    # range_max_m, and no farther than what both scans see (the `ring_extent_q` quantile of
    # their returns' ranges). Indoors (rooms of 4-8 m) that is about the learned reach; outdoors
    # with a 30 m lidar, 18 m.
    ring_reach_frac: float = 0.6
    ring_extent_q: float = 0.75
    ring_max_band_m: float = 3.0
    ring_max_dt_s: float = 2.0  # keyframes at most this far apart in time (ranges are local)
    ring_k: int = 1  # ring candidates queued per new keyframe (nearest upper bound first)
    ring_min_overlap: float = 0.4  # of b's points on a's cells after ICP (the match confidence)
    ring: RingSearchSettings = RingSearchSettings()
    # keep searching agent pairs that the graph put into one frame without a verified scan
    # match between them (its range-only alignments): their verified matches then refine it.
    # Optionally, `prior_k` more per new keyframe searched in a box (+-`prior_box_m`,
    # +-`prior_yaw_rad`) around the graph's current estimate of the pair (`_prior_matches`);
    # off: on dev seeds it changed nothing (indoor 2003 0.067 -> 0.066 m, mixed 2003 / 2004 never
    # queued one: range-aligned agents were farther apart than the scans reach)
    refine_range_merges: bool = True
    prior_k: int = 0
    prior_box_m: float = 2.0
    prior_yaw_rad: float = math.radians(20.0)
    # Range hypotheses (`range_hypothesis.py`): per open agent pair, a range-only fit of its
    # frame transform (refitted at most every `hypothesis_every_s`) aims up to `hypothesis_k`
    # box searches per new keyframe (+-`prior_box_m`, +-`prior_yaw_rad`) at the keyframes it puts
    # within both scans' reach; their matches are verified like any other (never merged on the
    # fit itself)
    hypothesis_k: int = 1
    hypothesis_every_s: float = 4.0
    hypothesis: HypothesisSettings = HypothesisSettings()
    # Range-only fits of a graph frame against the world group that free space and agreement
    # over time confirm (`frame_hypothesis.py`), for agents that never share a view
    frame_hypothesis: FrameHypothesisSettings = FrameHypothesisSettings()
    verify: VerifySettings = VerifySettings()
