"""The fleet simulator: N agents, eq. (1) motion, eq. (2) scans, eq. (3) ranges -> a RunLog.

Seeded and deterministic: the same SimConfig gives the same run, byte for byte, once written.
Independent random streams (world, starts, controls, each sensor) are spawned from the seed, so
changing the sensor does not change the world or the trajectories.
"""

from __future__ import annotations

import numpy as np

from api.schemas import (
    AgentSpec,
    GroundTruth,
    Lidar2DParams,
    Lidar3DParams,
    MeasurementPacket,
    Odometry,
    Pose2D,
    RadioParams,
    RangeMeasurement,
    Scan,
)
from gpc_server import __version__
from gpc_server.config import SimConfig
from gpc_server.runlog import RunHeader, RunLog, RunMeta
from gpc_server.sim import sensors
from gpc_server.sim.motion import RandomController, unicycle_step
from gpc_server.sim.raycast import RayCaster
from gpc_server.sim.worlds import World, make_world, sample_free_poses


def agent_ids(n: int) -> list[str]:
    width = len(str(n - 1))
    return [f"a{i:0{width}d}" for i in range(n)]


SensorParams = Lidar2DParams | Lidar3DParams | RadioParams


def _sensor_params(cfg: SimConfig, world: World, rng: np.random.Generator) -> SensorParams:
    if cfg.sensor == "lidar2d":
        return cfg.lidar2d
    if cfg.sensor == "lidar3d":
        return cfg.lidar3d
    beacons = sample_free_poses(world, rng, cfg.radio_beacons, clearance_m=0.3, separation_m=3.0)
    return RadioParams(
        beacon_ids=[f"b{k}" for k in range(cfg.radio_beacons)],
        beacon_xy_m=[(round(float(x), 3), round(float(y), 3)) for x, y, _ in beacons],
        p0_dbm=cfg.radio_p0_dbm,
        path_loss_exponent=cfg.radio_path_loss_exponent,
        wall_attenuation_db=cfg.radio_wall_attenuation_db,
        shadowing_sigma_db=cfg.radio_shadowing_sigma_db,
    )


def simulate(cfg: SimConfig) -> RunLog:
    """Simulate a fleet for cfg.steps steps; packets at t = 0..steps, odometry from t = 1."""
    streams = np.random.SeedSequence(cfg.seed).spawn(6)
    rng_world, rng_start, rng_ctrl, rng_odo, rng_scan, rng_range = map(
        np.random.default_rng, streams
    )
    world = make_world(cfg.world, rng_world)
    params = _sensor_params(cfg, world, rng_world)
    caster = RayCaster(world, floor=cfg.sensor == "lidar3d", nthreads=cfg.threads)
    ids = agent_ids(cfg.agents)
    xyt = sample_free_poses(world, rng_start, cfg.agents)
    known = {"all": cfg.agents, "first": 1, "none": 0}[cfg.known_start]
    specs = [
        AgentSpec(
            agent_id=a,
            sensor=params,
            odometry_noise=cfg.odometry_noise,
            scan_odometry_noise=cfg.scan_odometry_noise if cfg.sensor == "lidar2d" else None,
            range_sigma_m=cfg.range_sigma_m,
            range_reach_m=cfg.comm_range_m,
            start_pose=Pose2D(x=xyt[i, 0], y=xyt[i, 1], theta=xyt[i, 2]) if i < known else None,
            start_sigma_xy_m=cfg.start_sigma_xy_m if i < known else None,
            start_sigma_theta_rad=cfg.start_sigma_theta_rad if i < known else None,
        )
        for i, a in enumerate(ids)
    ]
    controller = RandomController(
        caster, rng_ctrl, cfg.agents, cfg.speed_mps, cfg.max_turn_rate_radps, cfg.dt_s
    )
    header = RunHeader(
        meta=RunMeta(
            dataset="sim",
            world=cfg.world,
            seed=cfg.seed,
            dt_s=cfg.dt_s,
            description=f"gpc {__version__} simulator: {cfg.agents} agents, {cfg.world}, "
            f"{cfg.sensor}, {cfg.steps} steps",
            config=cfg.model_dump(mode="json"),
            map_walls_xy_m=world.walls_xy_m.round(6).tolist(),
        ),
        agents=specs,
    )
    run = RunLog(header=header)
    v_meas = w_meas = np.zeros(cfg.agents)
    for t in range(cfg.steps + 1):
        if t > 0:
            v, w = controller(xyt)
            xyt = unicycle_step(xyt, v, w, cfg.dt_s)
            v_meas, w_meas = sensors.noisy_controls(v, w, cfg.odometry_noise, rng_odo)
        stamp = round(t * cfg.dt_s, 9)
        scans = (
            _scans(cfg, world, caster, params, xyt, rng_scan) if t % cfg.scan_every == 0 else None
        )
        d, near = sensors.inter_agent_ranges(xyt, cfg.comm_range_m, cfg.range_sigma_m, rng_range)
        for i, a in enumerate(ids):
            run.truth.append(
                GroundTruth(
                    agent_id=a,
                    stamp_s=stamp,
                    pose=Pose2D(x=xyt[i, 0], y=xyt[i, 1], theta=xyt[i, 2]),
                )
            )
            run.packets.append(
                MeasurementPacket(
                    agent_id=a,
                    seq=t,
                    stamp_s=stamp,
                    odometry=Odometry(v_mps=v_meas[i], omega_radps=w_meas[i], dt_s=cfg.dt_s)
                    if t > 0
                    else None,
                    scan=None if scans is None else scans[i],
                    ranges=[
                        RangeMeasurement(to_agent=ids[j], range_m=float(d[i, j]))
                        for j in np.flatnonzero(near[i])
                    ],
                )
            )
    return run


def _scans(
    cfg: SimConfig,
    world: World,
    caster: RayCaster,
    params: SensorParams,
    xyt: np.ndarray,
    rng: np.random.Generator,
) -> list[Scan]:
    if isinstance(params, Lidar2DParams):
        r = sensors.lidar2d(caster, xyt, params, rng, cfg.lidar_dropout_prob)
        return [Scan(kind="lidar2d", ranges_m=row) for row in r]
    if isinstance(params, RadioParams):
        rssi = sensors.radio(world, xyt, params, rng)
        return [Scan(kind="radio", rssi_dbm=row) for row in rssi]
    r = sensors.lidar3d(caster, xyt, params, rng, cfg.lidar_dropout_prob)
    return [Scan(kind="lidar3d", ranges_m=row) for row in r]
