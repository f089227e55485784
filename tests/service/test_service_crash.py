"""SIGKILL the server at random moments while a client streams packets: after each restart
every acknowledged packet is still there, and the final estimates equal an uninterrupted run."""

from __future__ import annotations

from pathlib import Path

import pytest

from api.loadtest import crash_trial
from gpc_server.config import SimConfig
from gpc_server.sim import simulate


@pytest.mark.slow
def test_five_sigkills_lose_no_acknowledged_packet_and_change_no_estimate(
    tmp_path: Path, graph_method: str
) -> None:
    run = simulate(SimConfig(agents=3, steps=120, seed=8, threads=1))
    # timeout_s only stops a hung trial; it is no speed claim (`gpc bench crash` times restarts).
    # Each restart is a fresh `gpc serve` (5-8 s of imports here, more under load): CI's run at
    # 2cc3d40 spent over 120 s on this one with a second worker busy.
    res = crash_trial(
        run, tmp_path / "store", kills=5, seed=1, batch=6, method=graph_method, timeout_s=480
    )
    assert res.kills == 5
    assert res.lost_acked == 0
    assert res.missing_stamps == 0
    assert res.acked == len(run.packets)
    assert res.max_diff_m <= 1e-6, res.to_json()
