"""`gpc train --quick`: a checkpoint that carries config and metrics and loads weights-only."""

from __future__ import annotations

import json

import torch
from typer.testing import CliRunner

from frontend_model.train import load_checkpoint
from gpc_server.cli import app


def test_gpc_train_quick_writes_a_loadable_checkpoint(tmp_path):
    out = tmp_path / "quick.pt"
    result = CliRunner().invoke(
        app, ["train", "--quick", "--out", str(out), "--threads", "1", "--json"]
    )
    assert result.exit_code == 0, result.output
    metrics = json.loads(result.output[result.output.index("{") :])
    assert {"final_loss", "val_yaw_err_median_deg", "val_place_threshold"} <= set(metrics)
    payload = torch.load(out, weights_only=True)
    assert payload["config"]["place_threshold"] == metrics["val_place_threshold"]
    model, _ = load_checkpoint(out)
    assert model.config.num_latents == 90
