"""Shared pieces of the real-data loaders: options, files, fleet clocks, odometry and truth.

Real logs stamp each robot on its own clock and rate; the graph back-end needs every agent at
the same stamps for inter-agent measurements. So loaders resample onto one fleet clock of ticks
`k * dt_s` (seconds since the start of the run): odometry is integrated exactly between ticks,
ground truth is interpolated at the ticks, and a measurement goes to its nearest tick.
"""

from __future__ import annotations

import gzip
import io
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np

from api.errors import DatasetError
from gpc_server import se2
from gpc_server.config import GPCConfig
from gpc_server.odometry import unicycle_delta

# Stamps are written rounded to the microsecond, the resolution at which the graph matches them.
STAMP_DECIMALS = 6


def parse_options(
    arg: str, defaults: Mapping[str, Any], *, dataset: str
) -> tuple[str, dict[str, Any]]:
    """Split `NAME,key=value,...` into NAME and typed options (types taken from `defaults`)."""
    head, *pairs = [p.strip() for p in arg.split(",")] if arg else [""]
    options = dict(defaults)
    for pair in filter(None, pairs):
        key, sep, value = pair.partition("=")
        if not sep or key not in defaults:
            raise DatasetError(
                f"{dataset} option {pair!r} is not KEY=VALUE with KEY one of "
                f"{', '.join(sorted(defaults))}"
            )
        options[key] = _typed(value, defaults[key], key=key, dataset=dataset)
    return head, options


def _typed(value: str, default: Any, *, key: str, dataset: str) -> Any:
    try:
        if isinstance(default, bool):
            if value.lower() not in {"1", "0", "true", "false", "yes", "no"}:
                raise ValueError(value)
            return value.lower() in {"1", "true", "yes"}
        if default is None or isinstance(default, float):
            return float(value)
        return type(default)(value)
    except ValueError:
        raise DatasetError(f"{dataset} option {key}={value!r} is not a valid value") from None


def data_path(cfg: GPCConfig, *parts: str) -> Path:
    """A file or folder under the data directory; a clear error when it is missing."""
    path = Path(cfg.data_dir).joinpath(*parts)
    if path.exists():
        return path
    if not Path(cfg.data_dir).is_dir():
        raise DatasetError(
            f"{path} not found: set GPC_DATA_DIR (now {cfg.data_dir}) to the data directory that "
            "holds it"
        )
    parent = path.parent
    while not parent.is_dir():  # the deepest folder that exists, inside the data directory
        parent = parent.parent
    there = sorted(p.name for p in parent.iterdir() if not p.name.startswith("."))
    raise DatasetError(
        f"{path} not found; {parent} holds: {', '.join(there) or 'nothing'} (is the name or"
        f" number right? GPC_DATA_DIR, now {cfg.data_dir}, names the data directory)"
    )


def open_text(path: Path) -> IO[str]:
    """A text stream of a plain or gzip-compressed file."""
    if path.suffix == ".gz":
        return io.TextIOWrapper(gzip.open(path, "rb"), encoding="utf-8")
    return path.open(encoding="utf-8")


def load_table(path: Path, columns: int) -> np.ndarray:
    """(N, columns) float array of a whitespace table with '#' comments (possibly gzipped)."""
    with open_text(path) as f:
        table = np.loadtxt(f, comments="#", ndmin=2)
    if table.size == 0:
        return np.zeros((0, columns))
    if table.shape[1] != columns:
        raise DatasetError(f"{path}: expected {columns} columns, found {table.shape[1]}")
    return table


def fleet_ticks(start_s: float, end_s: float, dt_s: float) -> np.ndarray:
    """Tick stamps k * dt_s in [0, end_s - start_s], seconds since start_s, microsecond-rounded."""
    n = int(np.floor((end_s - start_s) / dt_s + 1e-9)) + 1
    return np.round(np.arange(n) * dt_s, STAMP_DECIMALS)


