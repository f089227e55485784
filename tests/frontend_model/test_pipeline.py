"""GPCFrontEnd, the graph hook: relative poses between agents from their scans, none for radio."""

from __future__ import annotations

import numpy as np
import pytest

from api.schemas import AgentSpec, RadioParams, Scan
from gpc_server.config import GPCConfig
from gpc_server.frontend.evaluation import pose_errors
from gpc_server.frontend.pipeline import GPCFrontEnd
from gpc_server.frontend.training_data import BENCH_SEEDS, sample_pairs, simulate_keyframes


@pytest.fixture(scope="module")
def overlapping_pairs():
    kf = simulate_keyframes("indoor", "lidar2d", BENCH_SEEDS.start + 600, agents=4, steps=300)
    return sample_pairs(kf, np.random.default_rng(1), positives=4)


def test_overlapping_keyframes_of_two_agents_give_true_relative_poses(overlapping_pairs):
    p = overlapping_pairs
    spec_a = AgentSpec(agent_id="a", sensor=p.sensor)
    spec_b = AgentSpec(agent_id="b", sensor=p.sensor)
    emitted, truths = [], []
    for i in range(len(p.overlap)):
        fe = GPCFrontEnd(GPCConfig())
        assert fe.observe("a", 0.0, Scan(kind="lidar2d", ranges_m=p.scans_a[i]), spec_a) == []
        out = fe.observe("b", 0.0, Scan(kind="lidar2d", ranges_m=p.scans_b[i]), spec_b)
        assert len(out) <= fe.settings.top_k
        for m in out:
            assert (m.agent_a, m.agent_b) == ("a", "b") and 0 <= m.confidence <= 1
            assert np.all(np.linalg.eigvalsh(m.cov_xyt) > 0)
            emitted.append(m.T_a_b_xyt)
            truths.append(p.T_a_b[i])
    assert len(emitted) >= 2
    trans, yaw = pose_errors(np.array(emitted), np.array(truths))
    # a symmetric corridor can give a 180-degree flip that ICP accepts (left to the graph's gate)
    assert np.mean((trans < 0.25) & (yaw < 2.0)) >= 0.75


def test_radio_agents_get_no_body_frame_factors():
    radio = RadioParams(beacon_ids=["b0", "b1"], beacon_xy_m=[(0.0, 0.0), (5.0, 0.0)])
    fe = GPCFrontEnd(GPCConfig())
    spec = AgentSpec(agent_id="a", sensor=radio)
    scan = Scan(kind="radio", rssi_dbm=np.array([-50.0, -60.0], dtype=np.float32))
    assert fe.observe("a", 0.0, scan, spec) == []
