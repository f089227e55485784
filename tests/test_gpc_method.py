"""The full `gpc` method on a fleet with unknown start frames (regression: iSAM2 used to stop
with IndeterminateLinearSystem after merges whose inter-agent factors were all down-weighted)."""

from __future__ import annotations

import numpy as np

from gpc_server.config import GPCConfig
from gpc_server.datasets import load_dataset
from gpc_server.methods import run_method


def test_gpc_runs_through_merges_of_four_unknown_frames() -> None:
    cfg = GPCConfig()
    run = load_dataset("sim:agents=4,steps=300,known_start=first,seed=1001", cfg)
    res = run_method("gpc", run, cfg)
    truth = run.truth_trajectories()
    assert set(res.estimates) == set(truth)
    for agent, traj in res.estimates.items():
        np.testing.assert_array_equal(traj.stamps_s, truth[agent].stamps_s)
        assert np.all(np.isfinite(traj.xyt))
    assert res.stats["counts"]["merges"] >= 1
