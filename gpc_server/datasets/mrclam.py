"""UTIAS MRCLAM (Leung et al., IJRR 2011) as a run log: `mrclam:N[,key=value...]`.

Five iRobot Create robots (`robot1` .. `robot5`), 15 barcoded landmarks (`L6` .. `L20`, the
subject numbers of `Barcodes.dat`, as in CORA's pyfg versions), files under
`<data_dir>/mrclam/MRCLAM_DatasetN/` (see its `SOURCE.md`).

- Odometry (v, omega) at about 67 Hz per robot is integrated exactly (each sample held until the
  next) and resampled onto one fleet clock of `dt` s ticks; each tick's increment is sent as the
  twist whose unicycle arc reproduces it (`common.tick_twists`), so every robot has a packet at
  every tick and the noise model sees the true dt.
- Range-bearing measurements go to the nearest tick, moved into the body frame of that tick with
  the observer's own odometry (the target's motion in <= dt/2 is ignored: <= 1.3 cm at 0.26 m/s).
  Robot barcodes become `RangeBearing(to_agent=...)`, landmark barcodes
  `RangeBearing(landmark_id=...)`, with positions in `RunMeta.landmarks_xy_m`. Unknown barcodes
  are dropped and counted.
- The camera (`camera=1`): ranges divided by the robot's image-position scale
  1 + c0 + c2 b^2; sigmas from the residual spread; each sighting's sigmas inflated by
  `ar1_inflation` of the time since the previous sighting of the same target (their errors are
  correlated over seconds). The odometry (`odo_timing=1`) is moved 0.34 s later, and its noise
  sigmas are scaled by the calibrated factor. All of it is self-calibrated without truth on
  Datasets 1 and 2 (`mrclam_calibration`, `mrclam_innovations`, docs/real-data.md).
- Vicon ground truth (Dataset 6 only here) is interpolated at the ticks, never across gaps.

Options: `dt=0.1` (tick, s), `start=all|first|none` (which robots register their start pose,
from the truth at tick 0), `landmarks=1`, `robots=1` (keep landmark / robot-to-robot
measurements), `begin=0` and `duration=0` (a slice in seconds; 0: to the end), `camera=1`,
`odo_timing=1` (0: the raw session-2 conversion), `odo_sigma` (a factor on the odometry noise
sigmas; default the truth-free fit in `mrclam_calibration.json`, 1.992 from Datasets 1-2's
robot-to-robot sightings, `mrclam_innovations`; `odo_sigma=1` is session 3's scale).

Every calibrated value comes from `mrclam_calibration.json`, written by `gpc calibrate mrclam`.
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import asdict
from typing import Any

import numpy as np

from api.errors import DatasetError
from api.schemas import (
    AgentSpec,
    GroundTruth,
    Lidar2DParams,
    MeasurementPacket,
    Odometry,
    OdometryNoise,
    Pose2D,
    RangeBearing,
)
from gpc_server import se2
from gpc_server.config import GPCConfig
from gpc_server.datasets.common import (
    TwistTrack,
    data_path,
    fleet_ticks,
    interpolate_poses,
    load_table,
    parse_options,
    tick_twists,
)
from gpc_server.datasets.mrclam_calibration import (
    CameraModel,
    MrclamCalibration,
    barcode_subjects,
    read_calibration,
)
from gpc_server.datasets.mrclam_innovations import scale_noise
from gpc_server.runlog import RunHeader, RunLog, RunMeta

_log = logging.getLogger(__name__)

# The calibration the loader uses by default: `mrclam_calibration.json` beside this module,
# written by `gpc calibrate mrclam` (docs/real-data.md), never from Dataset 6's truth.
CALIBRATION = read_calibration()
N_ROBOTS = 5
DEFAULTS: dict[str, Any] = {
    "dt": 0.1,
    "start": "all",
    "landmarks": True,
    "robots": True,
    "begin": 0.0,
    "duration": 0.0,
    "camera": True,
    "odo_timing": True,
    "odo_sigma": CALIBRATION.odometry_sigma_factor,
}
# `camera=0`: the session-2 model, measured on Dataset 6 against Vicon at the ticks (robust std):
# sigma = 0.02 m + 3.5 % of the range, bearing 0.015 rad, every sighting independent.
RAW_CAMERA = CameraModel(sigma_range_floor_m=0.02, sigma_range_frac=0.035, sigma_bearing_rad=0.015)
# `camera=1` (default): self-calibrated without truth on Datasets 1 and 2 (`mrclam_calibration`,
# docs/real-data.md): range scale 1 + c0 + c2 b^2 of the image position, the residual spread
# after it, and the correlation times of consecutive sightings (AR(1) sigma inflation).
CAMERA = CALIBRATION.camera
SIGMA_BEARING_RAD = RAW_CAMERA.sigma_bearing_rad
# `odo_timing=1` (default): the logged (v, omega) describe the motion ODOMETRY_LAG_S after their
# stamps; self-calibrated without truth on Datasets 1 and 2 from the bearing change of
# landmarks seen twice during steady in-place turns (`mrclam_calibration.fit_odometry_timing`).
ODOMETRY_LAG_S = CALIBRATION.odometry_lag_s
# The shape of the odometry noise of the robots' (v, omega), as `OdometryNoise` per tick
# (session 2, fitted on Dataset 6 against Vicon over 1 s windows, white per tick: std of the
# 1 s error 0.012 m at 0.07 m/s, 0.014 rad standing, 0.068 rad at 0.2 rad/s; the logged
# velocities lag the motion in turns, hence the large omega fraction). Its scale, the option
# `odo_sigma`, defaults to CALIBRATION.odometry_sigma_factor: fitted without truth on Datasets 1
# and 2 from robot-to-robot sightings predicted by independent landmark filters
# (`mrclam_innovations`, docs/real-data.md).
ODOMETRY_NOISE = OdometryNoise(v_frac=0.2, omega_frac=0.7, v_floor_mps=0.02, omega_floor_radps=0.05)
VICON_MAX_GAP_S = 0.1
# No scans in MRCLAM (its camera gives only the range-bearing list); AgentSpec needs a sensor.
_NO_SCANS = Lidar2DParams()


def robot_id(subject: int) -> str:
    return f"robot{subject}"


def landmark_id(subject: int) -> str:
    return f"L{subject}"


def load_mrclam(
    arg: str, cfg: GPCConfig, *, calibration: MrclamCalibration | None = None
) -> RunLog:
    """The run log of MRCLAM Dataset N (see the module docstring for the options), with the
    shipped `CALIBRATION` or, for `gpc calibrate mrclam`'s fixed-point steps, `calibration`."""
    cal = CALIBRATION if calibration is None else calibration
    defaults = dict(DEFAULTS, odo_sigma=cal.odometry_sigma_factor)
    number, opt = parse_options(arg, defaults, dataset="mrclam")
    if not number.isdigit():
        raise DatasetError(f"mrclam needs a dataset number, e.g. mrclam:6 (got {arg!r})")
    if opt["start"] not in {"all", "first", "none"}:
        raise DatasetError(f"mrclam option start={opt['start']!r}: use all, first or none")
    folder = data_path(cfg, "mrclam", f"MRCLAM_Dataset{number}")
    subject_of = barcode_subjects(folder)
    marks = load_table(folder / "Landmark_Groundtruth.dat", 5)
    landmarks = {landmark_id(int(r[0])): (float(r[1]), float(r[2])) for r in marks}

    odometry = [load_table(folder / f"Robot{i}_Odometry.dat.gz", 3) for i in range(1, 6)]
    t0 = min(float(o[0, 0]) for o in odometry) + opt["begin"]
    t_end = min(float(o[-1, 0]) for o in odometry)
    if opt["duration"] > 0:
        t_end = min(t_end, t0 + opt["duration"])
    ticks = fleet_ticks(t0, t_end, opt["dt"])
    counts: Counter[str] = Counter()

    tracks, truth, rbs = [], [], []
    for i, odo_table in enumerate(odometry, start=1):
        lag_s = cal.odometry_lag_s if opt["odo_timing"] else 0.0
        track = TwistTrack(odo_table[:, 0] + lag_s, odo_table[:, 1], odo_table[:, 2])
        tracks.append(track.poses_at(t0 + ticks))
        gt_file = folder / f"Robot{i}_Groundtruth.dat.gz"
        truth.append(_truth(gt_file, t0, ticks) if gt_file.exists() else None)
        meas = load_table(folder / f"Robot{i}_Measurement.dat.gz", 4)
        rbs.append(_range_bearings(i, meas, track, t0, ticks, subject_of, opt, cal, counts))

    agents = [_agent(i, truth[i - 1], opt["start"], opt["odo_sigma"]) for i in range(1, 6)]
    run = RunLog(
        header=RunHeader(
            meta=RunMeta(
                dataset=f"mrclam:{arg}",
                description=f"UTIAS MRCLAM Dataset {number}: 5 robots, 15 landmarks, "
                f"{len(ticks)} ticks of {opt['dt']} s",
                dt_s=opt["dt"],
                landmarks_xy_m=landmarks,
                config={
                    "t0_unix_s": t0,
                    "options": opt,
                    "camera_model": asdict(_camera(opt, cal)),
                    "dropped": dict(counts),
                },
            ),
            agents=agents,
        )
    )
    twists = [tick_twists(poses, opt["dt"]) for poses in tracks]
    for k, stamp_s in enumerate(ticks):
        for i in range(N_ROBOTS):
            gt = truth[i]
            if gt is not None and gt[1][k]:
                xyt = gt[0][k]
                pose = Pose2D(x=xyt[0], y=xyt[1], theta=xyt[2])
                run.truth.append(GroundTruth(agent_id=robot_id(i + 1), stamp_s=stamp_s, pose=pose))
            odo = None
            if k > 0:
                v, w = twists[i][0][k - 1], twists[i][1][k - 1]
                odo = Odometry(v_mps=float(v), omega_radps=float(w), dt_s=opt["dt"])
            run.packets.append(
                MeasurementPacket(
                    agent_id=robot_id(i + 1),
                    seq=k,
                    stamp_s=float(stamp_s),
                    odometry=odo,
                    range_bearings=rbs[i].get(k, []),
                )
            )
    _log.info(
        "mrclam:%s: %d packets, %d truth, dropped %s",
        arg,
        len(run.packets),
        len(run.truth),
        dict(counts),
    )
    return run


