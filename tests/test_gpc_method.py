"""The full `gpc` method on a fleet with unknown start frames.

Regressions: iSAM2 used to stop with IndeterminateLinearSystem after merges whose inter-agent
factors were all down-weighted; and on this very run the front-end used to merge on a wrong,
self-consistent hypothesis from repeated rooms (RMSE 0.46 m), before matches had to be
verified against time and ranges (`gpc_server/frontend/verification.py`)."""

from __future__ import annotations

import numpy as np
import pytest

from gpc_server.config import GPCConfig
from gpc_server.datasets import load_dataset
from gpc_server.methods import run_method
from gpc_server.metrics import rmse_m


@pytest.mark.slow  # about 10-17 s: a 1200-packet replay with the learned front-end
def test_gpc_merges_four_unknown_frames_on_true_hypotheses_only() -> None:
    cfg = GPCConfig()
    run = load_dataset("sim:agents=4,steps=300,known_start=first,seed=1001", cfg)
    res = run_method("gpc", run, cfg)
    truth = run.truth_trajectories()
    assert set(res.estimates) == set(truth)
    for agent, traj in res.estimates.items():
        np.testing.assert_array_equal(traj.stamps_s, truth[agent].stamps_s)
        assert np.all(np.isfinite(traj.xyt))
    assert set(res.stats["merge_state"].values()) == {"merged"}
    per_agent = rmse_m(res.estimates, truth).per_agent_m
    assert all(v is not None and v < 0.2 for v in per_agent.values()), per_agent
    fe = res.stats["frontend"]
    assert fe["verify_verified"] >= 1 and fe["emitted"] >= 3
    # per agent pair, the same counts: they add up to the fleet's
    pairs = fe["pairs"]
    assert sum(p.get("calibrations", 0) for p in pairs.values()) == fe["calibrations"]
    assert sum(p.get("verify_verified", 0) for p in pairs.values()) == fe["verify_verified"]
    assert all(a < b for a, b in (k.split("-") for k in pairs))