class TwistTrack:
    """Dead reckoning of piecewise-constant (v, omega) samples, queryable at any time.

    Sample i holds from stamps_s[i] to stamps_s[i + 1]; before the first sample the robot stands
    still. Poses are in the track's own frame (the pose at the first sample is the origin).
    """

    def __init__(self, stamps_s: np.ndarray, v_mps: np.ndarray, omega_radps: np.ndarray) -> None:
        order = np.argsort(stamps_s, kind="stable")
        self.stamps_s = np.asarray(stamps_s, dtype=float)[order]
        self.v_mps = np.asarray(v_mps, dtype=float)[order]
        self.omega_radps = np.asarray(omega_radps, dtype=float)[order]
        dt = np.diff(self.stamps_s)  # (N-1,)
        deltas = unicycle_delta(self.v_mps[:-1], self.omega_radps[:-1], dt)  # (N-1, 3) body
        theta = np.concatenate([[0.0], np.cumsum(deltas[:, 2])])  # (N,) unwrapped heading
        c, s = np.cos(theta[:-1]), np.sin(theta[:-1])
        step_xy = np.stack(
            [c * deltas[:, 0] - s * deltas[:, 1], s * deltas[:, 0] + c * deltas[:, 1]]
        )
        xy = np.concatenate([np.zeros((1, 2)), np.cumsum(step_xy.T, axis=0)])  # (N, 2)
        self._xyt = np.column_stack([xy, theta])  # (N, 3), theta not wrapped

    def poses_at(self, t_s: np.ndarray) -> np.ndarray:
        """(M, 3) poses at times t_s (unwrapped heading), integrating the held sample exactly."""
        t_s = np.atleast_1d(np.asarray(t_s, dtype=float))
        i = np.clip(np.searchsorted(self.stamps_s, t_s, side="right") - 1, 0, None)  # (M,)
        held_s = np.clip(t_s - self.stamps_s[i], 0.0, None)
        before = t_s < self.stamps_s[0]
        v = np.where(before, 0.0, self.v_mps[i])
        w = np.where(before, 0.0, self.omega_radps[i])
        base = self._xyt[i]
        d = unicycle_delta(v, w, held_s)  # (M, 3)
        c, s = np.cos(base[:, 2]), np.sin(base[:, 2])
        return np.column_stack(
            [
                base[:, 0] + c * d[:, 0] - s * d[:, 1],
                base[:, 1] + s * d[:, 0] + c * d[:, 1],
                base[:, 2] + d[:, 2],
            ]
        )


def tick_twists(poses_xyt: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(v_mps, omega_radps) per tick interval whose unicycle arc reproduces each increment.

    omega = dtheta / dt and v = arc length / dt, the arc through the chord of the increment; the
    lateral part that a curved, speed-varying path adds inside one tick is below 1e-5 m here.
    """
    deltas = se2.between(poses_xyt[:-1], poses_xyt[1:])  # (K-1, 3) body increments
    dtheta = np.diff(poses_xyt[:, 2])  # unwrapped, so turns above pi per tick survive
    chord = np.hypot(deltas[:, 0], deltas[:, 1]) * np.sign(deltas[:, 0] + 1e-15)
    half = 0.5 * dtheta
    safe = np.where(np.abs(half) < 1e-9, 1.0, np.sin(half))
    arc = np.where(np.abs(half) < 1e-9, chord, chord * half / safe)
    return arc / dt_s, dtheta / dt_s


def interpolate_poses(
    stamps_s: np.ndarray, xyt: np.ndarray, query_s: np.ndarray, *, max_gap_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation of poses (heading unwrapped first) and a mask of valid queries.

    A query is valid inside the samples' span when both neighbouring samples are within
    `max_gap_s` of each other (motion-capture dropouts are not bridged).
    """
    theta = np.unwrap(xyt[:, 2])
    out = np.column_stack(
        [np.interp(query_s, stamps_s, xyt[:, 0]), np.interp(query_s, stamps_s, xyt[:, 1])]
        + [se2.wrap_angle(np.interp(query_s, stamps_s, theta))]
    )
    j = np.clip(np.searchsorted(stamps_s, query_s), 1, len(stamps_s) - 1)
    gap = stamps_s[j] - stamps_s[j - 1]
    valid = (query_s >= stamps_s[0]) & (query_s <= stamps_s[-1]) & (gap <= max_gap_s)
    return out, valid
