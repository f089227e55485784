"""Scan Context baseline: invariances of the descriptor and ring key, yaw from the column shift."""

from __future__ import annotations

import numpy as np
import pytest
from synthetic_scans import lidar2d_scan, lidar3d_scan, random_room

from frontend_model import scan_context as sc

CFG = sc.ScanContextConfig()


@pytest.mark.parametrize("k", [0, 7, 31, 59])
def test_rotation_by_whole_sectors_is_a_column_shift_with_zero_distance(k, room, lidar2d_params):
    yaw = k * 2 * np.pi / CFG.sectors
    a = sc.describe_scan(
        lidar2d_scan(room, np.array([0.2, 0.1, 0.0]), lidar2d_params), lidar2d_params, CFG
    )
    pts = sc.points_of(
        lidar2d_scan(room, np.array([0.2, 0.1, 0.0]), lidar2d_params), lidar2d_params
    )
    c, s = np.cos(-yaw), np.sin(-yaw)
    rotated = pts @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T  # the same scan seen at +yaw
    b = sc.describe(rotated, CFG, mount_height_m=None)
    np.testing.assert_allclose(sc.ring_key(a), sc.ring_key(b), atol=0.1)
    T, d = sc.relative_pose(a, b)
    assert d == pytest.approx(0.0, abs=1e-2)  # beams on sector edges may round either way
    assert np.cos(T[2] - yaw) == pytest.approx(1.0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_yaw_of_a_rotated_sensor_is_recovered_within_a_sector(seed, lidar2d_params):
    rng = np.random.default_rng(seed)
    room = random_room(rng)
    pa = np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)])
    pb = pa + np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)])
    a = sc.describe_scan(lidar2d_scan(room, pa, lidar2d_params), lidar2d_params, CFG)
    b = sc.describe_scan(lidar2d_scan(room, pb, lidar2d_params), lidar2d_params, CFG)
    T, _ = sc.relative_pose(a, b)
    err = np.degrees(abs((T[2] - (pb[2] - pa[2]) + np.pi) % (2 * np.pi) - np.pi))
    assert err <= 360 / CFG.sectors


def test_index_retrieves_the_same_room_and_3d_heights(lidar2d_params, lidar3d_params):
    rng = np.random.default_rng(4)
    rooms = [random_room(rng) for _ in range(4)]
    db = [
        sc.describe_scan(lidar2d_scan(r, np.zeros(3), lidar2d_params), lidar2d_params, CFG)
        for r in rooms
    ]
    index = sc.ScanContextIndex(db, CFG)
    q = sc.describe_scan(
        lidar2d_scan(rooms[2], np.array([0.2, -0.1, 1.0]), lidar2d_params), lidar2d_params, CFG
    )
    best, d, yaw = index.query(q)
    assert best == 2 and d < 0.5
    d3 = sc.describe_scan(lidar3d_scan(rooms[0], np.zeros(3), lidar3d_params), lidar3d_params, CFG)
    assert d3.shape == (CFG.rings, CFG.sectors) and 0 < d3.max() <= 3.0 + 1e-6
