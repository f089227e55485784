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
    res = crash_trial(
        run, tmp_path / "store", kills=5, seed=1, batch=6, method=graph_method, timeout_s=120
    )
    assert res.kills == 5
    assert res.lost_acked == 0
    assert res.missing_stamps == 0
    assert res.acked == len(run.packets)
    assert res.max_diff_m <= 1e-6, res.to_json()
