"""The `gpc` CLI as a user runs it: a real subprocess on real files."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gpc_server.trajectory import read_tum

GPC = [sys.executable, "-m", "gpc_server.cli"]


def gpc(*args: str, cwd: Path, ok: bool = True) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run([*GPC, *args], cwd=cwd, capture_output=True, text=True, timeout=300)
    if ok:
        assert proc.returncode == 0, proc.stderr
    return proc


@pytest.fixture(scope="module")
def run_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("cli")
    gpc("sim", "--agents", "3", "--steps", "80", "--seed", "1", "--out", "run.gpclog", cwd=d)
    return d / "run.gpclog"


def test_help_shows_worked_examples(tmp_path: Path) -> None:
    out = gpc("--help", cwd=tmp_path).stdout
    assert "gpc sim --world indoor" in out and "gpc replay" in out


def test_sim_twice_with_the_same_arguments_writes_identical_files(tmp_path: Path) -> None:
    args = [
        "sim",
        "--world",
        "mixed",
        "--agents",
        "2",
        "--steps",
        "30",
        "--sensor",
        "radio",
        "--seed",
        "4",
    ]
    gpc(*args, "--out", "a.gpclog", cwd=tmp_path)
    gpc(*args, "--out", "b.gpclog", cwd=tmp_path)
    assert (tmp_path / "a.gpclog").read_bytes() == (tmp_path / "b.gpclog").read_bytes()


def test_replay_json_has_the_contract_keys(run_file: Path) -> None:
    m = json.loads(
        gpc(
            "replay", str(run_file), "--method", "dead-reckoning", "--json", cwd=run_file.parent
        ).stdout
    )
    for key in (
        "rmse_m",
        "nees_mean",
        "anees_bounds_95",
        "inside_7815_frac",
        "n_poses",
        "wall_s",
        "per_agent",
    ):
        assert key in m
    assert m["n_poses"] == 3 * 81
    assert set(m["per_agent"]) == {"a0", "a1", "a2"}
    assert set(m["per_agent"]["a0"]) >= {"rmse_m", "nees_mean", "inside_7815_frac", "n_poses"}


def test_rmse_in_json_equals_rmse_recomputed_from_the_tum_files(run_file: Path) -> None:
    out = run_file.parent / "res"
    m = json.loads(
        gpc("replay", str(run_file), "--json", "--out", str(out), cwd=run_file.parent).stdout
    )
    sq = []
    for est_file in sorted(out.glob("a?.tum")):
        est, gt = read_tum(est_file), read_tum(out / f"{est_file.stem}.gt.tum")
        np.testing.assert_array_equal(est.stamps_s, gt.stamps_s)
        sq.append(((est.xyt[:, :2] - gt.xyt[:, :2]) ** 2).sum(axis=1))
    assert len(sq) == 3
    assert np.sqrt(np.concatenate(sq).mean()) == pytest.approx(m["rmse_m"], rel=1e-9)
    assert json.loads((out / "metrics.json").read_text())["rmse_m"] == m["rmse_m"]
    assert "sim:" in (out / "config.yaml").read_text()


def test_replay_from_the_dataset_registry(tmp_path: Path) -> None:
    m = json.loads(
        gpc(
            "replay", "--dataset", "sim:agents=2,steps=20,world=outdoor", "--json", cwd=tmp_path
        ).stdout
    )
    assert m["n_poses"] == 2 * 21


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["replay", "missing.gpclog"], "does not exist"),
        (["replay", "--dataset", "nope"], "unknown dataset"),
        (["replay", "--dataset", "sim:agents=2,steps=5", "--method", "magic"], "unknown method"),
        (["sim", "--out", "x.gpclog", "--world", "moon"], "world"),
    ],
)
def test_bad_input_exits_2_with_a_message(tmp_path: Path, args: list[str], message: str) -> None:
    proc = gpc(*args, cwd=tmp_path, ok=False)
    assert proc.returncode == 2
    assert message in proc.stderr


def test_config_dump_shows_env_overrides(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GPC_SIM__AGENTS", "8")
    out = gpc("config", "dump", cwd=tmp_path).stdout
    assert "agents: 8" in out and "graph:" in out and "eval:" in out


@pytest.mark.slow  # 58 s of CPU (102 s here beside two bench processes): 1200 packets, gpc
def test_gpc_replay_merges_a_fleet_where_no_agent_knows_its_start(tmp_path: Path) -> None:
    """Issue 4's command on a run whose four agents all start in unknown frames: the first agent's
    start becomes the world (`fusion.world_anchor`), the other three merge into it, and the
    metrics score them against the truth seen from a0's true start (`truth_in_world_of`)."""
    spec = "sim:agents=4,steps=300,known_start=none,seed=1001"
    m = json.loads(
        gpc("replay", "--dataset", spec, "--method", "gpc", "--json", cwd=tmp_path).stdout
    )
    assert m["stats"]["world_anchor"] == {"agent": "a0", "stamp_s": 0.0}
    assert m["stats"]["merge_state"] == dict.fromkeys(("a0", "a1", "a2", "a3"), "merged")
    assert m["n_poses_own_frame"] == 0
    per_agent = {a: v["rmse_m"] for a, v in m["per_agent"].items()}
    assert all(v < 0.2 for v in per_agent.values()), per_agent


def test_bad_option_values_name_the_option(tmp_path: Path, run_file: Path) -> None:
    proc = gpc("bench", "fleet", "--seeds", "abc", "--json", cwd=tmp_path, ok=False)
    assert proc.returncode == 2 and "--seeds 'abc'" in proc.stderr, proc.stderr
    proc = gpc(
        "push",
        str(run_file),
        "--server",
        "http://127.0.0.1:9",
        "--fleet",
        "f",
        "--token",
        "t",
        "--rate",
        "-5",
        cwd=tmp_path,
        ok=False,
    )
    assert proc.returncode == 2 and "--rate" in proc.stderr, proc.stderr
    # a real log that is not there, or not a CARMEN log, is refused before the simulated pairs
    # run (they took minutes before the refusal came)
    for real, said in (("nosuch", "nosuch/"), ("mrclam:1", "carmen:NAME")):
        proc = gpc("bench", "frontend", "--real", real, "--json", cwd=tmp_path, ok=False)
        assert proc.returncode == 2 and said in proc.stderr, proc.stderr
        assert "simulated pairs done" not in proc.stderr
