"""`carmen:NAME[,split=N,source=auto|text|bag]`: a CARMEN-style 2D laser log (the Freiburg SLAM
benchmark layout, e.g. the Intel lab) as a run log, and its Kummerle relations.

Files under `cfg.data_dir / NAME` (`GPC_DATA_DIR`, default `../shared/data`; see
`intel/SOURCE.md` for the formats):
- `NAME.scans_odom.txt.gz`: text dump, `ODOM t x y theta` and `SCAN t angle_min angle_increment
  range_min range_max n r_1 .. r_n` (read first when present, `source=auto`);
- `NAME.sort.bag`: the same log as a ROS 1 bag (`/scan`, `/odom`), read with `rosbags`;
- `NAME.relations`: `t1 t2 x y z roll pitch yaw`, the true pose of the robot at t2 in its frame at
  t1. A relation is matched to the scans whose stamps are nearest to t1 and t2, within 1 ms.

The run: one packet per scan (beams at or beyond range_max are "no return", 0.0), with the
body-frame odometry increment since the previous scan (odometry poses interpolated at the scan
stamps); stamps in seconds since the first scan. No ground truth: the relations are the truth.
`split=N` cuts the log into N consecutive pieces, agents `r0 .. r{N-1}`, each starting at stamp 0
in its own unknown frame (no start pose): one robot's log as a fleet that must be merged (issue 7).
With one agent the start pose is the odometry pose of the first scan.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import median_abs_deviation

from api.errors import DatasetError, MissingDependencyError
from api.schemas import (
    AgentSpec,
    Lidar2DParams,
    MeasurementPacket,
    Odometry,
    OdometryNoise,
    Pose2D,
    Scan,
)
from gpc_server import se2
from gpc_server.config import GPCConfig
from gpc_server.datasets.common import STAMP_DECIMALS, interpolate_poses, open_text, parse_options
from gpc_server.runlog import RunHeader, RunLog, RunMeta

log = logging.getLogger(__name__)
MATCH_TOLERANCE_S = 1e-3
OPTIONS: dict[str, Any] = {"split": 1, "source": "auto"}
# Wheel odometry noise of the Intel log (delta form of `odometry_increment`: per scan packet,
# sigma_xy = v_frac * |step| + 0.1 * v_floor_mps, sigma_theta = omega_frac * |turn| + 0.1 *
# omega_floor_radps), measured by `measure_odometry_noise` on its 1754 short relations (<= 40
# scans apart): per packet 4.6 mm / 6.0 mrad driving straight (5.8 cm and 6 mrad a packet), 3.3
# mm / 12.3 mrad turning in place (91 mrad a packet). The default OdometryNoise (5 % + 1 mm, 5 % +
# 2 mrad a packet) is 3-5x tighter: with it the Hessian of the plain odometry chain (1766
# keyframes) has condition 2.9e11 and GTSAM's Cholesky (iSAM2) fails on it
# (IndeterminateLinearSystem), ICP loops or not.
INTEL_ODOMETRY_NOISE = OdometryNoise(
    v_frac=0.02, omega_frac=0.07, v_floor_mps=0.033, omega_floor_radps=0.055
)
SHORT_RELATION_SCANS = 40


@dataclass(frozen=True)
class CarmenLog:
    """A laser log: scans with their odometry poses (absolute stamps)."""

    name: str
    sensor: Lidar2DParams
    scan_stamps_s: np.ndarray  # (S,)
    ranges_m: np.ndarray  # (S, K), 0.0 = no return
    odom_xyt: np.ndarray  # (S, 3) odometry pose at each scan


@dataclass(frozen=True)
class Relations:
    """Relations matched to scans: T_a_b is the pose of scan b's robot in scan a's frame."""

    index_a: np.ndarray  # (R,) scan indices
    index_b: np.ndarray  # (R,)
    T_a_b: np.ndarray  # (R, 3)
    unmatched: int


def _log_from_arrays(
    name: str,
    head: tuple[float, float, float, float],
    stamps: np.ndarray,
    ranges: np.ndarray,
    odom: np.ndarray,
) -> CarmenLog:
    angle_min, increment, range_min, range_max = head
    sensor = Lidar2DParams(
        num_beams=ranges.shape[1],
        angle_min_rad=angle_min,
        angle_increment_rad=increment,
        range_min_m=range_min,
        range_max_m=range_max,
    )
    order = np.argsort(stamps, kind="stable")
    stamps, ranges = stamps[order], ranges[order]
    keep = (stamps >= odom[0, 0]) & (stamps <= odom[-1, 0])
    keep[1:] &= np.diff(stamps) > 0
    stamps, ranges = stamps[keep], ranges[keep]
    ok = np.isfinite(ranges) & (ranges >= range_min) & (ranges < range_max)
    poses, _ = interpolate_poses(odom[:, 0], odom[:, 1:], stamps, max_gap_s=np.inf)
    return CarmenLog(name, sensor, stamps, np.where(ok, ranges, 0.0).astype(np.float32), poses)


def read_text_dump(path: Path, name: str = "carmen") -> CarmenLog:
    """`NAME.scans_odom.txt(.gz)` -> CarmenLog."""
    stamps, rows, odom = [], [], []
    head: tuple[float, float, float, float] | None = None
    with open_text(path) as f:
        for line in f:
            if line.startswith("SCAN"):
                parts = line.split()
                n = int(parts[6])
                head = head or (float(parts[2]), float(parts[3]), float(parts[4]), float(parts[5]))
                stamps.append(float(parts[1]))
                rows.append(np.array(parts[7 : 7 + n], dtype=np.float64))
            elif line.startswith("ODOM"):
                odom.append([float(v) for v in line.split()[1:5]])
    if head is None or len(odom) < 2:
        raise DatasetError(f"{path}: needs SCAN and ODOM lines (see intel/SOURCE.md)")
    odom_arr = np.array(sorted(odom))
    return _log_from_arrays(name, head, np.array(stamps), np.stack(rows), odom_arr)


def read_bag_log(path: Path, name: str = "carmen") -> CarmenLog:
    """`NAME.sort.bag` (/scan LaserScan, /odom Odometry) -> CarmenLog, through `rosbags`."""
    try:
        from rosbags.highlevel import AnyReader
    except ImportError as exc:  # pragma: no cover - a dependency of gpc
        raise MissingDependencyError("reading bags needs rosbags: pip install rosbags") from exc
    stamps, rows, odom = [], [], []
    head: tuple[float, float, float, float] | None = None
    with AnyReader([path]) as reader:
        wanted = [c for c in reader.connections if c.topic in {"/scan", "/odom"}]
        for conn, _, raw in reader.messages(connections=wanted):
            msg: Any = reader.deserialize(raw, conn.msgtype)
            t = float(msg.header.stamp.sec) + 1e-9 * float(msg.header.stamp.nanosec)
            if conn.topic == "/scan":
                head = head or (
                    float(msg.angle_min),
                    float(msg.angle_increment),
                    float(msg.range_min),
                    float(msg.range_max),
                )
                stamps.append(t)
                rows.append(np.asarray(msg.ranges, dtype=np.float64))
            else:
                q = msg.pose.pose.orientation
                yaw = float(np.arctan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y**2 + q.z**2)))
                odom.append([t, msg.pose.pose.position.x, msg.pose.pose.position.y, yaw])
    if head is None or len(odom) < 2:
        raise DatasetError(f"{path}: needs /scan and /odom messages")
    return _log_from_arrays(name, head, np.array(stamps), np.stack(rows), np.array(sorted(odom)))


def read_relations(path: Path) -> np.ndarray:
    """`NAME.relations` -> (R, 5) rows t1, t2, x, y, yaw."""
    with open_text(path) as f:
        table = np.loadtxt(f, comments="#", ndmin=2)
    if table.shape[1] != 8:
        raise DatasetError(f"{path}: a relation line is 't1 t2 x y z roll pitch yaw'")
    return table[:, [0, 1, 2, 3, 7]]


def match_relations(
    log_: CarmenLog, relations: np.ndarray, tolerance_s: float = MATCH_TOLERANCE_S
) -> Relations:
    """Relations whose two stamps both have a scan within `tolerance_s`."""
    stamps = log_.scan_stamps_s

    def nearest(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        j = np.clip(np.searchsorted(stamps, t), 1, len(stamps) - 1)
        j = np.where(np.abs(stamps[j - 1] - t) <= np.abs(stamps[j] - t), j - 1, j)
        return j, np.abs(stamps[j] - t) <= tolerance_s

    ia, oka = nearest(relations[:, 0])
    ib, okb = nearest(relations[:, 1])
    ok = oka & okb
    return Relations(ia[ok], ib[ok], relations[ok, 2:5].copy(), int((~ok).sum()))


@dataclass(frozen=True)
class OdometryNoiseFit:
    """Per-packet odometry error in two regimes, and the OdometryNoise that reproduces them."""

    straight_sigma_xy_m: float
    straight_sigma_theta_rad: float
    straight_step_m: float
    straight_turn_rad: float
    turning_sigma_xy_m: float
    turning_sigma_theta_rad: float
    turning_turn_rad: float
    relations: int
    noise: OdometryNoise


def short_relation_errors(
    odom_xyt: np.ndarray, relations: Relations, max_gap_scans: int = SHORT_RELATION_SCANS
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(e (R, 3), packets (R,), short (R,)): e = T_rel^-1 T_odo(a, b) of every relation against
    the poses `odom_xyt` at its scans, the packets b - a between them, and which relations are
    short (1 to `max_gap_scans` packets)."""
    ia, ib = relations.index_a, relations.index_b
    n = ib - ia
    e = se2.between(relations.T_a_b, se2.between(odom_xyt[ia], odom_xyt[ib]))
    return e, n, (n > 0) & (n <= max_gap_scans)


