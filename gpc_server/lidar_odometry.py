"""3D LiDAR odometry from KISS-ICP: an alternative to wheel odometry for `lidar3d` agents.

Each agent runs its own `kiss_icp.KissICP` pipeline on the points of its range images (sensor
frame = body frame raised by the mount height; a pure z offset commutes with planar motion, so
the planar increment is the body's). KISS-ICP gives no covariance: the increment's sigmas are a
model, `SIGMA_XY_M` and `SIGMA_THETA_RAD` per frame, set from the per-frame error measured on
simulated indoor runs (std 0.012 m and 0.0027 rad per 0.1 s frame; `python -m
gpc_server.lidar_odometry` repeats the measurement). They are conservative for long runs, since
KISS-ICP registers to a local map and its errors do not add up as a random walk.
"""

from __future__ import annotations

import numpy as np

from api.errors import MissingDependencyError
from api.schemas import Lidar3DParams
from gpc_server import se2

SIGMA_XY_M = 0.015
SIGMA_THETA_RAD = 0.003
VOXEL_SIZE_M = 0.5


class KissOdometry:
    """Planar increments between consecutive lidar3d scans of one agent."""

    def __init__(self, params: Lidar3DParams) -> None:
        try:
            from kiss_icp.config import KISSConfig
            from kiss_icp.kiss_icp import KissICP
        except ImportError as exc:  # pragma: no cover - kiss-icp is a core dependency
            raise MissingDependencyError("KISS-ICP odometry needs `pip install kiss-icp`") from exc
        cfg = KISSConfig()
        cfg.data.deskew = False  # simulated and most logged scans arrive as one instant
        cfg.data.max_range = params.range_max_m
        cfg.data.min_range = params.range_min_m
        cfg.mapping.voxel_size = VOXEL_SIZE_M
        self._kiss = KissICP(cfg)
        self._directions = params.directions_body()
        self._last_xyt: np.ndarray | None = None

    def register(self, ranges_m: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Register one range image; the increment since the previous one and its covariance."""
        r = np.asarray(ranges_m, dtype=np.float64)
        valid = r > 0
        points = self._directions[valid] * r[valid, None]
        self._kiss.register_frame(points, np.zeros(len(points)))
        T = self._kiss.last_pose
        xyt = np.array([T[0, 3], T[1, 3], np.arctan2(T[1, 0], T[0, 0])])
        previous, self._last_xyt = self._last_xyt, xyt
        if previous is None:
            return None
        cov = np.diag([SIGMA_XY_M**2, SIGMA_XY_M**2, SIGMA_THETA_RAD**2])
        return se2.between(previous, xyt), cov


def _measure(steps: int = 300, seed: int = 3) -> dict[str, float]:
    """Per-frame increment error of KISS-ICP against the simulator's truth."""
    from gpc_server.config import SimConfig
    from gpc_server.sim import simulate

    run = simulate(SimConfig(agents=1, steps=steps, sensor="lidar3d", seed=seed))
    sensor = run.header.agents[0].sensor
    assert isinstance(sensor, Lidar3DParams)
    odo = KissOdometry(sensor)
    truth = run.truth_trajectories()["a0"].xyt
    errors = []
    for k, p in enumerate(run.packets):
        assert p.scan is not None
        step = odo.register(p.scan.values())
        if step is not None:
            errors.append(se2.log(se2.between(step[0], se2.between(truth[k - 1], truth[k]))))
    e = np.array(errors)
    return {
        "std_x_m": float(e[:, 0].std()),
        "std_y_m": float(e[:, 1].std()),
        "std_theta_rad": float(e[:, 2].std()),
        "frames": len(e),
    }


if __name__ == "__main__":
    import json

    print(json.dumps(_measure()))
