"""Wire schemas: what an agent sends and what the run log stores (pydantic v2).

These models are the one contract between robots, the HTTP API and the replay tools: the run log
(`docs/run-log.md`) stores exactly these packets, so a replayed run and a live fleet go through the
same code. This module is a contract leaf and imports nothing else of the project.

Units and frames are spelled in the field names: `_m`, `_rad`, `_s`, `_dbm`. Poses are SE(2)
`(x, y, theta)` of the agent's body frame in the world frame (or in the agent's own start frame
when its start is unknown). Body frame: x forward, y left, z up.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    PlainSerializer,
    WithJsonSchema,
    model_validator,
)

SensorKind = Literal["lidar2d", "lidar3d", "radio"]
SCHEMA_VERSION = 1


def _as_finite_float32(value: Any) -> np.ndarray:
    """Accept a list (JSON) or an ndarray (binary body, run log); refuse non-finite numbers."""
    try:
        arr = np.asarray(value, dtype=np.float32)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"expected an array of numbers: {exc}") from exc
    if arr.ndim == 0:
        raise ValueError("expected an array of numbers, got a scalar")
    if not np.all(np.isfinite(arr)):
        bad = int(np.flatnonzero(~np.isfinite(arr.reshape(-1)))[0])
        raise ValueError(
            f"array holds a non-finite number (first at flat index {bad}); "
            "send 0.0 for a beam with no return, never NaN or inf"
        )
    return arr


FloatArray = Annotated[
    np.ndarray,
    BeforeValidator(_as_finite_float32),
    PlainSerializer(lambda a: a.tolist(), when_used="json"),
    WithJsonSchema({"type": "array", "items": {}}),
]


class _Model(BaseModel):
    model_config = ConfigDict(
        extra="forbid", allow_inf_nan=False, arbitrary_types_allowed=True, frozen=True
    )


class Pose2D(_Model):
    """An SE(2) pose: metres and radians."""

    x: float
    y: float
    theta: float


# --- sensor and agent descriptions (sent once, at registration) -------------------------------


class Lidar2DParams(_Model):
    """A planar laser scanner; beam k points at `angle_min_rad + k * angle_increment_rad`."""

    kind: Literal["lidar2d"] = "lidar2d"
    num_beams: int = Field(360, gt=0, le=8192)
    angle_min_rad: float = -np.pi
    angle_increment_rad: float = 2 * np.pi / 360
    range_min_m: float = Field(0.05, ge=0)
    range_max_m: float = Field(30.0, gt=0)
    range_sigma_m: float = Field(0.025, gt=0)

    def beam_angles_rad(self) -> np.ndarray:
        return self.angle_min_rad + self.angle_increment_rad * np.arange(self.num_beams)


class Lidar3DParams(_Model):
    """A spinning multi-beam lidar; a scan is a `rows x cols` range image, row-major.

    Row r looks at elevation `linspace(elevation_min_rad, elevation_max_rad, rows)[r]`, column c at
    azimuth `-pi + c * 2 pi / cols`. The sensor sits `mount_height_m` above the floor.
    """

    kind: Literal["lidar3d"] = "lidar3d"
    rows: int = Field(16, gt=0, le=256)
    cols: int = Field(1024, gt=0, le=8192)
    elevation_min_rad: float = float(np.deg2rad(-15.0))
    elevation_max_rad: float = float(np.deg2rad(15.0))
    mount_height_m: float = Field(0.5, gt=0)
    range_min_m: float = Field(0.3, ge=0)
    range_max_m: float = Field(100.0, gt=0)
    range_sigma_m: float = Field(0.03, gt=0)

    @property
    def num_beams(self) -> int:
        return self.rows * self.cols

    def directions_body(self) -> np.ndarray:
        """Unit ray directions, (rows * cols, 3), row-major."""
        elev = np.linspace(self.elevation_min_rad, self.elevation_max_rad, self.rows)
        azim = -np.pi + 2 * np.pi * np.arange(self.cols) / self.cols
        el, az = np.meshgrid(elev, azim, indexing="ij")  # (rows, cols)
        d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)
        return d.reshape(-1, 3)


class RadioParams(_Model):
    """Received signal strength from fixed beacons (log-distance path loss with shadowing)."""

    kind: Literal["radio"] = "radio"
    beacon_ids: list[str]
    beacon_xy_m: list[tuple[float, float]]
    p0_dbm: float = -40.0
    path_loss_exponent: float = 2.0
    wall_attenuation_db: float = 3.4
    shadowing_sigma_db: float = 4.0
    floor_dbm: float = -100.0

    @property
    def num_beams(self) -> int:
        return len(self.beacon_ids)

    @model_validator(mode="after")
    def _same_length(self) -> RadioParams:
        if len(self.beacon_ids) != len(self.beacon_xy_m):
            raise ValueError(
                f"beacon_ids has {len(self.beacon_ids)} entries but beacon_xy_m has "
                f"{len(self.beacon_xy_m)}: give one position per beacon"
            )
        return self


SensorParams = Annotated[Lidar2DParams | Lidar3DParams | RadioParams, Field(discriminator="kind")]


class OdometryNoise(_Model):
    """1-sigma noise of the control input u = (v, omega) of eq. (1), per packet.

    sigma_v = v_frac * |v| + v_floor_mps, sigma_omega = omega_frac * |omega| + omega_floor_radps.
    """

    v_frac: float = Field(0.05, ge=0)
    omega_frac: float = Field(0.05, ge=0)
    v_floor_mps: float = Field(0.01, ge=0)
    omega_floor_radps: float = Field(0.02, ge=0)


class ScanOdometryNoise(_Model):
    """1-sigma error per packet of a lidar2d agent's scan-to-local-map odometry
    (`fusion.odometry_source` `scan-icp`), a random walk in x, y (each) and heading.

    Registration to a local map errs mostly by a bounded amount that does not add up from packet
    to packet, which a per-packet random walk cannot say: give the sigmas at the horizon the
    estimate spans between loops (a few seconds), not of one packet, or the covariances come out
    loose. `python -m gpc_server.lidar_odometry` measures them (a CARMEN log against its
    relations, or the simulator against its truth).
    """

    sigma_xy_m: float = Field(gt=0)
    sigma_theta_rad: float = Field(gt=0)


class AgentSpec(_Model):
    """An agent as registered: its id, its sensor, and its start pose if known."""

    agent_id: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.\-]+$")
    sensor: SensorParams
    odometry_noise: OdometryNoise = OdometryNoise()
    scan_odometry_noise: ScanOdometryNoise | None = Field(
        None,
        description="lidar2d agents: the scan odometry's per-packet sigmas (omit: the server's "
        "fusion.scan_odometry_sigma_*)",
    )
    range_sigma_m: float = Field(0.133, gt=0)
    # the UWB radio's reach: two agents with it that this close never range are evidence
    range_reach_m: float | None = Field(
        None,
        gt=0,
        description="how far this agent's UWB radio ranges (omit if unknown); a frame "
        "hypothesis that puts two such agents well within reach while they never ranged is "
        "refuted",
    )
    start_pose: Pose2D | None = None
    # how well the start pose is known (1-sigma); omit for the server's graph.prior_sigma_*
    start_sigma_xy_m: float | None = Field(
        None, gt=0, description="1-sigma of start_pose in x and y (omit: the server's default)"
    )
    start_sigma_theta_rad: float | None = Field(
        None, gt=0, description="1-sigma of start_pose's heading (omit: the server's default)"
    )

    @model_validator(mode="after")
    def _start_sigmas_need_a_start(self) -> AgentSpec:
        if self.start_pose is None and (
            self.start_sigma_xy_m is not None or self.start_sigma_theta_rad is not None
        ):
            raise ValueError(
                "start_sigma_xy_m / start_sigma_theta_rad say how well start_pose is known: "
                "give start_pose too, or leave the sigmas out"
            )
        return self

    def without_start(self) -> AgentSpec:
        """This agent with its start unknown (no start pose, no start sigmas)."""
        return self.model_copy(
            update={"start_pose": None, "start_sigma_xy_m": None, "start_sigma_theta_rad": None}
        )

    def start_cov_xyt(self, default_xy_m: float, default_theta_rad: float) -> np.ndarray | None:
        """The start pose's covariance (diagonal, x y theta), each sigma the declared one or
        the default given; None without a start pose."""
        if self.start_pose is None:
            return None
        sxy = default_xy_m if self.start_sigma_xy_m is None else self.start_sigma_xy_m
        sth = (
            default_theta_rad if self.start_sigma_theta_rad is None else self.start_sigma_theta_rad
        )
        return np.diag([sxy**2, sxy**2, sth**2])

    def check_scan(self, scan: Scan) -> None:
        """Raise ValueError when a scan does not fit this agent's sensor."""
        if scan.kind != self.sensor.kind:
            raise ValueError(
                f"agent {self.agent_id!r} has a {self.sensor.kind} sensor but the scan is "
                f"{scan.kind!r}: register the agent with the sensor it really carries"
            )
        values = scan.values()
        if scan.points_xyz_m is None and values.size != self.sensor.num_beams:
            raise ValueError(
                f"agent {self.agent_id!r} expects {self.sensor.num_beams} values per "
                f"{scan.kind} scan, got {values.size}"
            )


