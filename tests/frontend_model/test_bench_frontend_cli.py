"""`gpc bench frontend --json`: the keys issue 4 names, on a small run, the real log's held-out
part and the adapted weights beside the main ones."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from gpc_server.cli import app

POSE_KEYS = {"yaw_err_median_deg", "yaw_err_p95_deg", "trans_err_median_m", "icp_success_frac"}
REAL_KEYS = {"pairs", "success_frac", "trans_err_median_m", "yaw_err_median_deg"}


def _bench(*extra: str) -> dict:
    args = ["bench", "frontend", "--pairs", "2", "--real-pairs", "6", "--lidar3d-pairs", "0"]
    result = CliRunner().invoke(app, [*args, *extra, "--json"])
    assert result.exit_code == 0, result.output
    return json.loads(result.output[result.output.index("{") :])


def test_bench_frontend_json_carries_the_issue_keys_and_the_adapted_weights():
    out = _bench()
    for method in ("gpc", "scancontext"):
        assert {"precision", "recall"} | POSE_KEYS <= set(out[method])
    assert {"encode_scans_per_s", "pair_ms", "all_pairs_6_ms"} <= set(out["speed"])
    for section in ("real", "real_adapted"):
        real = out[section]
        assert set(real) >= REAL_KEYS and real["pairs"] == 6 and real["relations"] == 2984
        held = real["held_out"]
        assert set(held) >= REAL_KEYS and held["pairs"] == 6
        # the held-out part starts after the last scan the fine-tune used
        assert held["after_index"] == 8178 and 0 < held["relations"] < real["relations"]
    assert out["real_adapted"]["adapted_on"] == "carmen:intel"


def test_bench_frontend_skips_the_adapted_weights_when_asked():
    out = _bench("--adapted-weights", "none")
    assert out["real_adapted"] == {}
    assert out["real"]["held_out"]["after_index"] == 0  # no fine-tune: every relation held out
    assert out["real"]["held_out"]["relations"] == out["real"]["relations"]


def test_bench_frontend_names_the_weights_it_takes_when_given_another():
    result = CliRunner().invoke(app, ["bench", "frontend", "--weights", "nowhere.pt", "--json"])
    assert result.exit_code != 0
    assert "neither 'main', 'adapted' nor a checkpoint file" in result.output
