"""The Fig. 3 sweep runs each distinct alpha once (all-0.2 is a point of every curve) and on
the front-end experiments' episode length."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import yaml
from typer.testing import CliRunner

from gpc_server.cli import app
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


def test_grid_option_reduces_the_sweep_and_is_recorded(tmp_path: Path) -> None:
    cfg = tmp_path / "eval.yaml"
    cfg.write_text(
        yaml.safe_dump({"eval": {"quick_agents": 2, "quick_steps": 20, "sensors": ["radio"]}})
    )
    args = ["eval", "estimator-params", "--quick", "--config", str(cfg), "--out", str(tmp_path)]
    res = CliRunner().invoke(app, [*args, "--grid", "0.5,1"])
    assert res.exit_code == 0, res.output
    metrics = json.loads((tmp_path / "estimator-params" / "metrics.json").read_text())
    assert metrics["plan"]["grid"] == [0.5, 1.0]
    assert all(c["values"] == [0.5, 1.0] for c in metrics["curves"])


@pytest.mark.parametrize("grid", ["0.5,x", "0,1.5", ","])
def test_bad_grid_is_a_clear_error(grid: str, tmp_path: Path) -> None:
    res = CliRunner().invoke(
        app, ["eval", "gestalt-weights", "--grid", grid, "--out", str(tmp_path)]
    )
    assert res.exit_code == 2
    assert "--grid" in res.output
