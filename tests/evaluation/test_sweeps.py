"""The Fig. 3 sweep runs each distinct alpha once (all-0.2 is a point of every curve) and on
the front-end experiments' episode length."""

from __future__ import annotations

from typing import Any

import pytest

from gpc_server.config import GPCConfig
from gpc_server.evaluation import experiments
from gpc_server.evaluation.experiments import EvalPlan, gestalt_weights
from gpc_server.evaluation.runner import MethodSummary


def test_gestalt_sweep_runs_each_alpha_once_on_frontend_steps(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    calls: list[tuple[tuple[float, ...], int | None]] = []

    def fake_point(cfg: GPCConfig, plan: EvalPlan, method: str, **kw: Any) -> MethodSummary:
        calls.append((tuple(cfg.model.alpha_init), kw.get("steps")))
        v = {"rmse_m": sum(cfg.model.alpha_init), "merged_frac": 1.0}
        return MethodSummary(method, "lidar2d", 1, v, {"rmse_m": 0.0})

    monkeypatch.setattr(experiments, "_sweep_point", fake_point)
    grid = [0.0, 0.2, 0.5]
    plan = EvalPlan(1, 6, 300, ["indoor"], ["lidar2d"], grid, list(range(5)), [], 600)
    res = gestalt_weights(GPCConfig(), plan)
    assert len(calls) == 5 * 3 - 4  # (0.2, ..., 0.2) once, not five times
    assert len(set(a for a, _ in calls)) == len(calls)
    assert {steps for _, steps in calls} == {600}
    assert len(res.curves) == 5
    for c in res.curves:  # each curve still has every grid point, the shared one included
        assert c.rmse_mean[1] == pytest.approx(1.0)
