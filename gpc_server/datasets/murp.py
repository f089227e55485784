"""MURP multi-agent UWB ranging (Fishberg, Quiter, How, RA-L 2024) as a run log: `murp[:TRIAL,...]`.

Three agents (`agent1` = acl-beta, flying at about 1.75 m; `agent2` = acl-alpha, `agent3` =
acl-delta, about 0.5 m up) with motion-capture truth, one row per second (the 1 s moving-average
files of `<data_dir>/murp_uwb/parsed/TRIAL/`, see its `SOURCE.md`). TRIAL defaults to 16, the
first with all three moving (01-15 are calibration motions, 21-22 patrols).

- Truth: the motion-capture (x, y, yaw) of each agent (`A_*` columns of the files it is the
  base of), yaw in degrees in the files.
- Ranges: `r`, the mean over the 36 antenna pairs, once per pair and second (the mean of the two
  directions, which are logged separately and agree to a few mm), made horizontal with the known
  heights of both agents: sqrt(r^2 - dz^2) (dz from motion capture, standing in for an
  altimeter). sigma 0.133 m: the std of `r_err` over all rows of the data set (SOURCE.md).
- Odometry: the data set has none. It is **synthesised** from the motion capture: the true
  body-frame increment of each second with seeded Gaussian noise of `ODOMETRY_NOISE` (delta form
  of `odometry_increment`: 5 % of the increment plus 1 cm and 0.01 rad), option `seed=0`. The
  odometry-only numbers on MURP therefore measure this synthetic odometry, not a robot's.

Options: `seed=0`, `start=all|first|none`.
"""

from __future__ import annotations

import logging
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
    RangeMeasurement,
)
from gpc_server import se2
from gpc_server.config import GPCConfig
from gpc_server.datasets.common import data_path, parse_options
from gpc_server.odometry import odometry_increment
from gpc_server.runlog import RunHeader, RunLog, RunMeta

_log = logging.getLogger(__name__)

AGENTS = (1, 2, 3)
DEFAULTS: dict[str, Any] = {"seed": 0, "start": "all"}
RANGE_SIGMA_M = 0.133  # std of r_err over all rows (murp_uwb/SOURCE.md)
ODOMETRY_NOISE = OdometryNoise(v_frac=0.05, omega_frac=0.05, v_floor_mps=0.1, omega_floor_radps=0.1)
_NO_SCANS = Lidar2DParams()  # no scans in MURP; AgentSpec needs a sensor


def agent_id(n: int) -> str:
    return f"agent{n}"


def _read_pair(folder: Any, trial: str, base: int, target: int) -> np.ndarray:
    """(rows, 9) t, A_x, A_y, A_z, A_yaw_deg, B_z, r of one base->target file (CSV, gzipped)."""
    import csv
    import gzip

    path = folder / f"{trial}_base-{base}_targ-{target}_win-1_step-1.csv.gz"
    if not path.exists():
        raise DatasetError(f"{path} not found: is the MURP data complete?")
    with gzip.open(path, "rt", newline="") as f:
        rows = list(csv.DictReader(f))
    cols = ("t", "A_x", "A_y", "A_z", "A_yaw", "B_z", "r")
    return np.array([[float(row[c]) for c in cols] for row in rows])


def load_murp(arg: str, cfg: GPCConfig) -> RunLog:
    """The run log of one MURP trial (see the module docstring)."""
    trial, opt = parse_options(arg, DEFAULTS, dataset="murp")
    trial = f"{int(trial):02d}" if trial else "16"
    if opt["start"] not in {"all", "first", "none"}:
        raise DatasetError(f"murp option start={opt['start']!r}: use all, first or none")
    folder = data_path(cfg, "murp_uwb", "parsed", trial)
    pairs = {(a, b): _read_pair(folder, trial, a, b) for a in AGENTS for b in AGENTS if a != b}
    n = min(len(t) for t in pairs.values())
    stamps = pairs[(1, 2)][:n, 0]
    if any(not np.allclose(t[:n, 0], stamps) for t in pairs.values()):
        raise DatasetError(f"murp trial {trial}: the pair files are not on one clock")
    truth = {}
    for a in AGENTS:
        rows = pairs[(a, 2 if a != 2 else 1)][:n]
        truth[a] = np.column_stack([rows[:, 1], rows[:, 2], se2.wrap_angle(np.deg2rad(rows[:, 4]))])
    rng = np.random.default_rng(opt["seed"])
    agents = [_agent(a, truth[a][0], opt["start"]) for a in AGENTS]
    run = RunLog(
        header=RunHeader(
            meta=RunMeta(
                dataset=f"murp:{arg}" if arg else "murp",
                description=f"MURP trial {trial}: 3 agents, {n} s of 1 s UWB ranges, synthetic "
                "odometry from motion capture",
                seed=opt["seed"],
                dt_s=1.0,
                config={"trial": trial, "options": opt, "range_sigma_m": RANGE_SIGMA_M},
            ),
            agents=agents,
        )
    )
    for k in range(n):
        stamp_s = round(float(stamps[k] - stamps[0]), 6)
        for a in AGENTS:
            x, y, theta = truth[a][k]
            run.truth.append(
                GroundTruth(
                    agent_id=agent_id(a), stamp_s=stamp_s, pose=Pose2D(x=x, y=y, theta=theta)
                )
            )
            odo = None if k == 0 else _noisy_odometry(truth[a][k - 1], truth[a][k], rng)
            ranges = [
                RangeMeasurement(
                    to_agent=agent_id(b), range_m=_horizontal(pairs, a, b, k), sigma_m=RANGE_SIGMA_M
                )
                for b in AGENTS
                if b > a
            ]
            run.packets.append(
                MeasurementPacket(
                    agent_id=agent_id(a), seq=k, stamp_s=stamp_s, odometry=odo, ranges=ranges
                )
            )
    _log.info("murp trial %s: %d packets", trial, len(run.packets))
    return run


def _horizontal(pairs: dict[tuple[int, int], np.ndarray], a: int, b: int, k: int) -> float:
    r = 0.5 * (pairs[(a, b)][k, 6] + pairs[(b, a)][k, 6])
    dz = pairs[(a, b)][k, 3] - pairs[(a, b)][k, 5]
    return float(np.sqrt(max(r * r - dz * dz, 0.0)))


def _noisy_odometry(prev_xyt: np.ndarray, xyt: np.ndarray, rng: np.random.Generator) -> Odometry:
    """The true increment perturbed by a draw of the covariance `odometry_increment` assigns."""
    true = se2.between(prev_xyt, xyt)
    _, cov = odometry_increment(
        Odometry(dx_m=true[0], dy_m=true[1], dtheta_rad=true[2]), ODOMETRY_NOISE
    )
    noisy = se2.compose(true, se2.exp(rng.multivariate_normal(np.zeros(3), cov)))
    return Odometry(dx_m=float(noisy[0]), dy_m=float(noisy[1]), dtheta_rad=float(noisy[2]))


def _agent(a: int, start_xyt: np.ndarray, start: str) -> AgentSpec:
    known = start == "all" or (start == "first" and a == 1)
    pose = Pose2D(x=start_xyt[0], y=start_xyt[1], theta=start_xyt[2]) if known else None
    return AgentSpec(
        agent_id=agent_id(a),
        sensor=_NO_SCANS,
        odometry_noise=ODOMETRY_NOISE,
        range_sigma_m=RANGE_SIGMA_M,
        start_pose=pose,
    )
