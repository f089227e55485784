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


def test_gpc_train_variant_trains_the_cnn_encoder(tmp_path):
    out = tmp_path / "cnn.pt"
    args = ["train", "--quick", "--variant", "no_perceiver", "--out", str(out), "--threads", "1"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    model, payload = load_checkpoint(out)
    assert payload["config"]["variant"] == "no_perceiver"
    assert type(model.encoder).__name__ == "RingCNN"


def test_gpc_train_rejects_an_unknown_variant(tmp_path):
    args = ["train", "--quick", "--variant", "bogus", "--out", str(tmp_path / "x.pt")]
    result = CliRunner().invoke(app, args)
    assert result.exit_code != 0
    assert "no_perceiver" in result.output and not (tmp_path / "x.pt").exists()


def test_gpc_train_adapt_fine_tunes_on_the_intel_log_and_names_it(tmp_path):
    out = tmp_path / "adapted.pt"
    args = ["train", "--adapt", "carmen:intel", "--quick", "--out", str(out), "--threads", "1"]
    result = CliRunner().invoke(app, args + ["--json"])
    assert result.exit_code == 0, result.output
    metrics = json.loads(result.output[result.output.index("{") :])
    assert {"final_loss", "val_yaw_err_median_deg"} <= set(metrics)
    payload = torch.load(out, weights_only=True)
    prov = payload["provenance"]
    assert prov["adapted_on"] == "carmen:intel" and prov["real_pairs"] > 0
    assert prov["until_index"] == int(0.6 * 13630)  # the first 60 % of the log's scans
    # the temperature stays at the end of the main training's
    assert payload["config"]["gumbel_tau_start"] == payload["config"]["gumbel_tau_end"]


def test_gpc_train_adapt_wants_a_carmen_log(tmp_path):
    args = ["train", "--adapt", "sim:agents=3", "--quick", "--out", str(tmp_path / "x.pt")]
    result = CliRunner().invoke(app, args)
    assert result.exit_code != 0
    assert "carmen:NAME" in result.output and not (tmp_path / "x.pt").exists()


def test_gpc_train_adapt_refuses_a_variant(tmp_path):
    args = ["train", "--adapt", "carmen:intel", "--variant", "no_gumbel", "--quick"]
    result = CliRunner().invoke(app, args + ["--out", str(tmp_path / "x.pt")])
    assert result.exit_code != 0
    assert "drop --variant" in result.output and not (tmp_path / "x.pt").exists()
