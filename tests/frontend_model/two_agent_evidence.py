"""Two simulated agents on unicycle paths, their odometry and UWB ranges fed to a FleetEvidence:
the scenario of the verification and range-hypothesis tests (a test helper, not a test)."""

from __future__ import annotations

import numpy as np

from api.schemas import AgentSpec, Lidar2DParams, MeasurementPacket, Odometry, RangeMeasurement
from gpc_server import se2
from gpc_server.frontend.verification import FleetEvidence
from gpc_server.odometry import unicycle_delta

DT_S = 0.1
# agent -> (start pose in the world, v_mps, omega_radps)
Motion = dict[str, tuple[tuple[float, float, float], float, float]]


def unicycle_truth(motion: Motion, steps: int) -> dict[str, np.ndarray]:
    """True poses (steps + 1, 3) of each agent, from its start at constant v and omega."""
    out = {}
    for agent, (start, v, w) in motion.items():
        poses = [np.array(start, dtype=float)]
        for _ in range(steps):
            poses.append(se2.compose(poses[-1], unicycle_delta(v, w, DT_S)))
        out[agent] = np.stack(poses)
    return out


def two_agent_evidence(
    motion: Motion,
    truth: dict[str, np.ndarray],
    *,
    with_ranges: bool = True,
    range_noise_m: float = 0.0,
    range_sigma_m: float | None = None,
    range_reach_m: float | None = None,
    seed: int = 0,
) -> FleetEvidence:
    """Agents "a" and "b": odometry from their motion, and at every step each one's range to
    the other from the truth (plus seeded Gaussian noise)."""
    rng = np.random.default_rng(seed)
    ev = FleetEvidence()
    for agent in motion:
        extra: dict[str, float] = {} if range_reach_m is None else {"range_reach_m": range_reach_m}
        if range_sigma_m is not None:
            extra["range_sigma_m"] = range_sigma_m
        ev.add_agent(AgentSpec(agent_id=agent, sensor=Lidar2DParams(), **extra))
    steps = len(next(iter(truth.values()))) - 1
    for k in range(steps + 1):
        for agent, (_, v, w) in motion.items():
            other = "b" if agent == "a" else "a"
            d = float(np.hypot(*(truth[agent][k, :2] - truth[other][k, :2])))
            ranges = [RangeMeasurement(to_agent=other, range_m=d + range_noise_m * rng.normal())]
            ev.record(
                MeasurementPacket(
                    agent_id=agent,
                    seq=k,
                    stamp_s=k * DT_S,
                    odometry=Odometry(v_mps=v, omega_radps=w, dt_s=DT_S) if k else None,
                    ranges=ranges if with_ranges else [],
                )
            )
    return ev
