"""Replay a run through a method and score it: the path shared by `gpc replay`, the batch API
and the demo. `replay` computes; `save_replay` writes a self-describing result folder."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gpc_server.config import GPCConfig, dump_config
from gpc_server.methods import MethodResult, run_method
from gpc_server.metrics import FleetMetrics, evaluate, truth_in_world_of, world_anchor_of
from gpc_server.runlog import RunLog
from gpc_server.trajectory import Trajectory, write_tum


@dataclass
class ReplayResult:
    method: str
    result: MethodResult
    truth: dict[str, Trajectory]
    metrics: FleetMetrics | None
    wall_s: float

    def to_json(self) -> dict[str, Any]:
        """Metrics as one JSON object (None-valued metrics where the run has no ground truth)."""
        out: dict[str, Any] = {"method": self.method, "wall_s": round(self.wall_s, 6)}
        if self.metrics is not None:
            out.update(self.metrics.to_json())
        else:
            out.update(
                {
                    "rmse_m": None,
                    "nees_mean": None,
                    "anees_bounds_95": None,
                    "inside_7815_frac": None,
                    "n_poses": 0,
                    "per_agent": {},
                }
            )
        out["stats"] = self.result.stats
        return out


def replay(run: RunLog, method: str, cfg: GPCConfig) -> ReplayResult:
    """Run `method` on `run` (packets in arrival order) and score it against the ground truth."""
    t0 = time.perf_counter()
    result = run_method(method, run, cfg)
    wall_s = time.perf_counter() - t0
    # in the estimate's world frame: its first agent's start where no agent knew its own
    truth = truth_in_world_of(run.truth_trajectories(), world_anchor_of(result.stats))
    metrics = (
        evaluate(
            result.estimates, truth, alignment=cfg.eval.alignment, rpe_delta_m=cfg.eval.rpe_delta_m
        )
        if truth
        else None
    )
    return ReplayResult(method=method, result=result, truth=truth, metrics=metrics, wall_s=wall_s)


def save_replay(res: ReplayResult, out_dir: str | Path, cfg: GPCConfig) -> Path:
    """Write `<agent>.tum`, `<agent>.gt.tum`, `metrics.json` and `config.yaml` into out_dir."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for agent, traj in res.result.estimates.items():
        write_tum(out / f"{agent}.tum", traj)
    for agent, traj in res.truth.items():
        write_tum(out / f"{agent}.gt.tum", traj)
    (out / "metrics.json").write_text(json.dumps(res.to_json(), indent=2) + "\n")
    (out / "config.yaml").write_text(dump_config(cfg))
    return out
