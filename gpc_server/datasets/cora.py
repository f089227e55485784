"""CORA's real range-aided SLAM graphs (pyfg text) as run logs: `cora:NAME[,key=value...]`.

NAME is `tiers` (4 robots, inter-robot UWB and one anchor), `plaza1`, `plaza2` (one robot, four
ranging beacons) or `single_drone` (a drone with UWB to one anchor), files
`<data_dir>/cora_range_slam/NAME.pyfg.gz` (see its `SOURCE.md`). A pyfg file holds:

- `VERTEX_SE2 t name x y theta`: the ground truth of pose `name` = robot letter + index;
  `VERTEX_SE3:QUAT` (the drone) is projected to (x, y, yaw);
- `EDGE_SE2 t a b dx dy dtheta` + covariance: odometry between consecutive poses, sent as the
  body-frame delta of the packet at pose b (SE(3) edges: dx, dy and the yaw of the rotation);
- `EDGE_RANGE t a b range variance`: to another robot -> `RangeMeasurement`, to a landmark
  `L<n>` -> `LandmarkRange` with `RunMeta.landmarks_xy_m`. The last number is a variance: its
  square root matches the residual std against the truth (TIERS 0.042 m vs 0.045 m robust std;
  Plaza 0.50 m vs 0.49 m), so `sigma_m = sqrt(variance)`.

Pose index k is the fleet clock: robots of one file share their indices (TIERS: A100 .. A2541,
B100 .. ), and a packet's stamp is the median over robots of the vertex stamps of index k, in
seconds since the first. Ranges of a 3D file are made horizontal with the known heights
(`sqrt(r^2 - dz^2)`, dz from the file's vertices: a stand-in for an altimeter).

Odometry noise (`OdometryNoise`, delta form: sigma = frac * |increment| + 0.1 * floor) is set
from the file's own EDGE covariance (its median), the noise CORA solves with. Options:
`start=all|first|none` (which robots register their true start pose), `begin=0` and
`count=0` (a slice of pose indices; 0: to the end).
"""

from __future__ import annotations

import logging
import math
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from api.errors import DatasetError
from api.schemas import (
    AgentSpec,
    GroundTruth,
    LandmarkRange,
    Lidar2DParams,
    MeasurementPacket,
    Odometry,
    OdometryNoise,
    Pose2D,
    RangeMeasurement,
)
from gpc_server.config import GPCConfig
from gpc_server.datasets.common import STAMP_DECIMALS, data_path, open_text, parse_options
from gpc_server.runlog import RunHeader, RunLog, RunMeta
from gpc_server.trajectory import quat_xyzw_to_yaw

_log = logging.getLogger(__name__)

NAMES = {"tiers": "tiers", "plaza1": "plaza1", "plaza2": "plaza2", "single_drone": "single_drone"}
DEFAULTS: dict[str, Any] = {"start": "all", "begin": 0, "count": 0}
# No scans in these graphs; AgentSpec needs a sensor.
_NO_SCANS = Lidar2DParams()


@dataclass
class PyfgGraph:
    """The parts of a pyfg file a run log needs, keyed by robot letter and pose index."""

    is_3d: bool = False
    truth: dict[str, dict[int, tuple[float, np.ndarray, float]]] = field(
        default_factory=lambda: defaultdict(dict)
    )  # robot -> index -> (stamp_s, xyt, z_m)
    odometry: dict[str, dict[int, tuple[np.ndarray, np.ndarray]]] = field(
        default_factory=lambda: defaultdict(dict)
    )  # robot -> index of the later pose -> (delta_xyt, sigmas_xyt)
    ranges: list[tuple[str, int, str, int | None, float, float]] = field(default_factory=list)
    landmarks_xy_m: dict[str, tuple[float, float]] = field(default_factory=dict)
    landmarks_z_m: dict[str, float] = field(default_factory=dict)


def _split_name(name: str) -> tuple[str, int]:
    return name[0], int(name[1:])


