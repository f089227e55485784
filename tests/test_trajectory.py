"""Trajectory validation, TUM round trips in memory and on disk, and the evo bridge."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

from api.errors import InputError
from gpc_server import se2
from gpc_server.trajectory import Trajectory, read_tum, to_evo, write_tum


@pytest.fixture
def noisy_circle() -> Trajectory:
    """50 poses on a circle with seeded noise, large stamps, headings across +-pi."""
    rng = np.random.default_rng(7)
    n = 50
    stamps_s = 1.7e9 + np.cumsum(rng.uniform(0.05, 0.2, n))
    phase = np.linspace(0.0, 2 * np.pi, n)
    xyt = np.column_stack(
        [12.3 * np.cos(phase), -4.5 + 12.3 * np.sin(phase), se2.wrap_angle(phase + np.pi / 2)]
    )
    xyt += rng.normal(0.0, 1e-3, xyt.shape)
    cov = np.tile(np.diag([0.01, 0.02, 0.003]), (n, 1, 1))
    return Trajectory(stamps_s=stamps_s, xyt=xyt, cov_xyt=cov)


def assert_same_poses(a: Trajectory, b: Trajectory, atol: float = 1e-9) -> None:
    np.testing.assert_allclose(a.stamps_s, b.stamps_s, rtol=0, atol=atol)
    np.testing.assert_allclose(a.xyt[:, :2], b.xyt[:, :2], rtol=0, atol=atol)
    np.testing.assert_allclose(se2.wrap_angle(a.xyt[:, 2] - b.xyt[:, 2]), 0.0, atol=atol)


def test_tum_round_trip_in_memory(noisy_circle: Trajectory) -> None:
    buffer = io.StringIO()
    write_tum(buffer, noisy_circle)
    buffer.seek(0)
    back = read_tum(buffer)
    assert_same_poses(back, noisy_circle)
    assert back.cov_xyt is None
    assert back.frame == "world"


def test_tum_round_trip_on_disk(tmp_path: Path, noisy_circle: Trajectory) -> None:
    path = tmp_path / "agent_0.tum"
    write_tum(path, noisy_circle)
    first = path.read_text().splitlines()[0].split()
    assert len(first) == 8 and float(first[3]) == 0.0
    assert_same_poses(read_tum(str(path), frame="agent_0/odom"), noisy_circle)
    assert read_tum(path, frame="agent_0/odom").frame == "agent_0/odom"


def test_read_tum_skips_comments_and_takes_yaw_from_any_quaternion() -> None:
    # A yaw of 90 deg written as the negated (qw < 0) quaternion, which is the same rotation.
    text = "# stamp x y z qx qy qz qw\n\n0.5 1 2 0 0 0 -0.7071067811865476 -0.7071067811865476\n"
    traj = read_tum(io.StringIO(text))
    np.testing.assert_allclose(traj.xyt, [[1.0, 2.0, np.pi / 2]], atol=1e-12)


def test_read_tum_normalises_a_quaternion_that_is_not_unit() -> None:
    # 60 deg about z, scaled by 2 and by 1e-3: the rotation, and so the yaw, is the same (the
    # unit-norm formula 1 - 2 (qy^2 + qz^2) read the first as 106.1 deg, the second as 0)
    s, c = float(np.sin(np.pi / 6)), float(np.cos(np.pi / 6))
    text = f"0 0 0 0 0 0 {2 * s!r} {2 * c!r}\n1 0 0 0 0 0 {1e-3 * s!r} {1e-3 * c!r}\n"
    np.testing.assert_allclose(read_tum(io.StringIO(text)).xyt[:, 2], np.pi / 3, atol=1e-12)


def test_read_tum_refuses_a_zero_quaternion_naming_the_pose() -> None:
    text = "0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 0\n"
    with pytest.raises(InputError, match=r"quaternion 1 .* must be finite and non-zero"):
        read_tum(io.StringIO(text))


def test_to_evo_carries_positions_stamps_and_yaw(noisy_circle: Trajectory) -> None:
    evo_traj = to_evo(noisy_circle)
    assert evo_traj.num_poses == len(noisy_circle)
    np.testing.assert_allclose(evo_traj.timestamps, noisy_circle.stamps_s)
    np.testing.assert_allclose(evo_traj.positions_xyz[:, :2], noisy_circle.xyt[:, :2])
    yaw = np.array([np.arctan2(T[1, 0], T[0, 0]) for T in evo_traj.poses_se3])
    np.testing.assert_allclose(se2.wrap_angle(yaw - noisy_circle.xyt[:, 2]), 0.0, atol=1e-12)


def test_arrays_are_copied_read_only_and_angles_wrapped() -> None:
    xyt = np.array([[0.0, 0.0, 3 * np.pi], [1.0, 0.0, -np.pi]])
    traj = Trajectory(stamps_s=np.array([0.0, 1.0]), xyt=xyt)
    np.testing.assert_allclose(traj.xyt[:, 2], [np.pi, np.pi])
    assert xyt[0, 2] == 3 * np.pi  # the caller's array is untouched
    with pytest.raises(ValueError):
        traj.xyt[0, 0] = 1.0


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"stamps_s": [0.0, 1.0], "xyt": np.zeros((3, 3))}, r"shape \(T, 3\) = \(2, 3\)"),
        ({"stamps_s": [0.0, 1.0], "xyt": np.zeros((2, 2))}, r"shape \(T, 3\)"),
        ({"stamps_s": [], "xyt": np.zeros((0, 3))}, r"T >= 1"),
        ({"stamps_s": [0.0, 0.0], "xyt": np.zeros((2, 3))}, r"strictly increasing"),
        ({"stamps_s": [1.0, 0.5], "xyt": np.zeros((2, 3))}, r"sort the poses"),
        ({"stamps_s": [0.0, np.nan], "xyt": np.zeros((2, 3))}, r"stamps_s must be finite"),
        ({"stamps_s": [0.0, 1.0], "xyt": [[0, 0, 0], [0, np.inf, 0]]}, r"xyt must be finite"),
        ({"stamps_s": ["a", "b"], "xyt": np.zeros((2, 3))}, r"array of numbers"),
        (
            {"stamps_s": [0.0], "xyt": np.zeros((1, 3)), "cov_xyt": np.eye(3)},
            r"cov_xyt must have shape \(T, 3, 3\)",
        ),
        (
            {
                "stamps_s": [0.0],
                "xyt": np.zeros((1, 3)),
                "cov_xyt": [[[1, 0.5, 0], [0, 1, 0], [0, 0, 1]]],
            },
            r"symmetric",
        ),
        (
            {"stamps_s": [0.0], "xyt": np.zeros((1, 3)), "cov_xyt": [np.diag([1.0, 0.0, 1.0])]},
            r"positive definite",
        ),
        ({"stamps_s": [0.0], "xyt": np.zeros((1, 3)), "frame": ""}, r"non-empty string"),
    ],
)
def test_bad_input_raises_input_error_saying_what_to_fix(kwargs: dict, message: str) -> None:
    with pytest.raises(InputError, match=message):
        Trajectory(**kwargs)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("0 1 2 0 0 0 0\n", r"<file>:1: a TUM line has 8 fields"),
        ("# only a comment\n", r"no poses found"),
        ("0 1 2 0 0 0 0 x\n", r"<file>:1: could not convert"),
        ("1 0 0 0 0 0 0 1\n0 0 0 0 0 0 0 1\n", r"strictly increasing"),
    ],
)
def test_bad_tum_raises_input_error_with_the_line(text: str, message: str) -> None:
    with pytest.raises(InputError, match=message):
        read_tum(io.StringIO(text))


def test_nearest_index_is_the_argmin_of_the_stamp_distance() -> None:
    """`nearest_index` (a binary search) picks what the linear scan picks, the earlier pose
    where two are as near, on seeded stamps and queries before, between, on and after them."""
    rng = np.random.default_rng(4)
    for _ in range(50):
        stamps = np.cumsum(rng.choice([0.1, 0.25, 0.5], size=rng.integers(1, 12)))
        t = Trajectory(stamps, np.zeros((len(stamps), 3)))
        queries = np.concatenate(
            [rng.uniform(-1, stamps[-1] + 1, 20), stamps, (stamps[:-1] + stamps[1:]) / 2]
        )
        for q in queries:
            assert t.nearest_index(float(q)) == int(np.argmin(np.abs(stamps - q))), (stamps, q)