def _truth(path: Any, t0: float, ticks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    gt = load_table(path, 4)
    return interpolate_poses(gt[:, 0] - t0, gt[:, 1:], ticks, max_gap_s=VICON_MAX_GAP_S)


def _agent(
    i: int, truth: tuple[np.ndarray, np.ndarray] | None, start: str, odo_sigma: float
) -> AgentSpec:
    known = start == "all" or (start == "first" and i == 1)
    pose = None
    if known and truth is not None and truth[1][0]:
        x, y, theta = truth[0][0]
        pose = Pose2D(x=float(x), y=float(y), theta=float(theta))
    elif known:
        _log.warning("robot%d has no ground truth at the first tick: its start is unknown", i)
    return AgentSpec(
        agent_id=robot_id(i),
        sensor=_NO_SCANS,
        odometry_noise=scale_noise(ODOMETRY_NOISE, odo_sigma),
        range_sigma_m=CAMERA.sigma_range_floor_m + CAMERA.sigma_range_frac * 3.0,
        start_pose=pose,
    )


def _range_bearings(
    robot: int,
    meas: np.ndarray,
    track: TwistTrack,
    t0: float,
    ticks: np.ndarray,
    subject_of: dict[int, int],
    opt: dict[str, Any],
    cal: MrclamCalibration,
    counts: Counter[str],
) -> dict[int, list[RangeBearing]]:
    """Measurements per tick index, moved to the tick's body frame; the nearest one per target."""
    t_rel = meas[:, 0] - t0
    dt = opt["dt"]
    k = np.rint(t_rel / dt).astype(int)
    inside = (k >= 0) & (k < len(ticks))
    counts["outside_slice"] += int(np.sum(~inside))
    meas, t_rel, k = meas[inside], t_rel[inside], k[inside]
    # body frame at the measurement -> body frame at the tick, from the observer's odometry
    T_tick_meas = se2.between(track.poses_at(t0 + ticks[k]), track.poses_at(t0 + t_rel))
    cam = _camera(opt, cal)
    b = meas[:, 3]
    r = cam.true_range(robot, meas[:, 2], b)
    p = se2.compose(T_tick_meas, np.column_stack([r * np.cos(b), r * np.sin(b), np.zeros_like(r)]))
    best: dict[tuple[int, int], tuple[float, float, float]] = {}  # (tick, subject) -> off, p
    for row, kk, px, py, t in zip(meas, k, p[:, 0], p[:, 1], t_rel, strict=True):
        subject = subject_of.get(int(row[1]))
        if subject is None:
            counts["unknown_barcode"] += 1
            continue
        is_robot = subject <= N_ROBOTS
        if (is_robot and not opt["robots"]) or (not is_robot and not opt["landmarks"]):
            counts["filtered_by_option"] += 1
            continue
        off_s = abs(t - ticks[kk])
        key = (int(kk), subject)
        if key in best:
            counts["same_tick_duplicate"] += 1
            if best[key][0] <= off_s:
                continue
        best[key] = (off_s, float(px), float(py))
    out: dict[int, list[RangeBearing]] = {}
    last_tick: dict[int, int] = {}
    for (kk, subject), (_, px, py) in sorted(best.items()):
        # consecutive sightings of one target share most of their error: AR(1) inflation
        prev = last_tick.get(subject)
        last_tick[subject] = kk
        gap_s = (kk - prev) * dt if prev is not None else np.inf
        range_m = float(np.hypot(px, py))
        is_robot = subject <= N_ROBOTS
        sigma_range = cam.sigma_range_floor_m + cam.sigma_range_frac * range_m
        rb = RangeBearing(
            to_agent=robot_id(subject) if is_robot else None,
            landmark_id=None if is_robot else landmark_id(subject),
            range_m=range_m,
            bearing_rad=float(np.arctan2(py, px)),
            sigma_range_m=sigma_range * ar1_inflation(gap_s, cam.tau_range_s),
            sigma_bearing_rad=cam.sigma_bearing_rad * ar1_inflation(gap_s, cam.tau_bearing_s),
        )
        out.setdefault(kk, []).append(rb)
    return out


def _camera(opt: dict[str, Any], cal: MrclamCalibration) -> CameraModel:
    return cal.camera if opt["camera"] else RAW_CAMERA


def ar1_inflation(gap_s: float, tau_s: float) -> float:
    """Sigma factor sqrt((1 + rho) / (1 - rho)), rho = exp(-gap / tau), of a measurement whose
    error is AR(1) with correlation time tau and follows the previous one of its series by gap.

    Weighting each of n such measurements as independent with the inflated sigma gives their
    mean the information the correlated series really carries (1 + (n - 1)(1 - rho)/(1 + rho)
    independent ones); tau <= 0 or no previous measurement (gap = inf): factor 1.
    """
    if tau_s <= 0 or not np.isfinite(gap_s):
        return 1.0
    rho = float(np.exp(-gap_s / tau_s))
    return float(np.sqrt((1.0 + rho) / (1.0 - rho)))
