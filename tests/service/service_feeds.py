"""Helpers shared by the snapshot and journal tests (a uniquely named module, not conftest)."""

from __future__ import annotations

from typing import Any

from gpc_server.config import GPCConfig
from gpc_server.methods import make_estimator
from gpc_server.runlog import RunLog


def fed(method: str, run: RunLog, n: int) -> Any:
    """A fresh estimator of `method` with the run's agents, fed its first `n` packets."""
    est = make_estimator(method, run.header.meta, GPCConfig())
    for spec in run.header.agents:
        est.add_agent(spec)
    for p in run.packets[:n]:
        est.ingest(p)
    return est
