"""The crash test with rebases and estimator snapshots in play: SIGKILL `gpc serve` while a
client streams an `odom-range-icp` fleet, with the graph rebasing every 15 factors and the
server snapshotting every 40 events, so that restarts load rebased snapshots and replay only
the journal and events after them. The server and the uninterrupted in-process `gpc replay`
read the same configuration (the environment), so they rebase at the same points."""

from __future__ import annotations

from pathlib import Path

import pytest

from api.loadtest import crash_trial
from gpc_server.config import GPCConfig, SimConfig
from gpc_server.sim import simulate


@pytest.mark.slow
def test_sigkills_of_a_rebasing_fleet_lose_nothing_and_end_at_the_uninterrupted_estimates(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, graph_method: str
) -> None:
    monkeypatch.setenv("GPC_GRAPH__REBASE_EVERY_FACTORS", "15")
    monkeypatch.setenv("GPC_SERVER__SNAPSHOT_EVERY", "40")
    assert GPCConfig().graph.rebase_every_factors == 15  # the replay below rebases too
    run = simulate(SimConfig(agents=3, steps=120, seed=8, threads=1))
    # timeout_s only stops a hung trial; it is no speed claim (`gpc bench crash` times restarts).
    # Each restart is a fresh `gpc serve` (5-8 s of imports here, more under load): CI's run at
    # 2cc3d40 spent over 120 s on this one with a second worker busy.
    res = crash_trial(
        run, tmp_path / "store", kills=5, seed=2, batch=6, method=graph_method, timeout_s=480
    )
    assert res.kills == 5
    assert res.lost_acked == 0
    assert res.missing_stamps == 0
    assert res.acked == len(run.packets)
    assert res.max_diff_m <= 1e-6, res.to_json()
