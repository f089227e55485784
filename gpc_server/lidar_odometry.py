"""LiDAR odometry: KISS-ICP for `lidar3d` agents, scan-to-local-map ICP for `lidar2d` agents.

Each agent runs its own `kiss_icp.KissICP` pipeline on the points of its range images (sensor
frame = body frame raised by the mount height; a pure z offset commutes with planar motion, so
the planar increment is the body's). KISS-ICP gives no covariance: the increment's sigmas are a
model, `SIGMA_XY_M` and `SIGMA_THETA_RAD` per frame, set from the per-frame error measured on
simulated indoor runs (std 0.012 m and 0.0027 rad per 0.1 s frame; `python -m
gpc_server.lidar_odometry` repeats the measurement). They are conservative for long runs, since
KISS-ICP registers to a local map and its errors do not add up as a random walk.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from api.errors import MissingDependencyError
from api.schemas import Lidar2DParams, Lidar3DParams
from gpc_server import se2
from graph.config import ScanMatchConfig
from graph.scan_matching import (
    MatchTarget,
    ScanMatch,
    match_scans,
    prepare_target,
    ranges_to_points,
)

# A fit is rounded far below its accuracy: the pose to 1e-9 m / rad, the covariance and RMSE to
# 30 significant bits. This dates from when open3d's ICP ran multi-threaded and one match run
# twice in a process differed by ~1e-17 (its reductions summed in a varying order), which the
# yes/no decisions downstream (fallbacks, keyframes, gates, merges) amplified into different maps.
# graph.scan_matching now runs it on one thread, which repeats bit for bit; the rounding is kept
# so that the odometry's outputs, and the figures measured on them, stay as they were.
POSE_QUANTUM = 1e-9
_MANTISSA_BITS = 30

SIGMA_XY_M = 0.015
SIGMA_THETA_RAD = 0.003
VOXEL_SIZE_M = 0.5


def _round_bits(values: np.ndarray | float) -> np.ndarray:
    mantissa, exponent = np.frexp(np.asarray(values, dtype=float))
    return np.ldexp(np.round(mantissa * 2.0**_MANTISSA_BITS) / 2.0**_MANTISSA_BITS, exponent)


def repeatable_match(
    source_xy: np.ndarray,
    target_xy: np.ndarray | MatchTarget,
    *,
    initial_xyt: np.ndarray | None = None,
    config: ScanMatchConfig | None = None,
) -> ScanMatch:
    """`graph.scan_matching.match_scans`, rounded so that a run repeats itself (see
    POSE_QUANTUM): identical inputs give identical fits, bit for bit, in practice."""
    res = match_scans(source_xy, target_xy, initial_xyt=initial_xyt, config=config)
    return dataclasses.replace(
        res,
        T_target_source_xyt=np.round(res.T_target_source_xyt / POSE_QUANTUM) * POSE_QUANTUM,
        cov_xyt=_round_bits(res.cov_xyt),
        inlier_rmse_m=float(_round_bits(res.inlier_rmse_m)),
    )


class KissOdometry:
    """Planar increments between consecutive lidar3d scans of one agent."""

    def __init__(self, params: Lidar3DParams) -> None:
        try:
            from kiss_icp.config import KISSConfig
            from kiss_icp.kiss_icp import KissICP
        except ImportError as exc:  # pragma: no cover - kiss-icp is a core dependency
            raise MissingDependencyError("KISS-ICP odometry needs `pip install kiss-icp`") from exc
        cfg = KISSConfig()
        cfg.data.deskew = False  # simulated and most logged scans arrive as one instant
        cfg.data.max_range = params.range_max_m
        cfg.data.min_range = params.range_min_m
        cfg.mapping.voxel_size = VOXEL_SIZE_M
        self._kiss = KissICP(cfg)
        self._directions = params.directions_body()
        self._last_xyt: np.ndarray | None = None

    def register(self, ranges_m: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Register one range image; the increment since the previous one and its covariance."""
        r = np.asarray(ranges_m, dtype=np.float64)
        valid = r > 0
        points = self._directions[valid] * r[valid, None]
        self._kiss.register_frame(points, np.zeros(len(points)))
        T = self._kiss.last_pose
        xyt = np.array([T[0, 3], T[1, 3], np.arctan2(T[1, 0], T[0, 0])])
        previous, self._last_xyt = self._last_xyt, xyt
        if previous is None:
            return None
        cov = np.diag([SIGMA_XY_M**2, SIGMA_XY_M**2, SIGMA_THETA_RAD**2])
        return se2.between(previous, xyt), cov


