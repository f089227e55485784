"""`GPCFrontEnd`: the learned front-end as a source of inter-agent relative poses for
`GraphEstimator` (method `gpc`), eq. (14) per pair then eq. (18)'s x_ij^* as factors.

Per agent, a scan becomes a keyframe every `keyframe_every_s`; the last `window` keyframes of
each agent are kept with their place descriptors. A new keyframe is compared (descriptor cosine,
sect. 4.2 place recognition) with the kept keyframes of the *other* agents; the `top_k` best above
the checkpoint's `place_threshold` are calibrated (eq. 14), refined by ICP and emitted as
`RelativePoseMeasurement`s when ICP accepts a pose within `icp_gate_m` / `icp_gate_rad` of the
GPC estimate (ICP that slides elsewhere is a disagreement, not a refinement), and only when g of
the alignment is at least `min_confidence`. Measured on 100 unseen simulated pairs (half 5 m or
more apart): descriptor + ICP alone emit 66 % correct poses, with the g gate 81 % (recall 0.86 of
the overlapping pairs). Repeated rooms and corridors still alias: about one emitted pose in five
is false, which the graph's consistency checks (PCM, chi-square gates) must reject.

Covariance: ICP's sigma^2 H^-1 is optimistic for dense scans (`graph/scan_matching.py`), so it is
inflated by `cov_inflation` and floored at `min_sigma_xy_m` / `min_sigma_rad`. Confidence: the
gestalt similarity g of the chosen alignment.

Radio: a radio pair gives the receivers' displacement in the *beacon* frame (the calibrator's
"gpc:radio:world_xy"), not in agent a's body frame, whose heading the front-end does not know;
a body-frame factor with a loose yaw would still pin the direction of the translation wrongly.
So the hook emits nothing for radio agents: the graph's own RSSI factors against the known
beacons carry that information (fusion.use_map).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from api.schemas import AgentSpec, Lidar2DParams, Lidar3DParams, Scan
from gpc_server.config import GPCConfig
from gpc_server.frontend.icp import icp_refine
from gpc_server.runlog import RunMeta
from graph.types import RelativePoseMeasurement

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FrontEndSettings:
    keyframe_every_s: float = 2.0
    window: int = 40  # keyframes kept per agent
    top_k: int = 2  # pairs calibrated per new keyframe
    min_confidence: float = 0.85  # g of the alignment; measured: pair precision 0.66 -> 0.81
    icp_gate_m: float = 0.5
    icp_gate_rad: float = float(np.radians(5.0))
    cov_inflation: float = 10.0
    min_sigma_xy_m: float = 0.05
    min_sigma_rad: float = float(np.radians(1.0))


@dataclass
class _Keyframe:
    agent_id: str
    stamp_s: float
    values: np.ndarray
    latents: Any  # torch (M, E)
    descriptor: np.ndarray


@dataclass
class GPCFrontEnd:
    """Place recognition + calibration + ICP over the recent keyframes of other agents."""

    cfg: GPCConfig
    settings: FrontEndSettings = FrontEndSettings()
    model: Any = None  # a GPCModel; default: the shipped weights
    variant: str | None = None  # an ablation at inference: "no_gumbel" or "no_gestalt"
    _keyframes: dict[str, list[_Keyframe]] = field(default_factory=dict)
    _last_s: dict[str, float] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        from frontend_model.calibrator import Calibrator
        from frontend_model.train import load_default_model

        model = self.model or load_default_model()
        if self.variant is not None:
            model.config = model.config.model_copy(update={"variant": self.variant})
        self.calibrator = Calibrator(model=model)

    def observe(
        self, agent_id: str, stamp_s: float, scan: Scan, spec: AgentSpec
    ) -> list[RelativePoseMeasurement]:
        sensor = spec.sensor
        if not isinstance(sensor, Lidar2DParams | Lidar3DParams):
            return []
        if stamp_s - self._last_s.get(agent_id, -np.inf) < self.settings.keyframe_every_s:
            return []
        self._last_s[agent_id] = stamp_s
        kf = self._keyframe(agent_id, stamp_s, scan.values(), spec)
        out = [m for other in self._matches(kf) if (m := self._calibrate(other, kf, spec))]
        kept = self._keyframes.setdefault(agent_id, [])
        kept.append(kf)
        del kept[: -self.settings.window]
        return out

    def _keyframe(
        self, agent_id: str, stamp_s: float, values: np.ndarray, spec: AgentSpec
    ) -> _Keyframe:
        from frontend_model.calibrator import observe

        cal = self.calibrator
        obs = observe(values, spec.sensor, bins=cal.config.polar_bins)
        z = cal.encode(obs)
        desc = cal.model.descriptor(z[None]).detach().numpy()[0]
        return _Keyframe(agent_id, stamp_s, np.asarray(values), z, desc)

    def _matches(self, kf: _Keyframe) -> list[_Keyframe]:
        others = [k for a, ks in self._keyframes.items() if a != kf.agent_id for k in ks]
        if not others:
            return []
        cos = np.stack([k.descriptor for k in others]) @ kf.descriptor
        order = np.argsort(-cos)[: self.settings.top_k]
        return [others[i] for i in order if cos[i] >= self.calibrator.config.place_threshold]

    def _calibrate(
        self, a: _Keyframe, b: _Keyframe, spec: AgentSpec
    ) -> RelativePoseMeasurement | None:
        """T_a_b of keyframe b in keyframe a's frame, or None when ICP disagrees."""
        s = self.settings
        rel = self.calibrator.calibrate(a.values, b.values, spec.sensor)
        if rel.confidence < s.min_confidence:
            self._count("low_confidence")
            return None
        from frontend_model.scan_context import points_of

        sensor = spec.sensor
        assert isinstance(sensor, Lidar2DParams | Lidar3DParams)
        refined = icp_refine(points_of(a.values, sensor), points_of(b.values, sensor), rel.T_a_b)
        if refined is None:
            self._count("icp_rejected")
            return None
        T, cov = refined
        dyaw = abs((T[2] - rel.T_a_b[2] + np.pi) % (2 * np.pi) - np.pi)
        if np.hypot(*(T[:2] - rel.T_a_b[:2])) > s.icp_gate_m or dyaw > s.icp_gate_rad:
            self._count("icp_disagrees")
            return None
        floor = np.diag([s.min_sigma_xy_m**2, s.min_sigma_xy_m**2, s.min_sigma_rad**2])
        self._count("emitted")
        return RelativePoseMeasurement(
            agent_a=a.agent_id,
            agent_b=b.agent_id,
            stamp_a_s=a.stamp_s,
            stamp_b_s=b.stamp_s,
            T_a_b_xyt=np.asarray(T, float),
            cov_xyt=s.cov_inflation * np.asarray(cov, float) + floor,
            confidence=float(rel.confidence),
            provenance=rel.provenance + "+icp",
        )

    def _count(self, key: str) -> None:
        self.counts[key] = self.counts.get(key, 0) + 1


def make_gpc_estimator(meta: RunMeta, cfg: GPCConfig, *, variant: str | None = None) -> Any:
    """Method `gpc`: the graph estimator (odometry, ranges) fed by `GPCFrontEnd`; `variant`
    "no_gumbel" / "no_gestalt" runs the shipped weights as those ablations (no_perceiver needs
    weights trained with `model.variant=no_perceiver`)."""
    from gpc_server.methods.graph_method import GraphEstimator

    frontend = GPCFrontEnd(cfg, variant=variant)
    return GraphEstimator(meta, cfg, use_ranges=True, frontend=frontend)
