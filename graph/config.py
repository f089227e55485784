"""Configuration of the back-end (`graph` section of the one config tree in gpc_server/config.py).

Kept here, as plain pydantic, so that `graph/` needs nothing above it. Every field carries its
unit in its name; every default is one the tests run with.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

RobustKernel = Literal["none", "huber", "cauchy"]


class ScanMatchConfig(BaseModel):
    """2D point-to-plane ICP (open3d), coarse to fine over voxel sizes."""

    model_config = ConfigDict(extra="forbid")

    voxel_sizes_m: tuple[float, ...] = (0.2, 0.1, 0.05)
    max_correspondence_voxels: float = Field(
        default=3.0, gt=0, description="correspondence radius per level, in voxel sizes"
    )
    max_iterations_per_level: int = Field(default=30, ge=1)
    normal_neighbours: int = Field(default=8, ge=3)
    min_fitness: float = Field(
        default=0.5, ge=0, le=1, description="matched fraction of source points to accept"
    )


class GraphConfig(BaseModel):
    """iSAM2 back-end settings. Sigmas are 1-sigma, in metres and radians."""

    model_config = ConfigDict(extra="forbid")

    # --- priors: an anchored agent's start pose, and the gauge of an unmerged agent's own frame
    prior_sigma_xy_m: float = Field(default=0.01, gt=0)
    prior_sigma_theta_rad: float = Field(default=0.01, gt=0)
    gauge_sigma_xy_m: float = Field(
        default=1e-3, gt=0, description="pins an unmerged frame's origin"
    )
    gauge_sigma_theta_rad: float = Field(default=1e-3, gt=0)
    # weak prior left on a merged agent's first pose (keeps its frame determined, adds ~nothing)
    merged_anchor_sigma_xy_m: float = Field(default=10.0, gt=0)
    merged_anchor_sigma_theta_rad: float = Field(default=1.0, gt=0)

    # --- keyframing: a new pose after moving or turning more than this, or after max_interval
    keyframe_distance_m: float = Field(default=0.5, ge=0)
    keyframe_angle_rad: float = Field(default=0.25, ge=0)
    keyframe_max_interval_s: float | None = Field(
        default=None, gt=0, description="None: no time limit"
    )
    odometry_history_s: float = Field(
        default=60.0, gt=0, description="how far back a late relative pose can still be attached"
    )

    # --- ranges, eq. (3): a range forces a keyframe on both agents; thin them to bound cost
    range_min_interval_s: float = Field(
        default=0.5,
        ge=0,
        description="per pair of agents in one frame; closer ranges are skipped and counted as"
        " thinned (range-bearings too)",
    )
    range_min_interval_across_frames_s: float = Field(
        default=0.1,
        ge=0,
        description="the same for two agents in different frames: the ranges a merge commits",
    )
    range_merge_interval_s: float = Field(
        default=0.5,
        ge=0,
        description="per pair, the spacing of the cross-frame ranges a range alignment fits (the"
        " merge buffer's); those in between are kept, and committed once the pair shares a frame",
    )
    range_sigma_m: float = Field(
        default=0.1, gt=0, description="used when a range comes without sigma"
    )

    # --- robustness of inter-agent and loop-closure factors
    robust_kernel: RobustKernel = "cauchy"
    robust_kernel_width: float = Field(default=2.0, gt=0, description="in whitened units (sigmas)")
    gate_probability: float = Field(
        default=0.99, gt=0, lt=1, description="chi-square gate on the innovation against marginals"
    )
    min_relative_pose_confidence: float = Field(default=0.0, ge=0, le=1)

    # --- merging unmerged agents into the anchored component
    merge_min_consistent: int = Field(
        default=2,
        ge=1,
        description="pairwise-consistent relative poses needed before a merge (PCM)",
    )
    range_merge_min_count: int = Field(
        default=12,
        ge=4,
        description="buffered ranges between two frames before an alignment is tried",
    )
    range_merge_max_rms: float = Field(
        default=2.0,
        gt=0,
        description="largest whitened RMS residual of an accepted range alignment",
    )
    merge_buffer_size: int = Field(
        default=64,
        ge=4,
        description="cross-frame ranges (per frame pair: `range_buffer_per_frame_pair`),"
        " relative poses and range-bearings kept while waiting for a merge",
    )
    range_buffer_per_frame_pair: bool = Field(
        default=True,
        description="bound the ranges a range alignment fits per pair of frames, each pair"
        " keeping its newest `merge_buffer_size`; off: one buffer of that size for all pairs,"
        " where three ranging pairs each keep about a third",
    )
    merge_overflow_size: int = Field(
        default=4096,
        ge=0,
        description="cross-frame ranges pushed out of that buffer, kept to commit once their"
        " agents share a frame (oldest dropped first)",
    )
    merge_unfitted_size: int = Field(
        default=16384,
        ge=0,
        description="cross-frame ranges between the merge buffer's (range_merge_interval_s),"
        " kept to commit once their agents share a frame (oldest dropped first)",
    )
    range_merge_max_sigma_m: float = Field(
        default=0.5,
        gt=0,
        description="largest translation sigma of an accepted range or range-bearing alignment,"
        " where the agents of the frame it moves measured",
    )
    range_merge_max_sigma_rad: float = Field(
        default=0.1, gt=0, description="largest heading sigma of an accepted alignment"
    )
    range_merge_scale_by_residuals: bool = Field(
        default=True,
        description="gate a range alignment on its covariance times its a-posteriori variance"
        " factor (chi-square / (n - 3), where above 1): the fit takes the agents' estimated"
        " positions as exact, and their errors show in the residuals"
        " (`gating.RangeAlignment.variance_factor`)",
    )

    scan_matching: ScanMatchConfig = Field(default_factory=ScanMatchConfig)

    # --- iSAM2 (bounded cost comes from keyframing and range thinning; no fixed lag yet)
    relinearize_threshold: float = Field(default=0.01, gt=0)
    relinearize_skip: int = Field(default=1, ge=1)
    extra_iterations: int = Field(
        default=0, ge=0, description="extra iSAM2 update() calls per step (0: one update per step)"
    )
    rebase_every_factors: int | None = Field(
        default=250,
        ge=1,
        description="rebuild iSAM2 fresh from the factors as plain data every this many new "
        "factors (at least 1/8 of those committed): a snapshot is that state plus the calls "
        "since (graph/graph_state.py); None: never",
    )
