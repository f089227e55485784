"""`gpc eval`: the quick run writes a self-describing folder; unregistered methods become
"not available" rows; communication is counted from real bytes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from gpc_server.cli import app
from gpc_server.config import GPCConfig, SimConfig
from gpc_server.evaluation.experiments import EvalPlan, ablation
from gpc_server.evaluation.runner import NOT_REGISTERED, uplink_bytes_per_agent
from gpc_server.methods import METHODS
from gpc_server.service.wire import encode_packet
from gpc_server.sim import simulate


@pytest.fixture
def tiny_eval_config(tmp_path: Path) -> Path:
    path = tmp_path / "eval.yaml"
    path.write_text(
        yaml.safe_dump({"eval": {"quick_agents": 2, "quick_steps": 20, "sensors": ["radio"]}})
    )
    return path


def test_quick_table1_writes_a_self_describing_folder(
    tmp_path: Path, tiny_eval_config: Path
) -> None:
    out = tmp_path / "eval"
    res = CliRunner().invoke(
        app, ["eval", "table1", "--quick", "--out", str(out), "--config", str(tiny_eval_config)]
    )
    assert res.exit_code == 0, res.output
    folder = out / "table1"
    assert {"config.yaml", "metrics.json", "table1.md", "table2.md", "table1.png"} <= {
        p.name for p in folder.iterdir()
    }
    # every method's estimate and the truth of every episode, as TUM files
    (episode,) = (folder / "trajectories").iterdir()
    tum = {p.parent.name for p in episode.rglob("*.tum")}
    assert {"truth", "uwb-cl", "gpc"} <= tum
    first = next((episode / "truth").glob("*.tum")).read_text().splitlines()[0].split()
    assert len(first) == 8  # timestamp x y z qx qy qz qw
    metrics = json.loads((folder / "metrics.json").read_text())
    rows = {(m["method"], m["sensor"]): m for m in metrics["methods"]}
    uwb = rows[("uwb-cl", "radio")]
    assert uwb["status"] == "ok" and uwb["mean"]["rmse_m"] > 0
    assert uwb["mean"]["comm_mb_per_agent"] > 0 and uwb["std"]["rmse_m"] == 0.0
    assert "| radio | UWB-CL |" in (folder / "table1.md").read_text()


def test_unregistered_methods_are_rows_not_failures(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delitem(METHODS, "gpc-no-gumbel", raising=False)
    cfg = GPCConfig(eval={"quick_agents": 2, "quick_steps": 5, "sensors": ["radio"]})
    res = ablation(cfg, EvalPlan.of(cfg, 1, quick=True))
    assert res.summaries[("gpc-no-gumbel", "radio")].status == NOT_REGISTERED
    assert NOT_REGISTERED in res.tables["table3"]


def test_communication_counts_the_serialised_packets() -> None:
    run = simulate(SimConfig(agents=2, steps=5, seed=1, threads=1))
    full = sum(len(encode_packet(p)) for p in run.packets) / 2
    assert uplink_bytes_per_agent(run, "ccm-slam") == full
    assert uplink_bytes_per_agent(run, "uwb-cl") < full / 10  # no scans sent
    # odom-range reads the lidar2d scans when its odometry comes from them (the default)
    wheels = GPCConfig(fusion={"odometry_source": "wheel"})
    assert uplink_bytes_per_agent(run, "odom-range") == full
    assert uplink_bytes_per_agent(run, "odom-range", wheels) < full / 10


def test_quick_all_runs_every_experiment_and_every_row(tmp_path: Path) -> None:
    cfg = tmp_path / "eval.yaml"
    cfg.write_text(
        yaml.safe_dump({"eval": {"quick_agents": 2, "quick_steps": 30, "sensors": ["lidar2d"]}})
    )
    out = tmp_path / "eval"
    res = CliRunner().invoke(
        app, ["eval", "all", "--quick", "--out", str(out), "--config", str(cfg), "--json"]
    )
    assert res.exit_code == 0, res.output
    folders = {Path(f).name for f in json.loads(res.output)["folders"]}
    assert folders == {
        "tables1-2",
        "ablation",
        "gestalt-weights",
        "estimator-params",
        "qualitative",
    }
    for folder in folders:
        metrics = json.loads((out / folder / "metrics.json").read_text())
        bad = [m for m in metrics["methods"] if m["status"] != "ok"]
        bad += [c for c in metrics["curves"] if c["status"] != "ok"]
        assert not bad, bad
        assert metrics["wall_s"] > 0  # each experiment is timed and saved as it ends
        assert list((out / folder).glob("*.png")), f"{folder} has no figure"


def test_anova_of_identical_samples_is_one_not_nan() -> None:
    from gpc_server.evaluation.runner import MethodSummary, anova_p

    # per-episode RMSE of gpc = odom-range on radio (gpc eval table1 --runs 3): f_oneway -> nan
    vals = [
        0.05204345363326991,
        0.0511652717687163,
        0.06077284490273341,
        0.0857089926331317,
        0.10388773687908014,
        0.14053435246088508,
        0.0380813329668545,
        0.08811161904209033,
        0.10303486026992441,
    ]
    ref = MethodSummary("gpc", "radio", 9, {}, {}, per_episode={"rmse_m": vals})
    same = MethodSummary("odom-range", "radio", 9, {}, {}, per_episode={"rmse_m": list(vals)})
    assert anova_p(ref, same) == 1.0


def test_unknown_start_scores_merging_and_the_naive_world_read() -> None:
    from gpc_server.evaluation.runner import Episode, score_episode, simulate_episode

    cfg = GPCConfig()
    ep = Episode("indoor", "radio", 0, known_start="first")
    run = simulate_episode(ep, cfg, agents=3, steps=40)
    assert sum(t.frame == "world" for t in run.truth_trajectories().values()) == 3
    s = score_episode("dead-reckoning", run, ep, cfg)
    assert s.values["merged_frac"] == pytest.approx(1 / 3)  # cannot merge: the anchor only
    # the unmerged agents' own-frame poses read as world poses are metres off; the anchor is not
    assert s.values["rmse_all_m"] is not None and s.values["rmse_m"] is not None
    assert s.values["rmse_all_m"] > 5 * s.values["rmse_m"]
    assert s.values["frontend_calibrations"] is None  # no GPC front-end


@pytest.mark.slow
def test_ablation_on_unknown_starts_exercises_the_front_end() -> None:
    """With one anchored agent (eval.frontend_known_start=first, the default) the front-end
    searches pairs in every variant that has it; with known starts it would search none."""
    cfg = GPCConfig()
    assert cfg.eval.frontend_known_start == "first"
    plan = EvalPlan(1, 3, 120, ["indoor"], ["lidar2d"], [1.0], [1], ["Q"])
    res = ablation(cfg, plan)
    for method in ("gpc", "gpc-no-gestalt", "gpc-no-perceiver", "gpc-no-gumbel"):
        s = res.summaries[(method, "lidar2d")]
        assert s.status == "ok", s.status
        assert s.mean["frontend_calibrations"] > 0, method
        assert 1 / 3 <= s.mean["merged_frac"] <= 1
        assert s.mean["rmse_all_m"] is not None
    assert "| lidar2d | **GPC (Ours)** |" in res.tables["table3_merging"]
    assert any("known_start=first" in n for n in res.notes)