# --- measurements (sent continuously) --------------------------------------------------------


class Odometry(_Model):
    """Motion since the agent's previous packet, in one of two forms.

    - `twist`: the control input u = (v_mps, omega_radps) of eq. (1), held for dt_s;
    - `delta`: a body-frame pose increment (dx_m, dy_m, dtheta_rad), e.g. from wheel encoders or
      KISS-ICP.
    """

    v_mps: float | None = None
    omega_radps: float | None = None
    dt_s: float | None = Field(None, gt=0)
    dx_m: float | None = None
    dy_m: float | None = None
    dtheta_rad: float | None = None

    @model_validator(mode="after")
    def _one_form(self) -> Odometry:
        twist = (self.v_mps, self.omega_radps, self.dt_s)
        delta = (self.dx_m, self.dy_m, self.dtheta_rad)
        has_twist = all(v is not None for v in twist)
        has_delta = all(v is not None for v in delta)
        if has_twist == has_delta or any(v is None for v in (twist if has_twist else delta)):
            raise ValueError(
                "odometry needs exactly one complete form: (v_mps, omega_radps, dt_s) or "
                "(dx_m, dy_m, dtheta_rad)"
            )
        return self

    @property
    def is_twist(self) -> bool:
        return self.v_mps is not None


class Scan(_Model):
    """One scan in the agent's body frame; geometry (beam angles, beacons) is in its AgentSpec.

    Exactly one of: `ranges_m` (lidar2d: K beams; lidar3d: rows*cols range image, row-major; a
    value outside [range_min_m, range_max_m], canonically 0.0, is a beam with no return),
    `points_xyz_m` (lidar3d as a point cloud, P x 3), or `rssi_dbm` (radio: one per beacon).
    """

    kind: SensorKind
    ranges_m: FloatArray | None = None
    points_xyz_m: FloatArray | None = None
    rssi_dbm: FloatArray | None = None

    @model_validator(mode="after")
    def _one_payload(self) -> Scan:
        given = [
            n for n in ("ranges_m", "points_xyz_m", "rssi_dbm") if getattr(self, n) is not None
        ]
        allowed = {"lidar2d": {"ranges_m"}, "lidar3d": {"ranges_m", "points_xyz_m"}}
        ok = allowed.get(self.kind, {"rssi_dbm"})
        if len(given) != 1 or given[0] not in ok:
            raise ValueError(
                f"a {self.kind} scan carries exactly one of {sorted(ok)}, got {given or 'none'}"
            )
        if self.ranges_m is not None and (self.ranges_m.ndim != 1 or np.any(self.ranges_m < 0)):
            raise ValueError("ranges_m must be a flat array of non-negative ranges")
        if self.points_xyz_m is not None and (
            self.points_xyz_m.ndim != 2 or self.points_xyz_m.shape[1] != 3
        ):
            raise ValueError(f"points_xyz_m must be P x 3, got {self.points_xyz_m.shape}")
        if self.rssi_dbm is not None and self.rssi_dbm.ndim != 1:
            raise ValueError("rssi_dbm must be a flat array, one value per beacon")
        return self

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Scan) or other.kind != self.kind:
            return False
        return all(
            (a is None and b is None) or (a is not None and b is not None and np.array_equal(a, b))
            for a, b in (
                (self.ranges_m, other.ranges_m),
                (self.points_xyz_m, other.points_xyz_m),
                (self.rssi_dbm, other.rssi_dbm),
            )
        )

    __hash__ = None  # type: ignore[assignment]  # arrays are not hashable

    def values(self) -> np.ndarray:
        for name in ("ranges_m", "points_xyz_m", "rssi_dbm"):
            arr = getattr(self, name)
            if arr is not None:
                return arr
        raise AssertionError("unreachable: validated to carry one payload")


