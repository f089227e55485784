"""`gpc calibrate mrclam`: every calibration value `mrclam.load_mrclam` uses, without truth.

Written to `mrclam_calibration.json` beside the loader (`mrclam_calibration.CALIBRATION_FILE`),
which the loader reads at import. On Datasets 1 and 2 (no truth here), in order:

1. the camera (`camera=True`; two replays, minutes): step 1 replays `mrclam:D1,robots=0` with
   the session-2 conversion (`camera=0,odo_timing=0`) and fits the range scale, sigmas and
   correlation times of the sightings against that estimate (`mrclam_calibration.calibrate`);
   step 2 replays its first 600 s with the step-1 model and refits what is left (a fixed-point
   step). Both with `fusion.landmark_attach_s = 1.0` and without the odometry lag, as in session
   3, which produced the shipped camera constants this way. `camera=False` keeps the file's.
2. the odometry lag: `fit_odometry_timing` over the in-place turns of every robot of every set;
3. the odometry sigma factor: `mrclam_innovations.fit_odometry_factor`, the robot-to-robot
   sightings predicted by each robot's own odometry + landmark filter, with the camera and lag
   of steps 1-2.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

from gpc_server.config import GPCConfig
from gpc_server.datasets.common import data_path
from gpc_server.datasets.mrclam_calibration import (
    CameraModel,
    MrclamCalibration,
    calibrate,
    fit_odometry_timing,
    landmark_sightings,
    read_calibration,
    turn_pairs,
)
from gpc_server.datasets.mrclam_innovations import cross_check, fit_odometry_factor


def _camera_step(
    cfg: GPCConfig, dataset: str, options: str, cal: MrclamCalibration, model: CameraModel
) -> CameraModel:
    from gpc_server.datasets.mrclam import load_mrclam
    from gpc_server.replay import replay

    fast = cfg.model_copy(
        update={"fusion": cfg.fusion.model_copy(update={"landmark_attach_s": 1.0})}
    )
    run = load_mrclam(f"{dataset},robots=0,odo_timing=0{options}", fast, calibration=cal)
    res = replay(run, "odom-range", fast)
    folder = data_path(cfg, "mrclam", f"MRCLAM_Dataset{dataset}")
    t0 = float(run.header.meta.config["t0_unix_s"])
    return calibrate(landmark_sightings(folder, res.result.estimates, t0, model), model)


def calibrate_mrclam(
    cfg: GPCConfig,
    datasets: tuple[str, ...] = ("1", "2"),
    *,
    camera: bool = True,
    start: MrclamCalibration | None = None,
    log: Callable[[str], None] = print,
) -> MrclamCalibration:
    """The calibration of steps 1-3 (module docstring) on `datasets`; `start` (default: the
    shipped file) gives the camera when `camera` is False."""
    from gpc_server.datasets.mrclam import ODOMETRY_NOISE, RAW_CAMERA, load_mrclam

    cal = start if start is not None else read_calibration()
    details: dict[str, object] = {"datasets": list(datasets)}
    if camera:
        first = datasets[0]
        step1 = _camera_step(cfg, first, ",camera=0", cal, RAW_CAMERA)
        log(f"camera step 1 (mrclam:{first}, session-2 conversion): {step1}")
        step2 = _camera_step(cfg, first, ",duration=600", replace(cal, camera=step1), step1)
        log(f"camera step 2 (mrclam:{first}, first 600 s, step-1 model): {step2}")
        cal = replace(cal, camera=step2)
        details["camera_steps"] = [repr(step1), repr(step2)]
    folders = [data_path(cfg, "mrclam", f"MRCLAM_Dataset{d}") for d in datasets]
    timing = fit_odometry_timing([turn_pairs(f, i) for f in folders for i in range(1, 6)])
    log(f"odometry lag: {timing}")
    cal = replace(cal, odometry_lag_s=round(timing.lag_s, 2))
    details["odometry_timing"] = timing.__dict__
    checks = []
    for d in datasets:
        run = load_mrclam(f"{d},odo_sigma=1", cfg, calibration=cal)
        checks.append(cross_check(d, run, cal.camera))
    fit = fit_odometry_factor(checks, ODOMETRY_NOISE)
    log(f"odometry sigma factor: {fit}")
    details["odometry_factor"] = fit.to_json()
    command = "gpc calibrate mrclam --datasets " + ",".join(datasets)
    if not camera:
        command += " --keep-camera"
    return replace(
        cal,
        odometry_sigma_factor=round(fit.factor, 3),
        command=command,
        details=details,
    )