def per_packet_sigmas(errors_xyt: np.ndarray, packets: np.ndarray) -> tuple[float, float]:
    """(sigma_xy_m, sigma_theta_rad) per packet of relation errors (R, 3), each over `packets`
    packets: the robust std (the MAD scaled to a normal's std,
    `scipy.stats.median_abs_deviation`) over sqrt(median packets per relation)."""
    mad = median_abs_deviation(errors_xyt, axis=0, scale="normal")
    root_n = float(np.sqrt(np.median(packets)))
    return float(np.sqrt((mad[0] ** 2 + mad[1] ** 2) / 2.0)) / root_n, float(mad[2]) / root_n


def measure_odometry_noise(
    log_: CarmenLog, relations: Relations, max_gap_scans: int = SHORT_RELATION_SCANS
) -> OdometryNoiseFit:
    """Fit the delta-form OdometryNoise to the odometry error on the short relations.

    e = T_rel^-1 T_odo(a, b) over relations at most `max_gap_scans` apart; per packet sigmas
    (`per_packet_sigmas`) in two regimes: driving straight (< 0.02 rad and > 3 cm
    a packet) and turning in place (< 1.5 mm and > 0.03 rad a packet). The straight regime
    gives the floors, turning in place omega_frac; v_frac is what is left of the translation
    error's growth with the step (at least 1 %).
    """
    odo = log_.odom_xyt
    steps = se2.between(odo[:-1], odo[1:])
    path = np.r_[0.0, np.cumsum(np.hypot(steps[:, 0], steps[:, 1]))]
    turn = np.r_[0.0, np.cumsum(np.abs(steps[:, 2]))]
    ia, ib = relations.index_a, relations.index_b
    e, n, short = short_relation_errors(odo, relations, max_gap_scans)
    step_m = (path[ib] - path[ia]) / np.maximum(n, 1)
    turn_rad = (turn[ib] - turn[ia]) / np.maximum(n, 1)

    def regime(m: np.ndarray) -> tuple[float, float]:
        if m.sum() < 10:
            raise DatasetError(f"{log_.name}: too few short relations to measure odometry noise")
        return per_packet_sigmas(e[m], n[m])

    straight = short & (turn_rad < 0.02) & (step_m > 0.03)
    turning = short & (step_m < 0.0015) & (turn_rad > 0.03)
    s_xy, s_th = regime(straight)
    t_xy, t_th = regime(turning)
    d_s, th_s, th_t = (
        float(np.median(x)) for x in (step_m[straight], turn_rad[straight], turn_rad[turning])
    )
    omega_frac = max((t_th - s_th) / max(th_t - th_s, 1e-6), 0.0)
    floor_th = max(s_th - omega_frac * th_s, 1e-4)
    v_frac = max((s_xy - t_xy) / max(d_s, 1e-6), 0.01)
    floor_xy = max(min(s_xy, t_xy), 1e-4)
    noise = OdometryNoise(
        v_frac=round(v_frac, 2),
        omega_frac=round(omega_frac, 2),
        v_floor_mps=round(10.0 * floor_xy, 3),
        omega_floor_radps=round(10.0 * floor_th, 3),
    )
    return OdometryNoiseFit(s_xy, s_th, d_s, th_s, t_xy, t_th, th_t, int(short.sum()), noise)


