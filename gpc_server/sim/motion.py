"""The unicycle motion model of eq. (1) and smooth, collision-free random controls."""

from __future__ import annotations

import numpy as np

from gpc_server import se2
from gpc_server.odometry import unicycle_delta
from gpc_server.sim.raycast import RayCaster

# forward-looking probe rays used by the controller to steer clear of walls (body frame, rad)
_PROBE_ANGLES_RAD = np.deg2rad([-90.0, -60.0, -30.0, -10.0, 0.0, 10.0, 30.0, 60.0, 90.0])
_SAFE_DISTANCE_M = 1.6
_STOP_DISTANCE_M = 0.7


def unicycle_step(
    xyt: np.ndarray, v_mps: np.ndarray, omega_radps: np.ndarray, dt_s: float
) -> np.ndarray:
    """Eq. (1) f_i(x, u) for every agent: compose each pose with its exact unicycle increment.

    The noise w_i of eq. (1) enters through the odometry measurement of u (`noisy_controls`).
    """
    return se2.compose(xyt, unicycle_delta(v_mps, omega_radps, dt_s))


class RandomController:
    """Smooth random (v, omega): an Ornstein-Uhlenbeck turn rate, steered away from walls.

    Each step casts a fan of probe rays; when the way ahead is closer than _SAFE_DISTANCE_M the
    agent slows down and turns toward the freer side, and below _STOP_DISTANCE_M it turns on the
    spot. Agents do not see or avoid each other (they are not in the ray-casting scene).
    """

    def __init__(
        self,
        caster: RayCaster,
        rng: np.random.Generator,
        n: int,
        speed_mps: float,
        max_turn_radps: float,
        dt_s: float,
    ) -> None:
        self._caster, self._rng, self._dt = caster, rng, dt_s
        self._speed, self._max_w = speed_mps, max_turn_radps
        self._w = np.zeros(n)
        self._v_scale = rng.uniform(0.7, 1.2, n)

    def __call__(self, xyt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = len(xyt)
        ang = xyt[:, 2:3] + _PROBE_ANGLES_RAD  # (n, P)
        origins = np.zeros((n, 1, 3))
        origins[:, 0, :2] = xyt[:, :2]
        origins[:, 0, 2] = 1.0
        dirs = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], -1)  # (n, P, 3)
        dist = np.minimum(self._caster.cast(origins, dirs), 50.0)  # (n, P)
        ahead = dist[:, 3:6].min(axis=1) * 1.0
        sides = dist[:, :3].min(axis=1), dist[:, 6:].min(axis=1)

        # OU turn rate: correlation time about 2 s
        theta = self._dt / 2.0
        self._w += -theta * self._w + self._rng.normal(0.0, 0.6 * np.sqrt(theta), n) * self._max_w
        w = np.clip(self._w, -self._max_w, self._max_w)
        v = self._speed * self._v_scale * np.clip(ahead / _SAFE_DISTANCE_M, 0.0, 1.0)
        near = (ahead < _SAFE_DISTANCE_M) | (np.minimum(*sides) < 0.5 * _SAFE_DISTANCE_M)
        turn_left = sides[1] > sides[0]  # probe angles > 0 look left
        w = np.where(near, np.where(turn_left, 1.0, -1.0) * self._max_w, w)
        v = np.where(ahead < _STOP_DISTANCE_M, 0.0, v)
        self._w = np.where(near, w, self._w)
        return v, w
