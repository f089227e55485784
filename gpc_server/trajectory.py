"""A timed SE(2) trajectory of one agent, its TUM file format, and the bridge to `evo`.

TUM lines are `stamp x y z qx qy qz qw` (seconds, metres, a unit quaternion). A planar pose is
written with z = 0 and the yaw quaternion (0, 0, sin(theta/2), cos(theta/2)), qw >= 0.
"""

from __future__ import annotations

import io
import os
import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING, TextIO

import numpy as np
from scipy.spatial.transform import Rotation

from api.errors import InputError
from gpc_server import se2

if TYPE_CHECKING:
    from evo.core.trajectory import PoseTrajectory3D

PathOrFile = str | os.PathLike[str] | TextIO

# Relative asymmetry tolerated in a covariance before it is rejected (solvers return matrices
# symmetric only to rounding).
_COV_SYMMETRY_RTOL = 1e-9


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Poses of one agent at increasing stamps, with optional per-pose covariance.

    - `stamps_s`: (T,) seconds, strictly increasing.
    - `xyt`: (T, 3) poses `T_frame_agent` = (x_m, y_m, theta_rad), theta wrapped to (-pi, pi].
    - `cov_xyt`: (T, 3, 3) or None. Covariance in the body-frame tangent space of the estimate,
      GTSAM's convention: `T_true = T_est * Exp(xi)`, `xi ~ N(0, cov_xyt)`, xi = (vx, vy, omega).
    - `frame`: "world" when the poses are in the shared world frame; any other name marks an
      agent still in its own, unknown frame (metrics then only score it after alignment).

    Arrays are copied to float64 and made read-only.
    """

    stamps_s: np.ndarray
    xyt: np.ndarray
    cov_xyt: np.ndarray | None = None
    frame: str = "world"

    def __post_init__(self) -> None:
        stamps_s = _frozen_float_array(self.stamps_s, "stamps_s")
        xyt = _frozen_float_array(self.xyt, "xyt")
        _check_stamps(stamps_s)
        n = stamps_s.shape[0]
        if xyt.shape != (n, 3):
            raise InputError(
                f"xyt must have shape (T, 3) = ({n}, 3) to match stamps_s, got {xyt.shape}"
            )
        xyt[:, 2] = se2.wrap_angle(xyt[:, 2])
        cov_xyt = None
        if self.cov_xyt is not None:
            cov_xyt = _frozen_float_array(self.cov_xyt, "cov_xyt")
            _check_cov(cov_xyt, n)
        if not isinstance(self.frame, str) or not self.frame:
            raise InputError(
                f"frame must be a non-empty string such as 'world', got {self.frame!r}"
            )
        for name, value in (("stamps_s", stamps_s), ("xyt", xyt), ("cov_xyt", cov_xyt)):
            if value is not None:
                value.setflags(write=False)
            object.__setattr__(self, name, value)

    def __len__(self) -> int:
        return int(self.stamps_s.shape[0])

    def nearest_index(self, stamp_s: float) -> int:
        """Index of the pose whose stamp is nearest `stamp_s` (the earlier of two as near)."""
        stamps = self.stamps_s
        k = int(np.searchsorted(stamps, stamp_s))
        if k == len(stamps) or (k > 0 and stamp_s - stamps[k - 1] <= stamps[k] - stamp_s):
            return k - 1
        return k


def _frozen_float_array(value: object, name: str) -> np.ndarray:
    try:
        array = np.array(value, dtype=np.float64)  # a copy, so the caller's array stays writable
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be an array of numbers: {exc}") from exc
    if not np.all(np.isfinite(array)):
        bad = np.argwhere(~np.isfinite(array))[0].tolist()
        raise InputError(f"{name} must be finite; first NaN/inf at index {bad}")
    return array


def _check_stamps(stamps_s: np.ndarray) -> None:
    if stamps_s.ndim != 1 or stamps_s.shape[0] == 0:
        raise InputError(f"stamps_s must have shape (T,) with T >= 1, got {stamps_s.shape}")
    steps = np.diff(stamps_s)
    if np.any(steps <= 0.0):
        i = int(np.argmax(steps <= 0.0))
        raise InputError(
            "stamps_s must be strictly increasing; "
            f"stamps_s[{i + 1}] = {stamps_s[i + 1]!r} <= stamps_s[{i}] = {stamps_s[i]!r} "
            "(sort the poses and drop duplicate stamps)"
        )


def _check_cov(cov_xyt: np.ndarray, n: int) -> None:
    if cov_xyt.shape != (n, 3, 3):
        raise InputError(f"cov_xyt must have shape (T, 3, 3) = ({n}, 3, 3), got {cov_xyt.shape}")
    asym = np.abs(cov_xyt - np.swapaxes(cov_xyt, -1, -2))
    scale = np.max(np.abs(cov_xyt), axis=(-1, -2), keepdims=True)
    if np.any(asym > _COV_SYMMETRY_RTOL * scale):
        i = int(np.argmax(np.any(asym > _COV_SYMMETRY_RTOL * scale, axis=(-1, -2))))
        raise InputError(f"cov_xyt[{i}] must be symmetric; symmetrise it as (P + P.T) / 2")
    try:
        np.linalg.cholesky(cov_xyt)
    except np.linalg.LinAlgError as exc:
        raise InputError(
            "cov_xyt must be positive definite at every pose (NEES inverts it); "
            "pass cov_xyt=None where no covariance is known"
        ) from exc


def yaw_to_quat_xyzw(theta_rad: np.ndarray) -> np.ndarray:
    """Return (T, 4) quaternions (qx, qy, qz, qw) of rotations by theta about z, qw >= 0."""
    half = se2.wrap_angle(theta_rad) / 2.0
    zero = np.zeros_like(half)
    return np.stack([zero, zero, np.sin(half), np.cos(half)], axis=-1)


def quat_xyzw_to_yaw(quat_xyzw: np.ndarray) -> np.ndarray:
    """Return the yaw (rad) of quaternions (qx, qy, qz, qw), ZYX convention. A quaternion of any
    non-zero norm names the rotation of its normalised form (scipy normalises it); a zero or
    non-finite one is an `InputError`."""
    q = np.asarray(quat_xyzw, dtype=float)
    norm = np.linalg.norm(q, axis=-1)
    bad = ~np.isfinite(norm) | (norm == 0.0)
    if np.any(bad):
        i = int(np.argmax(bad.reshape(-1)))
        raise InputError(
            f"quaternion {i} (qx, qy, qz, qw) = {q.reshape(-1, 4)[i].tolist()} is not a rotation: "
            "it must be finite and non-zero"
        )
    with warnings.catch_warnings():
        # a pitch of +-90 deg (gimbal lock) still has a yaw in the ZYX convention
        warnings.simplefilter("ignore", UserWarning)
        yaw = Rotation.from_quat(q.reshape(-1, 4)).as_euler("ZYX")[:, 0]
    return se2.wrap_angle(yaw.reshape(q.shape[:-1]))


def write_tum(path_or_file: PathOrFile, traj: Trajectory) -> None:
    """Write `traj` as TUM lines; the covariance and the frame name are not stored.

    Stamps and positions get 9 decimals (1e-9 s, 1e-9 m); quaternions get 12 so that the yaw
    read back also round-trips to 1e-9 rad (9 decimals would leave up to ~1.4e-9 rad).
    """
    quat = yaw_to_quat_xyzw(traj.xyt[:, 2])
    lines = [
        f"{t:.9f} {x:.9f} {y:.9f} 0.000000000 {qx:.12f} {qy:.12f} {qz:.12f} {qw:.12f}\n"
        for t, (x, y, _), (qx, qy, qz, qw) in zip(traj.stamps_s, traj.xyt, quat, strict=True)
    ]
    if isinstance(path_or_file, str | os.PathLike):
        with open(path_or_file, "w", encoding="utf-8") as f:
            f.writelines(lines)
    else:
        path_or_file.writelines(lines)


def read_tum(path_or_file: PathOrFile, *, frame: str = "world") -> Trajectory:
    """Read TUM lines (`#` comments and blank lines skipped) into a `Trajectory`, no covariance.

    z is dropped and the yaw is taken from the quaternion; the trajectory is assumed planar.
    """
    if isinstance(path_or_file, str | os.PathLike):
        with open(path_or_file, encoding="utf-8") as f:
            text = f.read()
        source = os.fspath(path_or_file)
    else:
        text = path_or_file.read()
        source = getattr(path_or_file, "name", "<file>")
    rows = []
    for line_no, line in enumerate(io.StringIO(text), start=1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) != 8:
            raise InputError(
                f"{source}:{line_no}: a TUM line has 8 fields 'stamp x y z qx qy qz qw', "
                f"got {len(fields)}"
            )
        try:
            rows.append([float(v) for v in fields])
        except ValueError as exc:
            raise InputError(f"{source}:{line_no}: {exc}") from exc
    if not rows:
        raise InputError(f"{source}: no poses found; a TUM file needs one pose per line")
    data = np.array(rows)  # (T, 8) = stamp x y z qx qy qz qw
    try:
        yaw = quat_xyzw_to_yaw(data[:, 4:8])
    except InputError as exc:
        raise InputError(f"{source}: {exc} (counting poses from 0)") from exc
    xyt = np.column_stack([data[:, 1], data[:, 2], yaw])
    return Trajectory(stamps_s=data[:, 0], xyt=xyt, frame=frame)


def to_evo(traj: Trajectory) -> PoseTrajectory3D:
    """Return the trajectory as an `evo` `PoseTrajectory3D` (z = 0, yaw quaternion)."""
    from evo.core.trajectory import PoseTrajectory3D

    quat_xyzw = yaw_to_quat_xyzw(traj.xyt[:, 2])
    positions_xyz = np.column_stack([traj.xyt[:, :2], np.zeros(len(traj))])
    return PoseTrajectory3D(
        positions_xyz=positions_xyz,
        orientations_quat_wxyz=quat_xyzw[:, [3, 0, 1, 2]],
        timestamps=np.array(traj.stamps_s),
    )