def log_dir(name: str, cfg: GPCConfig) -> Path:
    folder = Path(cfg.data_dir) / name
    if folder.is_dir():
        return folder
    if Path(cfg.data_dir).is_dir():
        logs = sorted(
            f"carmen:{d.name}"
            for d in Path(cfg.data_dir).iterdir()
            if (d / f"{d.name}.scans_odom.txt.gz").exists() or (d / f"{d.name}.sort.bag").exists()
        )
        raise DatasetError(
            f"no CARMEN log {name!r} in {cfg.data_dir} (a folder {name}/ holding "
            f"{name}.scans_odom.txt.gz or {name}.sort.bag); there: {', '.join(logs) or 'none'}."
            " If the logs are elsewhere, set GPC_DATA_DIR to their folder"
        )
    raise DatasetError(
        f"{folder} not found: set GPC_DATA_DIR (now {cfg.data_dir}) to the folder that holds "
        f"{name}/ (e.g. carmen:intel)"
    )


def load_carmen_log(name: str, cfg: GPCConfig, source: str = "auto") -> CarmenLog:
    folder = log_dir(name, cfg)
    text, bag = folder / f"{name}.scans_odom.txt.gz", folder / f"{name}.sort.bag"
    if source in ("auto", "text") and text.is_file():
        return read_text_dump(text, name)
    if source in ("auto", "bag") and bag.is_file():
        return read_bag_log(bag, name)
    raise DatasetError(f"{folder} holds neither {text.name} nor {bag.name} (source={source})")