def _measure(steps: int = 300, seed: int = 3) -> dict[str, float]:
    """Per-frame increment error of KISS-ICP against the simulator's truth."""
    from gpc_server.config import SimConfig
    from gpc_server.sim import simulate

    run = simulate(SimConfig(agents=1, steps=steps, sensor="lidar3d", seed=seed))
    sensor = run.header.agents[0].sensor
    assert isinstance(sensor, Lidar3DParams)
    odo = KissOdometry(sensor)
    steps_by_packet = {}
    for k, p in enumerate(run.packets):
        assert p.scan is not None
        step = odo.register(p.scan.values())
        if step is not None:
            steps_by_packet[k] = step[0]
    stds = _increment_error_stds(steps_by_packet, run.truth_trajectories()["a0"].xyt)
    return stds | {"frames": len(steps_by_packet)}


def _increment_error_stds(
    steps_by_packet: dict[int, np.ndarray], truth_xyt: np.ndarray
) -> dict[str, float]:
    """Std of each component of the error of the increments (packet k - 1 -> k) against the
    truth's."""
    e = np.array(
        [
            se2.log(se2.between(step, se2.between(truth_xyt[k - 1], truth_xyt[k])))
            for k, step in steps_by_packet.items()
        ]
    )
    return {
        "std_x_m": float(e[:, 0].std()),
        "std_y_m": float(e[:, 1].std()),
        "std_theta_rad": float(e[:, 2].std()),
    }


# --- 2D laser odometry: scan-to-local-map ICP ---------------------------------------------------

# the sensor kind whose agents take their odometry from their scans, by `fusion.odometry_source`
_SCAN_ODOMETRY_SENSOR = {"kiss-icp": "lidar3d", "scan-icp": "lidar2d"}


def odometry_from_scans(odometry_source: str, sensor_kind: str) -> bool:
    """Does an agent with this sensor take its odometry from its scans (KISS-ICP for lidar3d
    under `kiss-icp`, `ScanOdometry` for lidar2d under `scan-icp`; the wheels otherwise)?"""
    return _SCAN_ODOMETRY_SENSOR.get(odometry_source) == sensor_kind


# Per-packet sigmas of the scan-to-local-map increment, measured on the Intel log against its
# short relations (docs/real-data.md; `python -m gpc_server.lidar_odometry intel` measures a
# log, `measure_scan_odometry_carmen`). An agent's `AgentSpec.scan_odometry_noise` comes first, then
# `fusion.scan_odometry_sigma_*`, whose defaults these are.
SCAN_SIGMA_XY_M = 0.01
SCAN_SIGMA_THETA_RAD = 0.004


