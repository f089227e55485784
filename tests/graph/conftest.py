"""Fixtures of the graph tests; the scenario helpers are in graph_scenarios.py."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from graph_scenarios import Scenario, make_scenario, square_controls

REPO_ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def two_agent_square() -> Scenario:
    """Two agents driving 2 m squares, 3 m apart, one of them turning the other way."""
    starts = {"a": np.array([0.0, 0.0, 0.0]), "b": np.array([0.5, 3.0, 0.3])}
    ccw = square_controls()
    cw = [(v, -w) for v, w in ccw]
    return make_scenario(starts, {"a": ccw, "b": cw})


@pytest.fixture
def square_and_arc() -> Scenario:
    """Agent a drives a square, agent b an arc: no mirror symmetry, so ranges fix b's frame."""
    starts = {"a": np.array([0.0, 0.0, 0.0]), "b": np.array([0.5, 3.0, 0.3])}
    square = square_controls()
    return make_scenario(starts, {"a": square, "b": [(0.8, 0.35)] * len(square)})


@pytest.fixture
def noisy_odometry() -> np.ndarray:
    """Per-step odometry sigmas (dx_m, dy_m, dtheta_rad) at 10 Hz."""
    return np.array([0.01, 0.005, 0.005])


@pytest.fixture
def data_dir() -> Path:
    return Path(os.environ.get("GPC_DATA_DIR", REPO_ROOT / "../shared/data")).resolve()
