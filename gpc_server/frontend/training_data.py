"""Scan pairs with their true relative pose, from simulated runs: what `gpc train` learns from and
what `gpc bench frontend` scores on (issue 4).

A run gives keyframes (agent, stamp, true world pose of the sensor, scan). Two keyframes are a
*positive* pair ("they overlap", the place-recognition label) when their sensors are at most
`near_m` apart with no wall between them, and they come from different agents or from one agent
at least `min_gap_s` apart (a revisit, not the next scan); a *negative* pair is at least `far_m`
apart. Pairs in between are left out of labelled sets: whether 5 m apart "overlap" is a matter of
taste, not of the method. The true pose is T_a_b = T_world_a^-1 T_world_b (the sensor is at the
agent's origin in the simulator). Radio pairs also carry the receivers' positions in the beacon
frame (the world frame of the simulator), which trains the radio form of eq. (14).

A real laser log gives pairs too, for `gpc train --adapt` (`odometry_pairs`): nearby scans of
its first part, labelled with the log's own odometry, never with its relations.

Seeds: training uses `TRAIN_SEEDS`, its validation `VALIDATION_SEEDS`; the benchmark uses
`BENCH_SEEDS`, which training never sees.
Everything is seeded: the same arguments give the same pairs.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np

from api.schemas import Lidar2DParams, Lidar3DParams, RadioParams
from frontend_model.train import PairBatch
from gpc_server.config import SimConfig
from gpc_server.datasets.carmen import CarmenLog
from gpc_server.runlog import RunLog
from gpc_server.sim import simulate
from gpc_server.sim.sensors import walls_crossed
from gpc_server.sim.worlds import World

log = logging.getLogger(__name__)

SensorParams = Lidar2DParams | Lidar3DParams | RadioParams
WORLDS = ("indoor", "outdoor", "mixed")
TRAIN_SEEDS = range(0, 900)
VALIDATION_SEEDS = range(900, 1000)  # threshold and validation metrics of `gpc train`
BENCH_SEEDS = range(1000, 2000)


@dataclass(frozen=True)
class Keyframes:
    """The scans of one run with their true sensor poses, (N, 3) and (N, K)."""

    sensor: SensorParams
    world: World
    agent_ids: np.ndarray  # (N,) str
    stamps_s: np.ndarray  # (N,)
    T_world_sensor: np.ndarray  # (N, 3) x_m, y_m, theta_rad
    scans: np.ndarray  # (N, K) wire values (ranges in metres or RSSI in dBm)


@dataclass(frozen=True)
class LabelledPairs:
    """Pairs of one run with their true pose and overlap label."""

    sensor: SensorParams
    scans_a: np.ndarray  # (P, K)
    scans_b: np.ndarray  # (P, K)
    T_a_b: np.ndarray  # (P, 3)
    overlap: np.ndarray  # (P,) bool
    xy_a_m: np.ndarray  # (P, 2) world positions
    xy_b_m: np.ndarray  # (P, 2)


def keyframes(run: RunLog) -> Keyframes:
    """Every packet with a scan, joined to its ground truth."""
    truth = {(g.agent_id, g.stamp_s): g.pose for g in run.truth}
    rows = [(p.agent_id, p.stamp_s, p.scan.values()) for p in run.packets if p.scan is not None]
    poses = np.array([[truth[a, t].x, truth[a, t].y, truth[a, t].theta] for a, t, _ in rows])
    meta = run.header.meta
    walls = np.asarray(meta.map_walls_xy_m or np.zeros((0, 4)), dtype=float)
    world = World(meta.world or "unknown", walls, (0.0, 0.0, 0.0, 0.0), np.zeros((0, 4)))
    return Keyframes(
        sensor=run.header.agents[0].sensor,
        world=world,
        agent_ids=np.array([a for a, _, _ in rows]),
        stamps_s=np.array([t for _, t, _ in rows]),
        T_world_sensor=poses,
        scans=np.stack([np.asarray(v, dtype=np.float32) for _, _, v in rows]),
    )


def simulate_keyframes(
    world: str, sensor: str, seed: int, *, agents: int = 8, steps: int = 600, scan_every: int = 5
) -> Keyframes:
    """One seeded simulated run (one thread) -> its keyframes."""
    cfg = SimConfig(
        world=world,
        sensor=sensor,
        seed=seed,
        agents=agents,
        steps=steps,
        scan_every=scan_every,
        threads=1,
    )
    return keyframes(simulate(cfg))


def relative_poses(T_w_a: np.ndarray, T_w_b: np.ndarray) -> np.ndarray:
    """T_a_b = T_w_a^-1 T_w_b for (P, 3) arrays."""
    d = T_w_b[:, :2] - T_w_a[:, :2]
    c, s = np.cos(T_w_a[:, 2]), np.sin(T_w_a[:, 2])
    dth = (T_w_b[:, 2] - T_w_a[:, 2] + np.pi) % (2 * np.pi) - np.pi
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], dth], axis=1)


def _candidates(
    kf: Keyframes, near_m: float, far_m: float, min_gap_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """(Q, 2) index pairs i < j of positives and of negatives."""
    xy = kf.T_world_sensor[:, :2]
    i, j = np.triu_indices(len(xy), k=1)
    dist = np.linalg.norm(xy[i] - xy[j], axis=1)
    other = (kf.agent_ids[i] != kf.agent_ids[j]) | (
        np.abs(kf.stamps_s[i] - kf.stamps_s[j]) >= min_gap_s
    )
    near = other & (dist <= near_m)
    if len(kf.world.walls_xy_m) and near.any():
        sight = walls_crossed(kf.world, xy[i[near]], xy[j[near]]) == 0
        near[np.flatnonzero(near)[~sight]] = False
    far = other & (dist >= far_m)
    return np.stack([i[near], j[near]], 1), np.stack([i[far], j[far]], 1)


def sample_pairs(
    kf: Keyframes,
    rng: np.random.Generator,
    *,
    positives: int,
    negatives: int = 0,
    near_m: float = 3.0,
    far_m: float = 8.0,
    min_gap_s: float = 3.0,
) -> LabelledPairs:
    """Up to `positives` overlapping and `negatives` distant pairs of one run, in random order
    within each pair (a or b first)."""
    pos, neg = _candidates(kf, near_m, far_m, min_gap_s)
    take_pos = pos[rng.permutation(len(pos))[:positives]]
    take_neg = neg[rng.permutation(len(neg))[:negatives]]
    idx = np.concatenate([take_pos, take_neg]).reshape(-1, 2)
    swap = rng.random(len(idx)) < 0.5
    idx[swap] = idx[swap][:, ::-1]
    a, b = idx[:, 0], idx[:, 1]
    return LabelledPairs(
        sensor=kf.sensor,
        scans_a=kf.scans[a],
        scans_b=kf.scans[b],
        T_a_b=relative_poses(kf.T_world_sensor[a], kf.T_world_sensor[b]),
        overlap=np.r_[np.ones(len(take_pos), bool), np.zeros(len(take_neg), bool)],
        xy_a_m=kf.T_world_sensor[a, :2],
        xy_b_m=kf.T_world_sensor[b, :2],
    )


def to_batches(pairs: LabelledPairs, batch_size: int) -> list[PairBatch]:
    """Positive pairs -> PairBatches of `batch_size` (the last partial batch is dropped)."""
    ok = np.flatnonzero(pairs.overlap)
    radio = isinstance(pairs.sensor, RadioParams)
    out = []
    for start in range(0, len(ok) - batch_size + 1, batch_size):
        s = ok[start : start + batch_size]
        out.append(
            PairBatch(
                pairs.sensor,
                pairs.scans_a[s],
                pairs.scans_b[s],
                pairs.T_a_b[s],
                xy_a_m=pairs.xy_a_m[s] if radio else None,
                xy_b_m=pairs.xy_b_m[s] if radio else None,
            )
        )
    return out


@dataclass(frozen=True)
class DataPlan:
    """How many runs and batches of each sensor `training_batches` makes (per world)."""

    lidar2d_runs: int = 10
    radio_runs: int = 4
    lidar3d_runs: int = 2
    batches_per_run: int = 60
    lidar3d_batches_per_run: int = 30  # a 16 x 1024 range image is 64 KB
    fov_crop_frac: float = 0.4  # lidar2d batches cut to a front field of view (real lasers)
    fov_deg: tuple[float, float] = (180.0, 270.0)
    agents: int = 8
    steps: int = 600
    worlds: tuple[str, ...] = WORLDS


QUICK_PLAN = DataPlan(
    lidar2d_runs=1,
    radio_runs=1,
    lidar3d_runs=0,
    batches_per_run=2,
    agents=4,
    steps=200,
    worlds=("indoor",),
)


def crop_fov(batch: PairBatch, plan: DataPlan, rng: np.random.Generator) -> PairBatch:
    """With probability `fov_crop_frac`, keep only the beams within a random front field of view
    of both scans (no return elsewhere): a 180-degree laser such as the Intel log's is then no
    stranger to the model. The true pose is unchanged."""
    if rng.random() >= plan.fov_crop_frac or not isinstance(batch.sensor, Lidar2DParams):
        return batch
    half = np.radians(rng.uniform(*plan.fov_deg)) / 2
    angles = (batch.sensor.beam_angles_rad() + np.pi) % (2 * np.pi) - np.pi
    keep = np.abs(angles) <= half
    return replace(
        batch,
        scans_a=np.where(keep, batch.scans_a, 0.0),
        scans_b=np.where(keep, batch.scans_b, 0.0),
    )


def training_batches(
    *, seed: int = 0, batch_size: int = 16, plan: DataPlan = DataPlan()
) -> list[PairBatch]:
    """Shuffled PairBatches from simulated runs of all three worlds, lidar2d, radio and lidar3d,
    run seeds drawn from `TRAIN_SEEDS` by `seed`."""
    rng = np.random.default_rng(seed)
    batches: list[PairBatch] = []
    counts = {"lidar2d": plan.lidar2d_runs, "radio": plan.radio_runs, "lidar3d": plan.lidar3d_runs}
    run_seed = iter(rng.permutation(len(TRAIN_SEEDS)) + TRAIN_SEEDS.start)
    for sensor, runs in counts.items():
        for world in plan.worlds:
            for _ in range(runs):
                kf = simulate_keyframes(
                    world, sensor, int(next(run_seed)), agents=plan.agents, steps=plan.steps
                )
                per_run = (
                    plan.lidar3d_batches_per_run if sensor == "lidar3d" else plan.batches_per_run
                )
                pairs = sample_pairs(kf, rng, positives=per_run * batch_size)
                made = to_batches(pairs, batch_size)
                if sensor == "lidar2d":
                    made = [crop_fov(b, plan, rng) for b in made]
                log.info(
                    "%s %s: %d keyframes -> %d batches", world, sensor, len(kf.stamps_s), len(made)
                )
                batches += made
    order = rng.permutation(len(batches))
    return [batches[k] for k in order]


def odometry_pairs(
    log_: CarmenLog,
    rng: np.random.Generator,
    *,
    count: int,
    until_index: int,
    max_gap_scans: int,
    max_dist_m: float,
) -> LabelledPairs:
    """Self-supervised pairs of a real laser log: `count` draws of scan i and scan j = i + 1..
    `max_gap_scans`, both before `until_index`, kept where the odometry moved at most
    `max_dist_m` between them; T_a_b is the odometry's relative pose (the laser is at the
    odometry frame's origin in CARMEN logs such as the Intel lab's), a or b first at random.
    Only the odometry labels them: over a few seconds it is good to centimetres, and the log's
    relations stay for the benchmark."""
    if until_index <= max_gap_scans + 1:
        raise ValueError(
            f"until_index {until_index} leaves no pair of scans {max_gap_scans} apart: use more "
            "of the log"
        )
    i = rng.integers(0, until_index - max_gap_scans, count)
    j = i + rng.integers(1, max_gap_scans + 1, count)
    swap = rng.random(count) < 0.5
    i[swap], j[swap] = j[swap], i[swap].copy()
    T = relative_poses(log_.odom_xyt[i], log_.odom_xyt[j])
    keep = np.linalg.norm(T[:, :2], axis=1) <= max_dist_m
    i, j, T = i[keep], j[keep], T[keep]
    return LabelledPairs(
        sensor=log_.sensor,
        scans_a=log_.ranges_m[i],
        scans_b=log_.ranges_m[j],
        T_a_b=T,
        overlap=np.ones(len(i), bool),
        xy_a_m=log_.odom_xyt[i, :2],
        xy_b_m=log_.odom_xyt[j, :2],
    )
