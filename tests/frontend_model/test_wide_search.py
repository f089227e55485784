"""The range ring search (`gpc_server/frontend/wide_search.py`): scans 6-12 m apart in the
outdoor world, far beyond the learned search's +-3 m, given the distance band the ranges give."""

from __future__ import annotations

import numpy as np
import pytest

from frontend_model.scan_context import points_of
from gpc_server.frontend.evaluation import pose_errors
from gpc_server.frontend.icp import planar
from gpc_server.frontend.settings import RingSearchSettings
from gpc_server.frontend.training_data import BENCH_SEEDS, relative_poses, simulate_keyframes
from gpc_server.frontend.wide_search import ring_hypotheses, ring_search
from gpc_server.sim.sensors import walls_crossed


@pytest.fixture(scope="module")
def far_pairs():
    kf = simulate_keyframes("outdoor", "lidar2d", BENCH_SEEDS.start + 700, agents=8, steps=200)
    xy = kf.T_world_sensor[:, :2]
    i, j = np.triu_indices(len(xy), k=1)
    dist = np.linalg.norm(xy[i] - xy[j], axis=1)
    pick = np.flatnonzero((kf.agent_ids[i] != kf.agent_ids[j]) & (dist > 6) & (dist < 12))
    pick = pick[walls_crossed(kf.world, xy[i[pick]], xy[j[pick]]) == 0]
    pick = np.random.default_rng(0).permutation(pick)[:10]
    return kf, i[pick], j[pick]


def test_ring_hypotheses_lie_on_the_band():
    s = RingSearchSettings()
    moves = ring_hypotheses(9.0, 11.0, s)
    r = np.hypot(moves[:, 0], moves[:, 1])
    assert r.min() == pytest.approx(9.0) and r.max() == pytest.approx(11.0)
    # bearings along the outer ring no farther apart than the arc step
    outer = np.sort(np.arctan2(moves[r > 10.9, 1], moves[r > 10.9, 0]))
    assert np.max(np.diff(outer)) * 11.0 <= s.arc_step_m + 1e-9


def test_ring_search_finds_far_outdoor_poses_from_the_range_band(far_pairs):
    kf, ia, ib = far_pairs
    assert len(ia) == 10
    est, truth = [], []
    for a, b in zip(ia, ib, strict=True):
        T = relative_poses(kf.T_world_sensor[a][None], kf.T_world_sensor[b][None])[0]
        r = float(np.hypot(*T[:2]))
        pa = planar(points_of(kf.scans[a], kf.sensor))
        m = ring_search(pa, planar(points_of(kf.scans[b], kf.sensor)), r - 0.5, r + 0.5)
        if m is not None:
            assert 0 <= m.overlap <= 1 and np.all(np.linalg.eigvalsh(m.cov_xyt) > 0)
            est.append(m.T_a_b)
            truth.append(T)
    trans, yaw = pose_errors(np.array(est), np.array(truth))
    correct = int(np.sum((trans < 0.25) & (yaw < 2.0)))
    assert correct >= 7, (correct, trans, yaw)


def test_ring_search_needs_points():
    few = np.zeros((5, 2))
    assert ring_search(few, few, 5.0, 6.0) is None


def test_box_search_around_a_prior_off_by_a_metre_and_8_degrees_finds_the_pose(far_pairs):
    """What refines a range-only frame alignment: the graph's estimate of the pair, off by about
    what such alignments were (0.3-1.6 m), searched in a box around it."""
    kf, ia, ib = far_pairs
    est, truth = [], []
    for a, b in zip(ia, ib, strict=True):
        T = relative_poses(kf.T_world_sensor[a][None], kf.T_world_sensor[b][None])[0]
        prior = T + np.array([1.2, -0.8, np.radians(8.0)])
        pa = planar(points_of(kf.scans[a], kf.sensor))
        pb = planar(points_of(kf.scans[b], kf.sensor))
        m = ring_search(pa, pb, 0.0, 0.0, around=(prior, 2.0, np.radians(20.0)))
        if m is not None:
            est.append(m.T_a_b)
            truth.append(T)
    trans, yaw = pose_errors(np.array(est), np.array(truth))
    assert int(np.sum((trans < 0.25) & (yaw < 2.0))) >= 8, (trans, yaw)
