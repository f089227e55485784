"""The method registry: every way GPC can localize a fleet, by name.

An explicit dict, not discovery: `gpc replay --method NAME` and the service look names up here.
Each entry builds an online `Estimator` (see `base.py`).
"""

from __future__ import annotations

from functools import partial

from api.errors import InputError
from gpc_server.config import GPCConfig
from gpc_server.frontend.pipeline import make_gpc_estimator
from gpc_server.methods import baselines
from gpc_server.methods.base import (
    AgentEstimate,
    Estimator,
    EstimatorFactory,
    MethodResult,
    run_estimator,
)
from gpc_server.methods.dead_reckoning import DeadReckoning
from gpc_server.methods.graph_method import GraphEstimator
from gpc_server.runlog import RunLog, RunMeta

METHODS: dict[str, EstimatorFactory] = {
    "dead-reckoning": DeadReckoning,
    "odom-range": partial(GraphEstimator, use_ranges=True),
    "odom-range-icp": partial(GraphEstimator, use_ranges=True, use_icp=True),
    "3dma-gnss-dcl": baselines.GnssDcl,
    "ms-ae-cl": baselines.MsAeCl,
    "si-lot": baselines.SiLot,
    "ccm-slam": baselines.ccm_slam,
    "uwb-cl": baselines.UwbCl,
    "cdc-cl": baselines.CdcCl,
    "vio-uwb-clsr": baselines.VioUwbClsr,
    "mas-rdi": baselines.MasRdi,
    "gpc": make_gpc_estimator,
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
