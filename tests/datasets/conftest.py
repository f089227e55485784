"""Fixtures of the real-data loader tests: the data directory and a config that reads it."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from gpc_server.config import GPCConfig

REPO_ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def data_cfg() -> GPCConfig:
    """The default config with `data_dir` at GPC_DATA_DIR, default ../shared/data."""
    data_dir = Path(os.environ.get("GPC_DATA_DIR", REPO_ROOT.parent / "shared" / "data"))
    return GPCConfig(data_dir=data_dir)
