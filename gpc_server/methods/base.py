"""What every localization method takes and returns."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from gpc_server.config import GPCConfig
from gpc_server.runlog import RunLog
from gpc_server.trajectory import Trajectory


@dataclass
class MethodResult:
    """Per-agent estimates (one pose per packet stamp) and method-specific statistics."""

    estimates: dict[str, Trajectory]
    stats: dict[str, Any] = field(default_factory=dict)


Method = Callable[[RunLog, GPCConfig], MethodResult]


def agent_frame(agent_id: str) -> str:
    """The name of an agent's own start frame, used until it is merged into the world frame."""
    return f"agent:{agent_id}"
