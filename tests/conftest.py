"""Shared fixtures: tiny, named, seeded."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from gpc_server.config import GPCConfig, SimConfig
from gpc_server.runlog import RunLog
from gpc_server.sim import simulate

REPO_ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """The real datasets: GPC_DATA_DIR, default ../shared/data beside the repo."""
    return Path(os.environ.get("GPC_DATA_DIR", REPO_ROOT.parent / "shared" / "data"))


@pytest.fixture
def tiny_sim_config() -> SimConfig:
    return SimConfig(agents=3, steps=40, seed=7, threads=1)


@pytest.fixture(scope="session")
def three_agent_indoor_run() -> RunLog:
    """3 agents, 60 steps of lidar2d indoors: small enough for every CLI and I/O test."""
    return simulate(SimConfig(agents=3, steps=60, seed=11, threads=1))


@pytest.fixture
def default_config() -> GPCConfig:
    return GPCConfig()
