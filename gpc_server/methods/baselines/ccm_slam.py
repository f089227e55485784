"""CCM-SLAM: centralized collaborative SLAM: agents send keyframes, the server recognises
places across the fleet and optimises one pose graph.

Kept: the division of labour of CCM-SLAM (Schmuck & Chli): agents stream keyframes to a
server, the server runs place recognition over the keyframes of all agents (intra- and
inter-agent), verifies each candidate geometrically and adds it to one pose graph that is
optimised with the odometry (here iSAM2 through `GraphEstimator`, no inter-agent ranges).
Adapted: place recognition is Scan Context (`frontend_model.scan_context`) on lidar keyframes,
not DBoW2 on images, verified by 2D ICP (`graph.scan_matching.match_scans`), which also gives
the relative pose and its covariance; radio keyframes are recognised by their RSSI fingerprint
(nearest fingerprint in dB over the beacons both heard), a place match that gives position but
no heading (heading sigma pi). A keyframe is taken every `keyframe_every` scans of an agent;
intra-agent candidates must be `fusion.icp_loop_min_age_s` old.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from api.schemas import AgentSpec, Lidar2DParams, Lidar3DParams, RadioParams, Scan
from frontend_model import scan_context as sc
from gpc_server.config import GPCConfig
from gpc_server.methods.graph_method import GraphEstimator
from gpc_server.runlog import RunMeta
from graph.scan_matching import match_scans, ranges_to_points
from graph.types import RelativePoseMeasurement

_FINGERPRINT_MAX_DB = 3.0
_FINGERPRINT_SIGMA_M = 2.0
_MIN_COMMON_BEACONS = 4


@dataclass(frozen=True)
class _Keyframe:
    agent_id: str
    stamp_s: float
    descriptor: np.ndarray  # Scan Context (rings, sectors) or RSSI (K,)
    points_xy: np.ndarray | None


class PlaceRecognitionServer:
    """The server's front-end: keyframe database, retrieval and geometric verification."""

    def __init__(self, cfg: GPCConfig) -> None:
        self._cfg = cfg
        self._sc = sc.ScanContextConfig()
        self._keyframes: list[_Keyframe] = []
        self._scans_seen: dict[str, int] = {}

    def observe(
        self, agent_id: str, stamp_s: float, scan: Scan, spec: AgentSpec
    ) -> list[RelativePoseMeasurement]:
        n = self._scans_seen.get(agent_id, 0)
        self._scans_seen[agent_id] = n + 1
        if n % self._cfg.eval.baselines.keyframe_every or isinstance(spec.sensor, Lidar3DParams):
            return []
        if isinstance(spec.sensor, RadioParams):
            new = _Keyframe(agent_id, stamp_s, np.asarray(scan.values(), dtype=float), None)
            found = self._fingerprint_match(new, spec.sensor)
        else:
            found, new = self._scan_context_match(agent_id, stamp_s, scan, spec.sensor)
        self._keyframes.append(new)
        return found

    def _candidates(self, agent_id: str, stamp_s: float) -> list[_Keyframe]:
        min_age = self._cfg.fusion.icp_loop_min_age_s
        return [
            k for k in self._keyframes if k.agent_id != agent_id or stamp_s - k.stamp_s >= min_age
        ]

    def _scan_context_match(
        self, agent_id: str, stamp_s: float, scan: Scan, sensor: Lidar2DParams
    ) -> tuple[list[RelativePoseMeasurement], _Keyframe]:
        values = scan.values()
        desc = sc.describe_scan(values, sensor, self._sc)
        pts = ranges_to_points(
            values,
            sensor.beam_angles_rad(),
            range_min_m=sensor.range_min_m,
            range_max_m=sensor.range_max_m,
        )
        new = _Keyframe(agent_id, stamp_s, desc, pts)
        cands = self._candidates(agent_id, stamp_s)
        if not cands:
            return [], new
        index = sc.ScanContextIndex([k.descriptor for k in cands], self._sc)
        i, dist, _ = index.query(desc)
        if i < 0 or dist > self._cfg.eval.baselines.place_distance_max:
            return [], new
        old = cands[i]
        guess, _ = sc.relative_pose(old.descriptor, desc)  # T_old_new = (0, 0, yaw)
        assert old.points_xy is not None
        res = match_scans(
            pts, old.points_xy, initial_xyt=guess, config=self._cfg.graph.scan_matching
        )
        if not res.accepted:
            return [], new
        m = RelativePoseMeasurement(
            agent_a=old.agent_id,
            agent_b=agent_id,
            stamp_a_s=old.stamp_s,
            stamp_b_s=stamp_s,
            T_a_b_xyt=res.T_target_source_xyt,
            cov_xyt=res.cov_xyt,
            confidence=float(res.fitness),
            provenance="ccm-slam-scan-context",
        )
        return [m], new

    def _fingerprint_match(
        self, new: _Keyframe, sensor: RadioParams
    ) -> list[RelativePoseMeasurement]:
        best, best_db = None, _FINGERPRINT_MAX_DB
        for k in self._candidates(new.agent_id, new.stamp_s):
            both = (k.descriptor > sensor.floor_dbm) & (new.descriptor > sensor.floor_dbm)
            if both.sum() < _MIN_COMMON_BEACONS:
                continue
            rms_db = float(np.sqrt(np.mean((k.descriptor[both] - new.descriptor[both]) ** 2)))
            if rms_db < best_db:
                best, best_db = k, rms_db
        if best is None:
            return []
        cov = np.diag([_FINGERPRINT_SIGMA_M**2, _FINGERPRINT_SIGMA_M**2, np.pi**2])
        return [
            RelativePoseMeasurement(
                agent_a=best.agent_id,
                agent_b=new.agent_id,
                stamp_a_s=best.stamp_s,
                stamp_b_s=new.stamp_s,
                T_a_b_xyt=np.zeros(3),
                cov_xyt=cov,
                confidence=0.5,
                provenance="ccm-slam-fingerprint",
            )
        ]


def ccm_slam(meta: RunMeta, cfg: GPCConfig) -> GraphEstimator:
    """The CCM-SLAM estimator: odometry + server-side place recognition, no ranges."""
    return GraphEstimator(meta, cfg, use_ranges=False, frontend=PlaceRecognitionServer(cfg))