def parse_pyfg(lines: Any) -> PyfgGraph:
    """Read the pyfg lines CORA writes (see the module docstring); other records are skipped."""
    g = PyfgGraph()
    for line in lines:
        p = line.split()
        if not p:
            continue
        tag = p[0]
        if tag == "VERTEX_SE2":
            robot, k = _split_name(p[2])
            g.truth[robot][k] = (float(p[1]), np.array(p[3:6], dtype=float), 0.0)
        elif tag == "VERTEX_SE3:QUAT":
            g.is_3d = True
            robot, k = _split_name(p[2])
            x, y, z, *quat = (float(v) for v in p[3:10])
            yaw = float(quat_xyzw_to_yaw(np.array(quat)))
            g.truth[robot][k] = (float(p[1]), np.array([x, y, yaw]), z)
        elif tag in {"VERTEX_XY", "VERTEX_XYZ"}:
            g.landmarks_xy_m[p[1]] = (float(p[2]), float(p[3]))
            g.landmarks_z_m[p[1]] = float(p[4]) if tag == "VERTEX_XYZ" else 0.0
        elif tag == "EDGE_SE2":
            (ra, ka), (rb, kb) = _split_name(p[2]), _split_name(p[3])
            cov = np.array(p[7:13], dtype=float)  # upper triangle xx xy xt yy yt tt
            sigmas = np.sqrt(cov[[0, 3, 5]])
            _add_odometry(g, ra, ka, rb, kb, np.array(p[4:7], dtype=float), sigmas)
        elif tag == "EDGE_SE3:QUAT":
            (ra, ka), (rb, kb) = _split_name(p[2]), _split_name(p[3])
            dx, dy, _dz, *quat = (float(v) for v in p[4:11])
            cov = np.array(p[11:32], dtype=float)  # upper triangle, x y z then rotation
            sigmas = np.sqrt(cov[[0, 6, 20]])  # xx, yy, yaw-yaw
            delta = np.array([dx, dy, float(quat_xyzw_to_yaw(np.array(quat)))])
            _add_odometry(g, ra, ka, rb, kb, delta, sigmas)
        elif tag == "EDGE_RANGE":
            ra, ka = _split_name(p[2])
            target = p[3]
            k_target = None if target.startswith("L") else _split_name(target)[1]
            tb = target if k_target is None else target[0]
            g.ranges.append((ra, ka, tb, k_target, float(p[4]), math.sqrt(float(p[5]))))
    return g


def _add_odometry(
    g: PyfgGraph, ra: str, ka: int, rb: str, kb: int, delta: np.ndarray, sigmas: np.ndarray
) -> None:
    if ra != rb or kb != ka + 1:
        raise DatasetError(
            f"pyfg odometry edge {ra}{ka}->{rb}{kb} is not between consecutive poses"
        )
    g.odometry[ra][kb] = (delta, sigmas)


def load_cora(arg: str, cfg: GPCConfig) -> RunLog:
    """The run log of one CORA range-SLAM graph (see the module docstring)."""
    name, opt = parse_options(arg, DEFAULTS, dataset="cora")
    key = name.lower().replace(" ", "_")
    if key not in NAMES:
        raise DatasetError(f"cora:{name}: unknown graph; choose one of {', '.join(NAMES)}")
    if opt["start"] not in {"all", "first", "none"}:
        raise DatasetError(f"cora option start={opt['start']!r}: use all, first or none")
    path = data_path(cfg, "cora_range_slam", f"{NAMES[key]}.pyfg.gz")
    with open_text(path) as f:
        g = parse_pyfg(f)
    return pyfg_to_run(g, dataset=f"cora:{arg}", description=f"CORA {key}", opt=opt)


