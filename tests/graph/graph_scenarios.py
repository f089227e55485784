"""Tiny named scenarios for the graph tests: truth trajectories and the packets they produce.

Plain helpers live here, not in conftest.py: test files import them by this unique module
name (several test folders have a conftest.py, and "conftest" would be ambiguous).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from graph.fleet_graph import FleetGraph

DT_S = 0.1


@dataclass
class Scenario:
    """Truth per agent: (T, 3) poses at stamps_s (T,); body deltas (T-1, 3) between them."""

    stamps_s: np.ndarray
    truth: dict[str, np.ndarray]
    deltas: dict[str, np.ndarray]


def _drive(
    start_xyt: np.ndarray, controls: list[tuple[float, float]]
) -> tuple[np.ndarray, np.ndarray]:
    """Unicycle eq. (1) with (v_mps, omega_radps) held for DT_S."""
    poses, deltas = [gtsam.Pose2(*start_xyt)], []
    for v, w in controls:
        theta = w * DT_S
        if abs(theta) < 1e-12:
            delta = gtsam.Pose2(v * DT_S, 0.0, 0.0)
        else:
            delta = gtsam.Pose2(v / w * np.sin(theta), v / w * (1 - np.cos(theta)), theta)
        deltas.append([delta.x(), delta.y(), delta.theta()])
        poses.append(poses[-1].compose(delta))
    return np.array([[p.x(), p.y(), p.theta()] for p in poses]), np.array(deltas)


def square_controls(side_m: float = 2.0, laps: int = 1) -> list[tuple[float, float]]:
    """Drive side_m at 1 m/s, then turn 90 degrees in 1 s; repeat 4 * laps times."""
    side = [(1.0, 0.0)] * round(side_m / DT_S)
    turn = [(0.0, np.pi / 2)] * round(1.0 / DT_S)
    return (side + turn) * 4 * laps


def make_scenario(starts: dict[str, np.ndarray], controls: dict[str, list]) -> Scenario:
    truth, deltas = {}, {}
    for agent_id, start in starts.items():
        truth[agent_id], deltas[agent_id] = _drive(np.asarray(start, float), controls[agent_id])
    steps = len(next(iter(deltas.values())))
    return Scenario(stamps_s=np.arange(steps + 1) * DT_S, truth=truth, deltas=deltas)


def feed(
    graph: FleetGraph,
    scenario: Scenario,
    *,
    odom_sigmas: np.ndarray,
    range_sigma_m: float | None,
    rng: np.random.Generator | None = None,
    steps: int | None = None,
) -> None:
    """Send the scenario's packets: odometry for every agent, then ranges for every pair."""
    cov = np.diag(np.asarray(odom_sigmas, float) ** 2)
    agents = list(scenario.truth)
    last = len(scenario.stamps_s) - 1 if steps is None else steps
    for t in range(1, last + 1):
        stamp_s = float(scenario.stamps_s[t])
        for agent_id in agents:
            delta = gtsam.Pose2(*scenario.deltas[agent_id][t - 1])
            if rng is not None:
                delta = delta.compose(gtsam.Pose2.Expmap(rng.multivariate_normal(np.zeros(3), cov)))
            graph.add_odometry(
                agent_id, stamp_s, np.array([delta.x(), delta.y(), delta.theta()]), cov
            )
        if range_sigma_m is not None:
            for i, agent_a in enumerate(agents):
                for agent_b in agents[i + 1 :]:
                    true_m = np.hypot(
                        *(scenario.truth[agent_a][t, :2] - scenario.truth[agent_b][t, :2])
                    )
                    noise_m = rng.normal(0.0, range_sigma_m) if rng is not None else 0.0
                    graph.add_range(agent_a, agent_b, stamp_s, true_m + noise_m, range_sigma_m)
        graph.update()