def load_carmen_relations(name: str, cfg: GPCConfig, log_: CarmenLog) -> Relations:
    path = log_dir(name, cfg) / f"{name}.relations"
    if not path.is_file():
        raise DatasetError(f"{path} not found: the benchmark needs the relations of {name}")
    return match_relations(log_, read_relations(path))


def _split(log_: CarmenLog, split: int) -> tuple[list[str], list[np.ndarray], dict[str, float]]:
    """Agent ids, the scan indices of each, and each agent's first stamp (its time origin)."""
    if not 1 <= split <= len(log_.scan_stamps_s):
        raise DatasetError(f"split={split} must be between 1 and the number of scans")
    pieces = np.array_split(np.arange(len(log_.scan_stamps_s)), split)
    ids = ["robot"] if split == 1 else [f"r{i}" for i in range(split)]
    t0 = {a: float(log_.scan_stamps_s[p[0]]) for a, p in zip(ids, pieces, strict=True)}
    return ids, pieces, t0


def _stamp(log_: CarmenLog, k: int, t0_s: float) -> float:
    return round(float(log_.scan_stamps_s[k]) - t0_s, STAMP_DECIMALS)


def scan_keys(log_: CarmenLog, split: int = 1) -> list[tuple[str, float]]:
    """(agent id, packet stamp) of every scan of the log, as `to_run_log` assigns them."""
    ids, pieces, t0 = _split(log_, split)
    keys: list[tuple[str, float]] = [("", 0.0)] * len(log_.scan_stamps_s)
    for agent, piece in zip(ids, pieces, strict=True):
        for k in piece:
            keys[int(k)] = (agent, _stamp(log_, int(k), t0[agent]))
    return keys


def to_run_log(
    log_: CarmenLog, *, split: int = 1, odometry_noise: OdometryNoise = INTEL_ODOMETRY_NOISE
) -> RunLog:
    """CarmenLog -> RunLog with `split` agents (see the module docstring); every agent gets
    `odometry_noise` (measured on Intel, `INTEL_ODOMETRY_NOISE`)."""
    ids, pieces, t0 = _split(log_, split)
    first = log_.odom_xyt[0]
    agents = [
        AgentSpec(
            agent_id=a,
            sensor=log_.sensor,
            odometry_noise=odometry_noise,
            start_pose=Pose2D(x=first[0], y=first[1], theta=first[2]) if split == 1 else None,
        )
        for a in ids
    ]
    run = RunLog(
        header=RunHeader(
            meta=RunMeta(
                dataset=f"carmen:{log_.name}",
                description=f"CARMEN laser log {log_.name}: {len(log_.scan_stamps_s)} scans, "
                f"{split} agent(s)",
                config={"t0_s": t0, "split": split},
            ),
            agents=agents,
        )
    )
    for agent, piece in zip(ids, pieces, strict=True):
        deltas = se2.between(log_.odom_xyt[piece[:-1]], log_.odom_xyt[piece[1:]])
        for seq, k in enumerate(piece):
            odo = None
            if seq > 0:
                d = deltas[seq - 1]
                odo = Odometry(dx_m=float(d[0]), dy_m=float(d[1]), dtheta_rad=float(d[2]))
            run.packets.append(
                MeasurementPacket(
                    agent_id=agent,
                    seq=seq,
                    stamp_s=_stamp(log_, int(k), t0[agent]),
                    odometry=odo,
                    scan=Scan(kind="lidar2d", ranges_m=log_.ranges_m[k]),
                )
            )
    run.packets.sort(key=lambda p: (p.stamp_s, p.agent_id))
    return run


def load_carmen(arg: str, cfg: GPCConfig) -> RunLog:
    """The registry loader: `carmen:NAME[,split=N,source=auto|text|bag]`."""
    name, options = parse_options(arg, OPTIONS, dataset="carmen")
    if not name:
        raise DatasetError("name the log: carmen:NAME, e.g. carmen:intel")
    run = to_run_log(load_carmen_log(name, cfg, options["source"]), split=int(options["split"]))
    log.info("carmen:%s: %d packets", name, len(run.packets))
    return run