class RangeMeasurement(_Model):
    """A range d_ij from this agent to another, eq. (3) (e.g. UWB two-way ranging)."""

    to_agent: str = Field(min_length=1, max_length=64)
    range_m: float = Field(ge=0)
    sigma_m: float | None = Field(None, gt=0)


class LandmarkRange(_Model):
    """A range from this agent to a fixed landmark of the known map M (e.g. a UWB anchor), eq. (3)
    with one end known: the landmark's position is `RunMeta.landmarks_xy_m[landmark_id]`."""

    landmark_id: str = Field(min_length=1, max_length=64)
    range_m: float = Field(ge=0)
    sigma_m: float | None = Field(None, gt=0)


class RangeBearing(_Model):
    """Range and bearing (body frame, counter-clockwise from x) to another agent or a landmark.

    Exactly one of `to_agent` (an inter-agent measurement, e.g. MRCLAM robot barcodes) or
    `landmark_id` (a landmark of the known map M, `RunMeta.landmarks_xy_m`).
    """

    to_agent: str | None = Field(None, min_length=1, max_length=64)
    landmark_id: str | None = Field(None, min_length=1, max_length=64)
    range_m: float = Field(ge=0)
    bearing_rad: float
    sigma_range_m: float | None = Field(None, gt=0)
    sigma_bearing_rad: float | None = Field(None, gt=0)

    @model_validator(mode="after")
    def _one_target(self) -> RangeBearing:
        if (self.to_agent is None) == (self.landmark_id is None):
            raise ValueError("a range-bearing names exactly one of to_agent or landmark_id")
        return self


class MeasurementPacket(_Model):
    """What one agent sends for one time step. `seq` increases by one per packet per agent."""

    agent_id: str = Field(min_length=1, max_length=64)
    seq: int = Field(ge=0)
    stamp_s: float
    odometry: Odometry | None = None
    scan: Scan | None = None
    ranges: list[RangeMeasurement] = Field(default_factory=list)
    range_bearings: list[RangeBearing] = Field(default_factory=list)
    landmark_ranges: list[LandmarkRange] = Field(default_factory=list)


class GroundTruth(_Model):
    """The true pose of an agent at a stamp (simulator or motion capture)."""

    agent_id: str
    stamp_s: float
    pose: Pose2D