def pyfg_to_run(g: PyfgGraph, *, dataset: str, description: str, opt: dict[str, Any]) -> RunLog:
    """Packets on the pose-index clock: odometry, ranges at their first end's index, truth."""
    robots = sorted(g.truth)
    first = max(min(g.truth[r]) for r in robots) + opt["begin"]
    last = min(max(g.truth[r]) for r in robots)
    if opt["count"] > 0:
        last = min(last, first + opt["count"] - 1)
    if last < first:
        raise DatasetError(f"{dataset}: the slice holds no pose index")
    indices = range(first, last + 1)
    t0 = float(np.median([g.truth[r][first][0] for r in robots]))
    stamps = {
        k: round(float(np.median([g.truth[r][k][0] for r in robots])) - t0, STAMP_DECIMALS)
        for k in indices
    }
    if any(stamps[k] <= stamps[k - 1] for k in indices[1:]):
        raise DatasetError(f"{dataset}: pose stamps are not increasing with the index")
    by_packet: dict[tuple[str, int], tuple[list[RangeMeasurement], list[LandmarkRange]]] = (
        defaultdict(lambda: ([], []))
    )
    dropped = 0
    for ra, ka, tb, kb, range_m, sigma_m in g.ranges:
        if ka not in stamps or (kb is not None and kb not in stamps):
            dropped += 1
            continue
        if kb is None:
            lm = LandmarkRange(
                landmark_id=tb, range_m=_flat(g, ra, ka, tb, None, range_m), sigma_m=sigma_m
            )
            by_packet[(ra, ka)][1].append(lm)
        else:
            rm = RangeMeasurement(
                to_agent=tb, range_m=_flat(g, ra, ka, tb, kb, range_m), sigma_m=sigma_m
            )
            by_packet[(ra, ka)][0].append(rm)
    agents = [
        _agent(g, r, first, i == 0 or opt["start"] == "all", opt) for i, r in enumerate(robots)
    ]
    run = RunLog(
        header=RunHeader(
            meta=RunMeta(
                dataset=dataset,
                description=f"{description}: {len(robots)} robot(s), {len(indices)} poses each",
                landmarks_xy_m=dict(g.landmarks_xy_m),
                config={"t0_s": t0, "options": opt, "ranges_outside_slice": dropped},
            ),
            agents=agents,
        )
    )
    for seq, k in enumerate(indices):
        for r in robots:
            stamp_s = stamps[k]
            _, xyt, _ = g.truth[r][k]
            pose = Pose2D(x=float(xyt[0]), y=float(xyt[1]), theta=float(xyt[2]))
            run.truth.append(GroundTruth(agent_id=r, stamp_s=stamp_s, pose=pose))
            odo = None
            if seq > 0:
                delta = g.odometry[r].get(k, (None, None))[0]
                if delta is None:
                    raise DatasetError(f"{dataset}: no odometry edge into pose {r}{k}")
                odo = Odometry(dx_m=delta[0], dy_m=delta[1], dtheta_rad=delta[2])
            ranges, landmark_ranges = by_packet.get((r, k), ([], []))
            run.packets.append(
                MeasurementPacket(
                    agent_id=r,
                    seq=seq,
                    stamp_s=stamp_s,
                    odometry=odo,
                    ranges=ranges,
                    landmark_ranges=landmark_ranges,
                )
            )
    _log.info("%s: %d packets, %d ranges dropped", dataset, len(run.packets), dropped)
    return run


def _flat(g: PyfgGraph, ra: str, ka: int, tb: str, kb: int | None, range_m: float) -> float:
    """The horizontal part of a 3D range (heights from the vertices); 2D ranges as they are."""
    if not g.is_3d:
        return range_m
    z_b = g.landmarks_z_m[tb] if kb is None else g.truth[tb][kb][2]
    dz = g.truth[ra][ka][2] - z_b
    return math.sqrt(max(range_m**2 - dz**2, 0.0))


def _agent(g: PyfgGraph, robot: str, first: int, known: bool, opt: dict[str, Any]) -> AgentSpec:
    sigmas = np.median(np.array([s for _, s in g.odometry[robot].values()]), axis=0)
    # delta form of `odometry_increment`: sigma = frac * |increment| + 0.1 * floor
    noise = OdometryNoise(
        v_frac=0.0,
        omega_frac=0.0,
        v_floor_mps=10.0 * sigmas[:2].max(),
        omega_floor_radps=10.0 * sigmas[2],
    )
    _, xyt, _ = g.truth[robot][first]
    start = None
    if known and opt["start"] != "none":
        start = Pose2D(x=float(xyt[0]), y=float(xyt[1]), theta=float(xyt[2]))
    range_sigmas = [s for ra, _, _, _, _, s in g.ranges if ra == robot]
    range_sigma_m = float(np.median(range_sigmas)) if range_sigmas else 0.133
    return AgentSpec(
        agent_id=robot,
        sensor=_NO_SCANS,
        odometry_noise=noise,
        range_sigma_m=range_sigma_m,
        start_pose=start,
    )