@dataclasses.dataclass(eq=False, repr=False)  # arrays: no field-wise == or a printed map
class ScanOdometry:
    """Planar increments of a 2D laser: each scan registered to a local map of recent scans.

    The local map holds the points of the last `map_scans` map keyframes (a new one after
    `keyframe_m` or `keyframe_rad` of motion) in the odometry frame. A scan is matched to it by
    point-to-line ICP (`graph.scan_matching.match_scans`) seeded with the previous pose composed
    with the wheel increment, so wheel odometry only has to be right to a few centimetres over one
    scan. A refused match, or one more than `max_jump_m` / `max_jump_rad` away from the wheel's
    prediction (on Intel ICP sometimes locks 12-19 deg off, with fitness > 0.9, onto its local
    map), falls back to the wheel increment (counted in `fallbacks`), with the wheels' covariance
    when the caller passes it. A packet without a scan
    moves the pose by its wheel increment (`coast`), so the next scan is seeded from where the
    agent is. The increment's covariance is a constant per-packet model, `sigma_xy_m` and
    `sigma_theta_rad` (SCAN_SIGMA_* by default; the fit's own covariance ignores the map's
    errors, which dominate).

    Plain data (a dataclass of arrays, lists and a pydantic config), so an estimator that runs one
    per agent can be snapshotted.
    """

    params: Lidar2DParams
    map_scans: int = 12
    keyframe_m: float = 0.25
    keyframe_rad: float = 0.2
    config: ScanMatchConfig = dataclasses.field(
        default_factory=lambda: ScanMatchConfig(voxel_sizes_m=(0.1, 0.05))
    )
    max_jump_m: float = 0.3
    max_jump_rad: float = 0.1
    sigma_xy_m: float = SCAN_SIGMA_XY_M
    sigma_theta_rad: float = SCAN_SIGMA_THETA_RAD
    fallbacks: int = dataclasses.field(default=0, init=False)
    matches: int = dataclasses.field(default=0, init=False)
    # the map keyframes' points in the odometry frame, oldest first (at most map_scans)
    _map: list[np.ndarray] = dataclasses.field(default_factory=list, init=False)
    _target: MatchTarget | None = dataclasses.field(default=None, init=False)  # once a keyframe
    _xyt: np.ndarray | None = dataclasses.field(default=None, init=False)
    _map_xyt: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3), init=False)

    def __post_init__(self) -> None:
        if self.map_scans < 1:
            raise ValueError(f"map_scans must be at least 1, got {self.map_scans}")

    def covariance(self) -> np.ndarray:
        """The per-packet increment covariance (diagonal, from the two sigmas)."""
        return np.diag([self.sigma_xy_m**2, self.sigma_xy_m**2, self.sigma_theta_rad**2])

    def coast(self, wheel_delta_xyt: np.ndarray | None) -> None:
        """A packet without a scan: the pose moves by the wheel increment (nothing if None)."""
        if self._xyt is not None and wheel_delta_xyt is not None:
            self._xyt = se2.compose(self._xyt, np.asarray(wheel_delta_xyt, float))

    def register(
        self,
        ranges_m: np.ndarray,
        wheel_delta_xyt: np.ndarray | None,
        wheel_cov_xyt: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """Register one scan; the increment since the previous one and its covariance (None for
        the first scan, which starts the map). A fallback's increment is the wheels', and so is
        its covariance when `wheel_cov_xyt` is given (the scan model's would claim the scan's
        accuracy for a step no scan measured: 22004's a2, 200 fallbacks in 603 packets on an
        open field, was placed 2.4-4.4 degrees off under 0.1 mrad per packet)."""
        angles = self.params.beam_angles_rad()
        points = ranges_to_points(
            ranges_m,
            angles,
            range_min_m=self.params.range_min_m,
            range_max_m=min(self.params.range_max_m, 40.0),
        )
        if self._xyt is None:
            self._xyt = np.zeros(3)
            self._add_to_map(points, self._xyt)
            return None
        wheel = np.zeros(3) if wheel_delta_xyt is None else np.asarray(wheel_delta_xyt, float)
        guess = se2.compose(self._xyt, wheel)
        new = guess
        fell_back = True
        if len(points) >= 20:
            if self._target is None:
                self._target = prepare_target(np.concatenate(self._map), self.config)
            res = repeatable_match(points, self._target, initial_xyt=guess)
            self.matches += 1
            jump = se2.between(guess, res.T_target_source_xyt)
            if (
                res.accepted
                and np.hypot(jump[0], jump[1]) < self.max_jump_m
                and abs(jump[2]) < self.max_jump_rad
            ):
                new = res.T_target_source_xyt
                fell_back = False
            else:
                self.fallbacks += 1
        else:
            self.fallbacks += 1
        step = se2.between(self._xyt, new)
        self._xyt = new
        moved = se2.between(self._map_xyt, new)
        if np.hypot(moved[0], moved[1]) > self.keyframe_m or abs(moved[2]) > self.keyframe_rad:
            self._add_to_map(points, new)
        if fell_back and wheel_cov_xyt is not None:
            return step, np.asarray(wheel_cov_xyt, float).copy()
        return step, self.covariance()

    def _add_to_map(self, points: np.ndarray, xyt: np.ndarray) -> None:
        c, s = np.cos(xyt[2]), np.sin(xyt[2])
        self._map.append(points @ np.array([[c, s], [-s, c]]) + xyt[:2])
        del self._map[: -self.map_scans]
        self._target = None
        self._map_xyt = np.asarray(xyt, float).copy()


HORIZONS_PACKETS = (1, 30, 300)


def horizon_sigmas(
    poses_xyt: np.ndarray, truth_xyt: np.ndarray, horizon_packets: int
) -> tuple[float, float]:
    """(sigma_xy_m, sigma_theta_rad): the per-packet random-walk sigmas that match the error of
    the odometry's increments over `horizon_packets` packets, sqrt(mean e^2 / horizon), e =
    Log(T_truth(i, i+h)^-1 T_odo(i, i+h)) over every window (x and y pooled). A random walk
    reads the same at every horizon; registration to a local map reads less the longer it is."""
    h = horizon_packets
    e = se2.log(
        se2.between(
            se2.between(truth_xyt[:-h], truth_xyt[h:]), se2.between(poses_xyt[:-h], poses_xyt[h:])
        )
    )
    ms = (e**2).mean(axis=0) / h
    return float(np.sqrt((ms[0] + ms[1]) / 2.0)), float(np.sqrt(ms[2]))


def measure_scan_odometry_sim(
    world: str = "indoor", steps: int = 600, seeds: tuple[int, ...] = (3, 4)
) -> dict[str, float]:
    """`ScanOdometry`, seeded by the wheels, against the simulator's truth on one-agent lidar2d
    runs: the std of each component of the per-packet error (seed 3), and the random-walk
    sigmas at the horizons HORIZONS_PACKETS (`horizon_sigmas`, the mean over `seeds`)."""
    from gpc_server.config import SimConfig
    from gpc_server.odometry import odometry_increment
    from gpc_server.sim import simulate

    out: dict[str, float] = {}
    at: dict[int, list[tuple[float, float]]] = {h: [] for h in HORIZONS_PACKETS}
    for seed in seeds:
        sim = SimConfig(agents=1, steps=steps, sensor="lidar2d", world=world, seed=seed, threads=1)
        run = simulate(sim)
        spec = run.header.agents[0]
        assert isinstance(spec.sensor, Lidar2DParams)
        odo = ScanOdometry(spec.sensor)
        steps_by_packet = {}
        for k, p in enumerate(run.packets):
            assert p.scan is not None
            wheel = None
            if p.odometry is not None and k > 0:
                wheel = odometry_increment(p.odometry, spec.odometry_noise)[0]
            step = odo.register(p.scan.values(), wheel)
            if step is not None:
                steps_by_packet[k] = step[0]
        truth = run.truth_trajectories()["a0"].xyt
        poses = np.zeros((len(run.packets), 3))  # pose 0: the origin
        for k in range(1, len(run.packets)):
            poses[k] = se2.compose(poses[k - 1], steps_by_packet[k])
        poses = se2.compose(truth[0], poses)  # in the truth's frame (the windows do not care)
        for h in HORIZONS_PACKETS:
            at[h].append(horizon_sigmas(poses, truth, h))
        if seed == seeds[0]:
            out |= _increment_error_stds(steps_by_packet, truth)
            out |= {"packets": len(steps_by_packet), "fallbacks": odo.fallbacks}
    for h in HORIZONS_PACKETS:
        xy, theta = np.mean(at[h], axis=0)
        out[f"rw_sigma_xy_m_at_{h}"], out[f"rw_sigma_theta_rad_at_{h}"] = float(xy), float(theta)
    return out


def measure_scan_odometry_carmen(name: str) -> dict[str, float]:
    """`ScanOdometry` over a CARMEN log, seeded by its wheel odometry, against the log's short
    relations (at most `SHORT_RELATION_SCANS` apart): the per-packet sigmas of the error
    e = T_rel^-1 T_scan(a, b) (`datasets.carmen.per_packet_sigmas`, as
    `measure_odometry_noise` takes them per regime, here over all the short relations: a constant
    sigma per packet has no regimes); the wheels' figures beside it."""
    from gpc_server.config import load_config
    from gpc_server.datasets.carmen import (
        load_carmen_log,
        load_carmen_relations,
        per_packet_sigmas,
        short_relation_errors,
    )

    cfg = load_config()
    log = load_carmen_log(name, cfg)
    rel = load_carmen_relations(name, cfg, log)
    odo = ScanOdometry(log.sensor)
    odo.register(log.ranges_m[0], None)  # starts the local map
    poses = [np.zeros(3)]
    for k in range(1, len(log.ranges_m)):
        step = odo.register(log.ranges_m[k], se2.between(log.odom_xyt[k - 1], log.odom_xyt[k]))
        assert step is not None
        poses.append(se2.compose(poses[-1], step[0]))
    out: dict[str, float] = {"fallbacks": odo.fallbacks}
    for what, xyt in (("scan", np.array(poses)), ("wheels", log.odom_xyt)):
        e, n, short = short_relation_errors(xyt, rel)
        sigma_xy_m, sigma_theta_rad = per_packet_sigmas(e[short], n[short])
        out[f"{what}_sigma_xy_m"], out[f"{what}_sigma_theta_rad"] = sigma_xy_m, sigma_theta_rad
        # the same per-packet sigmas from relations of longer spans: a random walk reads the
        # same in every bin (heading; x and y also take the heading's error, growing faster)
        for lo, hi in RELATION_SPAN_BINS:
            in_bin = (n >= lo) & (n <= hi)
            if not in_bin.any():
                continue
            _, theta = per_packet_sigmas(e[in_bin], n[in_bin])
            out[f"{what}_sigma_theta_rad_over_{lo}_{hi}"] = theta
            out[f"relations_over_{lo}_{hi}"] = int(in_bin.sum())
    out["relations"] = int(short.sum())
    return out


# relation spans (packets) of `measure_scan_odometry_carmen`'s per-bin heading sigmas
RELATION_SPAN_BINS = ((1, 10), (11, 40), (41, 150), (151, 600))


if __name__ == "__main__":
    import json
    import sys

    # no argument: KISS-ICP on a simulated lidar3d run; `sim2d [WORLD]`: ScanOdometry on a
    # simulated lidar2d run; `NAME` (e.g. intel): ScanOdometry on a CARMEN log's relations
    arg = sys.argv[1] if len(sys.argv) > 1 else None
    if arg is None:
        print(json.dumps(_measure()))
    elif arg == "sim2d":
        print(json.dumps(measure_scan_odometry_sim(sys.argv[2] if len(sys.argv) > 2 else "indoor")))
    else:
        print(json.dumps(measure_scan_odometry_carmen(arg)))
