"""The method registry: every way GPC can localize a fleet, by name.

An explicit dict, not discovery: `gpc replay --method NAME` and the service look names up here.
Each entry builds an online `Estimator` (see `base.py`).
"""

from __future__ import annotations

import importlib
from typing import Any

from api.errors import InputError
from gpc_server.config import GPCConfig
from gpc_server.methods.base import (
    AgentEstimate,
    Estimator,
    EstimatorFactory,
    MethodResult,
    run_estimator,
)
from gpc_server.runlog import RunLog, RunMeta


def _lazy(module: str, attr: str, **kwargs: Any) -> EstimatorFactory:
    """A factory that imports its method on first use, so that loading the registry (the server
    start, `gpc --help`) does not pull in open3d, gtsam or torch."""

    def factory(meta: RunMeta, cfg: GPCConfig) -> Estimator:
        return getattr(importlib.import_module(module), attr)(meta, cfg, **kwargs)

    return factory


_BASELINES = "gpc_server.methods.baselines"
_GRAPH = "gpc_server.methods.graph_method"
_ABLATIONS = "gpc_server.methods.ablations"

METHODS: dict[str, EstimatorFactory] = {
    "dead-reckoning": _lazy("gpc_server.methods.dead_reckoning", "DeadReckoning"),
    "odom-range": _lazy(_GRAPH, "GraphEstimator", use_ranges=True),
    "odom-range-icp": _lazy(_GRAPH, "GraphEstimator", use_ranges=True, use_icp=True),
    "laser-slam": _lazy(_GRAPH, "laser_slam"),
    "3dma-gnss-dcl": _lazy(_BASELINES, "GnssDcl"),
    "ms-ae-cl": _lazy(_BASELINES, "MsAeCl"),
    "si-lot": _lazy(_BASELINES, "SiLot"),
    "ccm-slam": _lazy(_BASELINES, "ccm_slam"),
    "uwb-cl": _lazy(_BASELINES, "UwbCl"),
    "cdc-cl": _lazy(_BASELINES, "CdcCl"),
    "vio-uwb-clsr": _lazy(_BASELINES, "VioUwbClsr"),
    "mas-rdi": _lazy(_BASELINES, "MasRdi"),
    "gpc": _lazy("gpc_server.frontend.pipeline", "make_gpc_estimator"),
    # the ablations of Tables 3-4 (sect. 5.4)
    "gpc-no-gestalt": _lazy(_ABLATIONS, "no_gestalt"),
    "gpc-no-perceiver": _lazy(_ABLATIONS, "no_perceiver"),
    "gpc-no-gumbel": _lazy(_ABLATIONS, "no_gumbel"),
    "gpc-no-map": _lazy(_ABLATIONS, "no_map"),
}


def make_estimator(name: str, meta: RunMeta, cfg: GPCConfig) -> Estimator:
    """A fresh estimator of the named method."""
    try:
        factory = METHODS[name]
    except KeyError:
        raise InputError(
            f"unknown method {name!r}: choose one of {', '.join(sorted(METHODS))}"
        ) from None
    return factory(meta, cfg)


def run_method(name: str, run: RunLog, cfg: GPCConfig) -> MethodResult:
    """Replay a whole run through the named method."""
    return run_estimator(make_estimator(name, run.header.meta, cfg), run)


__all__ = [
    "METHODS",
    "AgentEstimate",
    "Estimator",
    "MethodResult",
    "make_estimator",
    "run_method",
]
