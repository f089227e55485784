"""`GPCFrontEnd`: the learned front-end as a source of inter-agent relative poses for
`GraphEstimator` (method `gpc`), eq. (14) per pair then eq. (18)'s x_ij^* as factors.

Per agent, a scan becomes a keyframe every `keyframe_every_s`: it is encoded once (the latents
and the pooled place descriptor are cached with the keyframe, as are its ICP points) and the last
`window` keyframes are kept. A new keyframe is compared (descriptor cosine, sect. 4.2 place
recognition) with the kept keyframes of the agents that are still in *another frame* of the graph
(agents already merged are left to the graph's own ICP between nearby scans, which is cheaper and
seeded by the graph); pairs that the ranges prove too far apart to overlap are dropped
(`verification.FleetEvidence.min_distance_m`). The `top_k` best above the checkpoint's
`place_threshold` wait in a queue (best cosine first; pairs the ranges prove within reach
before all others), and `calibrations_per_s` of them
are calibrated per second of fleet time (the per-step budget, a token bucket of at most one
search per stamp; stale ones expire after `queue_max_age_s`).
A calibration (eq. 14) is refined by ICP and kept when ICP accepts a pose within `icp_gate_m` /
`icp_gate_rad` of the GPC estimate and g of the alignment is at least `min_confidence`.

A kept match does not go to the graph at once: the graph merges two frames on two consistent
relative poses, and aliased places give several. It waits with the other matches of its agent
pair until `verification.verify` finds a clique of independent, mutually consistent matches that
the inter-agent ranges confirm and no rival explains; then the clique is emitted (and merges the
frames), and later matches of that pair go out when they agree with it.

Covariance: ICP's sigma^2 H^-1 is optimistic for dense scans (`graph/scan_matching.py`), so it is
inflated by `cov_inflation` and floored at `min_sigma_xy_m` / `min_sigma_rad`. Confidence: the
gestalt similarity g of the chosen alignment.

Beyond the learned search's reach (about 5 m), keyframe pairs whose distance the UWB ranges
bound to a narrow band go to the range ring search (`wide_search.py`), up to a reach that scales
with the sensor's range and what the two scans see (`ring_reach_frac`, `ring_extent_q`); its
matches are verified like any other. Agents that the graph aligned on ranges alone stay open to
searches until a verified scan match joins them (`refine_range_merges`; a union-find of verified
pairs, known starts joined from the start), so their matches then refine the range alignment.

Range hypotheses (`range_hypothesis.py`): per open agent pair, a range-only fit of the transform
between the two agents' odometry frames, looser than the graph's merge gates, aims box searches
(`hypothesis_k` per new keyframe) at keyframe pairs it puts within both scans' reach. It is a
hypothesis only: its matches are verified like any other, so it merges nothing by itself. It
finds the true neighbour where repeated rooms give the descriptor and the ring search aliased
answers (dev seed 2001 indoor: every a0-a5 match of the other searches was one room over).

Range-only frame hypotheses confirmed by free space (`frame_hypothesis.py`): every
`frame_hypothesis.every_s`, each graph frame that ranges with the world group is fitted against
the whole group on the ranges alone; a fit within tight gates, that puts no keyframes of the two
frames within the learned search's reach (shared views are left to the scans), whose scans do
not contradict the world group's free space (`free_space.py`) and that agrees with an earlier
such fit (`min_agreeing`), gives two relative poses from one world agent to one agent of the
frame: the graph's PCM rule merges on them. The unknown frames are fitted against each other
the same way, so that a chain of them merges as one (`between_unknown_frames`). It is the one
path that merges on ranges in the front-end, for agents that never share a view with another
(mixed seed 3003's a1). On by
default (`FrameHypothesisSettings.enabled`); what it gained and cost is in `frame_hypothesis.py`
and docs/frontend.md.

Radio: a radio keyframe is located once in the *beacon* (world) frame
(`Calibrator.locate_radio`, cached per keyframe); with `radio_factors` on, two agents located at
the same stamp and both merged into the world frame give a translation-only relative pose
(`radio.radio_relative_pose`: the displacement rotated into a's body frame by a's current heading
estimate, yaw sigma pi). Off by default: measured, it does not help (docs/frontend.md).

`GPCEstimator` is the graph estimator with this front-end: it also hands every packet's odometry
and ranges to the front-end (`FleetEvidence`) and reports the front-end's counts and time under
`stats()["frontend"]`. Used with a plain `GraphEstimator` (nothing fed), the front-end cannot
verify and emits its matches unverified, as before (counted `emitted_unverified`).
"""

from __future__ import annotations

import heapq
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from api.errors import ModelError
from api.schemas import (
    AgentSpec,
    Lidar2DParams,
    Lidar3DParams,
    MeasurementPacket,
    RadioParams,
    Scan,
)
from gpc_server import se2
from gpc_server.config import GPCConfig
from gpc_server.frontend.frame_hypothesis import (
    FrameHypothesis,
    agreeing,
    fit_verdict,
    free_space_verdict,
)
from gpc_server.frontend.free_space import free_space_consistency
from gpc_server.frontend.icp import icp_refine_planar, planar
from gpc_server.frontend.radio import radio_relative_pose
from gpc_server.frontend.range_hypothesis import RangeHypothesis, fit_range_hypothesis
from gpc_server.frontend.settings import FrontEndSettings
from gpc_server.frontend.verification import (
    FleetEvidence,
    PairEvidence,
    agree,
    oriented,
    verify,
)
from gpc_server.frontend.wide_search import ring_search
from gpc_server.methods.graph_method import GraphEstimator
from gpc_server.runlog import RunMeta
from graph.gating import align_frames_from_ranges, point_sigma_m
from graph.types import WORLD_FRAME, RelativePoseMeasurement, own_frame

log = logging.getLogger(__name__)


@dataclass
class _Keyframe:
    agent_id: str
    stamp_s: float
    obs: Any  # frontend_model.calibrator.Observation
    latents: Any  # torch (M, E), cached: the search never re-encodes scan a
    descriptor: np.ndarray
    points_xy: np.ndarray  # (P, 2) for ICP
    sensor_kind: str = "lidar2d"
    ring_reach_m: float = 0.0  # how far the ring search may look from here (`FrontEndSettings`)


@dataclass
class GPCFrontEnd:
    """Place recognition + calibration + ICP + verification over other agents' keyframes."""

    cfg: GPCConfig  # its `frontend` section is `settings`
    model: Any = None  # a GPCModel; default: the shipped weights
    variant: str | None = None  # an ablation at inference: "no_gumbel" or "no_gestalt"
    # graph frame of an agent; same frame = nothing left to associate (GPCEstimator sets it)
    frame_of: Callable[[str], str] = own_frame
    # agent -> latest pose and frame (`graph.types.LatestPose`; GPCEstimator sets it)
    estimates: Callable[[], dict[str, Any]] = dict
    evidence: FleetEvidence = field(default_factory=FleetEvidence)
    counts: dict[str, int] = field(default_factory=dict)
    _keyframes: dict[str, list[_Keyframe]] = field(default_factory=dict)
    _last_s: dict[str, float] = field(default_factory=dict)
    # (-priority, seq, a, b, how): how = None (the learned search), ("ring", lo_m, hi_m),
    # ("prior", T_a_b) or ("hyp", T_a_b) (`_ring_calibrate`)
    _queue: list[tuple[float, int, _Keyframe, _Keyframe, tuple[Any, ...] | None]] = field(
        default_factory=list
    )
    # union-find over agents joined by a verified scan match (or both known-start): a pair not
    # joined stays open to searches even when the graph aligned their frames on ranges alone
    _joined: dict[str, str] = field(default_factory=dict)
    _pending: dict[tuple[str, str], PairEvidence] = field(default_factory=dict)
    _verified: dict[tuple[str, str], RelativePoseMeasurement] = field(default_factory=dict)
    # "a-b" -> counts of one agent pair: searches, outcomes, verdicts (`stats()["pairs"]`)
    _pair_counts: dict[str, dict[str, int]] = field(default_factory=dict)
    # sorted agent pair -> (stamp of the fit, ranges then, the hypothesis or None)
    _hypotheses: dict[tuple[str, str], tuple[float, int, RangeHypothesis | None]] = field(
        default_factory=dict
    )
    # (frame A, frame B), A the world or an unknown frame -> the frame hypotheses that passed
    # tests (1) and (2), oldest first
    _frame_passed: dict[tuple[str, str], list[FrameHypothesis]] = field(default_factory=dict)
    # (frame A, frame B) -> the ranges between them at the last fit; the last round's stamp
    _frame_fitted: dict[tuple[str, str], int] = field(default_factory=dict)
    _frame_round_s: float = -np.inf
    frame_log: list[FrameHypothesis] = field(default_factory=list)  # every fit, for diagnosis
    _budget: tuple[float, float] = (0.0, -np.inf)  # (credit in searches, stamp of the credit)
    _busy_s: float = 0.0
    _frame_busy_s: float = 0.0  # of which the frame hypotheses (`_frame_hypothesis_merges`)
    _radio_fix: dict[str, tuple[float, np.ndarray, np.ndarray, float]] = field(
        default_factory=dict
    )  # agent -> (stamp, position (2,), covariance (2, 2), g) of its latest radio keyframe

    def __post_init__(self) -> None:
        from frontend_model.calibrator import Calibrator
        from frontend_model.train import load_weights

        model = self.model
        if model is None:
            try:
                model = load_weights(self.settings.weights)[0]
            except ModelError as exc:
                raise ModelError(f"frontend.weights (GPC_FRONTEND__WEIGHTS): {exc}") from exc
        if self.variant is not None:
            model.config = model.config.model_copy(update={"variant": self.variant})
        # lidar3d: the horizontal slice through the lidar2d encoder (`observe_planar`; measured
        # on 40 unseen pairs: yaw median 0.5 vs 8.4 degrees with the 16-row lidar3d encoder)
        self.calibrator = Calibrator(model=model, lidar3d_planar=True)
        self.evidence = FleetEvidence(self.settings.verify)

    @property
    def settings(self) -> FrontEndSettings:
        return self.cfg.frontend

    # --- fed by GPCEstimator
    def add_agent(self, spec: AgentSpec) -> None:
        self.evidence.add_agent(spec)
        self._joined.setdefault(spec.agent_id, spec.agent_id)
        if spec.start_pose is not None:  # known starts share the world frame exactly
            self._join(spec.agent_id, WORLD_FRAME)

    def _root(self, agent_id: str) -> str:
        j = self._joined
        j.setdefault(agent_id, agent_id)
        while j[agent_id] != agent_id:
            j[agent_id] = j[j[agent_id]]
            agent_id = j[agent_id]
        return agent_id

    def _join(self, a: str, b: str) -> None:
        self._joined[self._root(a)] = self._root(b)

    def _open(self, a: str, b: str) -> bool:
        """Is the agent pair still worth a search: other graph frames, or (with
        `refine_range_merges`) one frame that no verified scan match joins?"""
        if self.frame_of(a) != self.frame_of(b):
            return True
        return self.settings.refine_range_merges and self._root(a) != self._root(b)

    def record(self, packet: MeasurementPacket) -> None:
        self.evidence.record(packet)

    # --- the FrontEnd protocol of GraphEstimator
    def observe(
        self, agent_id: str, stamp_s: float, scan: Scan, spec: AgentSpec
    ) -> list[RelativePoseMeasurement]:
        sensor = spec.sensor
        t0 = time.perf_counter()
        due = stamp_s - self._last_s.get(agent_id, -np.inf) >= self.settings.keyframe_every_s
        if isinstance(sensor, RadioParams):
            out = self._observe_radio(agent_id, stamp_s, scan, sensor) if due else []
        elif isinstance(sensor, Lidar2DParams | Lidar3DParams):
            if due:
                self._last_s[agent_id] = stamp_s
                self._add_keyframe(self._keyframe(agent_id, stamp_s, scan.values(), spec))
            out = self._spend_budget(stamp_s)
        else:
            return []
        t1 = time.perf_counter()
        out += self._frame_hypothesis_merges(stamp_s)  # radio frames too (no free space there)
        self._frame_busy_s += time.perf_counter() - t1
        self._busy_s += time.perf_counter() - t0
        return out

    def _observe_radio(
        self, agent_id: str, stamp_s: float, scan: Scan, sensor: RadioParams
    ) -> list[RelativePoseMeasurement]:
        """Locate a radio keyframe; pair it with the other agents located at the same stamp."""
        if not self.settings.radio_factors:
            return []
        from frontend_model.calibrator import observe

        self._last_s[agent_id] = stamp_s
        obs = observe(scan.values(), sensor, bins=self.calibrator.config.polar_bins)
        p, cov, g = self.calibrator.locate_radio(obs)
        self._radio_fix[agent_id] = (stamp_s, p, cov, g)
        self._count("radio_fixes")
        est = self.estimates()
        out = []
        for other, (t, p_o, cov_o, g_o) in self._radio_fix.items():
            if other == agent_id or abs(t - stamp_s) > 1e-6:
                continue
            if any(a not in est or est[a].frame != WORLD_FRAME for a in (other, agent_id)):
                self._count("radio_unmerged")
                continue
            out.append(
                radio_relative_pose(
                    other,
                    agent_id,
                    stamp_s,
                    (p_o, cov_o),
                    (p, cov),
                    est[other].xyt,
                    est[agent_id].xyt,
                    confidence=min(g, g_o),
                )
            )
        self._count("radio_emitted", len(out))
        return out

    def stats(self) -> dict[str, Any]:
        """Fleet counts, plus `pairs`: per agent pair ("a0-a3"), its searches and what became of
        them (the same keys as the fleet counts), to read why an agent did not merge."""
        return {
            **self.counts,
            "busy_s": round(self._busy_s, 4),
            "frame_hypothesis_busy_s": round(self._frame_busy_s, 4),
            "queued": len(self._queue),
            "pairs": {k: dict(v) for k, v in sorted(self._pair_counts.items())},
        }

    # --- keyframes and place recognition
    def _keyframe(
        self, agent_id: str, stamp_s: float, values: np.ndarray, spec: AgentSpec
    ) -> _Keyframe:
        from frontend_model.scan_context import points_of

        cal = self.calibrator
        sensor = spec.sensor
        assert isinstance(sensor, Lidar2DParams | Lidar3DParams)
        obs = cal.observe(values, sensor)
        z = cal.encode(obs)
        desc = cal.model.descriptor(z[None]).detach().numpy()[0]
        pts = planar(points_of(values, sensor))
        self._count("keyframes")
        s = self.settings
        seen = np.hypot(pts[:, 0], pts[:, 1])
        extent = float(np.quantile(seen, s.ring_extent_q)) if len(seen) else 0.0
        reach = min(s.ring_reach_frac * sensor.range_max_m, extent)
        return _Keyframe(agent_id, stamp_s, obs, z, desc, pts, sensor.kind, reach)

    def _add_keyframe(self, kf: _Keyframe) -> None:
        learned = self._matches(kf)
        for other, priority in learned:
            heapq.heappush(self._queue, (-priority, self._seq(), other, kf, None))
        for other, band in self._ring_matches(kf, {id(o) for o, _ in learned}):
            heapq.heappush(self._queue, (-1.5, self._seq(), other, kf, ("ring", *band)))
        for other, prior in self._prior_matches(kf):
            heapq.heappush(self._queue, (-1.6, self._seq(), other, kf, ("prior", prior)))
        for other, prior in self._hypothesis_matches(kf):
            heapq.heappush(self._queue, (-1.7, self._seq(), other, kf, ("hyp", prior)))
        kept = self._keyframes.setdefault(kf.agent_id, [])
        kept.append(kf)
        del kept[: -self.settings.window]

    def _matches(self, kf: _Keyframe) -> list[tuple[_Keyframe, float]]:
        """The `top_k` keyframes of agents in other frames whose descriptor passes the place
        threshold and whose distance the ranges do not rule out, plus the `in_reach_k` best of
        the others that the ranges prove within the search's reach, with their queue priority:
        the cosine, plus 1 where the ranges prove the two keyframes within reach.

        Why the second list: in repeated rooms the descriptor ranks the keyframes of aliased
        rooms above the true neighbour (dev seed 2001: keyframes within 3 m ranked 16th-98th of
        75-107 by cosine), so the top `top_k` alone rarely hold it; a range that bounds the
        distance within reach is the better evidence of overlap."""
        others = [
            k
            for a, ks in self._keyframes.items()
            if a != kf.agent_id and self._open(a, kf.agent_id)
            for k in ks
        ]
        if not others:
            return []
        cos = np.stack([k.descriptor for k in others]) @ kf.descriptor
        picked: list[tuple[_Keyframe, float]] = []
        in_reach: list[tuple[_Keyframe, float]] = []
        reach, threshold = self._reach_m(), self.calibrator.config.place_threshold
        k_top, k_reach = self.settings.top_k, self.settings.in_reach_k
        for i in np.argsort(-cos):
            if cos[i] < threshold or (len(picked) >= k_top and len(in_reach) >= k_reach):
                break
            lo, hi = self._distance_bounds(others[i], kf)
            if lo is not None and lo > reach:
                self._count("ruled_out_by_ranges")
                continue
            proven = hi is not None and hi <= reach
            if len(picked) < k_top:
                picked.append((others[i], float(cos[i]) + float(proven)))
            elif proven and len(in_reach) < k_reach:
                self._count("queued_in_reach")
                in_reach.append((others[i], float(cos[i]) + 1.0))
        return picked + in_reach

    def _ring_matches(
        self, kf: _Keyframe, taken: set[int]
    ) -> list[tuple[_Keyframe, tuple[float, float]]]:
        """Up to `ring_k` keyframes of open agent pairs, near in time, whose distance from `kf`
        the ranges bound to a band [lo, hi] with hi within both keyframes' ring reach (beyond the
        learned search's reach, or not picked by it), nearest first."""
        s = self.settings
        if s.ring_k <= 0 or kf.sensor_kind != "lidar2d":
            return []
        out: list[tuple[float, _Keyframe, tuple[float, float]]] = []
        sigma = 0.3  # about 2 x the UWB range sigma (0.13 m)
        for a, ks in self._keyframes.items():
            if a == kf.agent_id or not self._open(a, kf.agent_id):
                continue
            for other in ks:
                if id(other) in taken or abs(other.stamp_s - kf.stamp_s) > s.ring_max_dt_s:
                    continue
                lo, hi = self._distance_bounds(other, kf)
                if lo is None or hi is None or hi - lo > s.ring_max_band_m:
                    continue
                if hi > min(kf.ring_reach_m, other.ring_reach_m):
                    continue
                out.append((hi, other, (max(lo - sigma, 0.0), hi + sigma)))
        out.sort(key=lambda t: t[0])
        self._count("queued_ring", min(len(out), s.ring_k))
        return [(o, band) for _, o, band in out[: s.ring_k]]

    def _prior_matches(self, kf: _Keyframe) -> list[tuple[_Keyframe, np.ndarray]]:
        """For agents in kf's graph frame that no verified match joins to it (aligned on ranges
        alone): their latest keyframe near kf in time, with the graph's current T_a_b between the
        two keyframes (latest estimates moved to the keyframe stamps by own-frame odometry), when
        within both keyframes' ring reach; up to `prior_k`, nearest first."""
        s, ev = self.settings, self.evidence
        b = kf.agent_id
        if not s.refine_range_merges or s.prior_k <= 0 or kf.sensor_kind != "lidar2d":
            return []
        open_same = [
            a
            for a, ks in self._keyframes.items()
            if a != b
            and ks
            and self.frame_of(a) == self.frame_of(b)
            and self._root(a) != self._root(b)
        ]
        if not open_same or b not in ev.tracks:
            return []
        est = self.estimates()
        if b not in est:
            return []
        out: list[tuple[float, _Keyframe, np.ndarray]] = []
        for a in open_same:
            ka = self._keyframes[a][-1]
            if a not in est or a not in ev.tracks or abs(ka.stamp_s - kf.stamp_s) > s.ring_max_dt_s:
                continue
            T_w_a = self._moved(est[a].xyt, a, est[a].stamp_s, ka.stamp_s)
            T_w_b = self._moved(est[b].xyt, b, est[b].stamp_s, kf.stamp_s)
            _append_within_reach(out, ka, kf, se2.between(T_w_a, T_w_b))
        return self._nearest(out, s.prior_k, "queued_prior")

    def _hypothesis_matches(self, kf: _Keyframe) -> list[tuple[_Keyframe, np.ndarray]]:
        """Keyframes of open agent pairs that the pair's range hypothesis puts within both
        scans' reach of `kf`, with the T_a_b it predicts; up to `hypothesis_k`, nearest first."""
        s, ev = self.settings, self.evidence
        b = kf.agent_id
        if s.hypothesis_k <= 0 or kf.sensor_kind != "lidar2d" or b not in ev.tracks:
            return []
        out: list[tuple[float, _Keyframe, np.ndarray]] = []
        P_b = ev.pose(b, kf.stamp_s)
        for a, ks in self._keyframes.items():
            if a == b or not ks or a not in ev.tracks or not self._open(a, b):
                continue
            H_a_b = self._hypothesis(a, b, kf.stamp_s)
            if H_a_b is None:
                continue
            H_P_b = se2.compose(H_a_b, P_b)
            for ka in ks:
                if abs(ka.stamp_s - kf.stamp_s) > s.hypothesis.window_s:
                    continue
                T = se2.compose(se2.inverse(ev.pose(a, ka.stamp_s)), H_P_b)
                _append_within_reach(out, ka, kf, T)
        return self._nearest(out, s.hypothesis_k, "queued_hyp")

    def _nearest(
        self, found: list[tuple[float, _Keyframe, np.ndarray]], k: int, counter: str
    ) -> list[tuple[_Keyframe, np.ndarray]]:
        """The `k` nearest of (distance, keyframe, T_a_b) candidates, counted under `counter`."""
        found.sort(key=lambda t: t[0])
        self._count(counter, min(len(found), k))
        return [(ka, T) for _, ka, T in found[:k]]

    def _hypothesis(self, a: str, b: str, now_s: float) -> np.ndarray | None:
        """H_a_b of the pair's range hypothesis, refitted when `hypothesis_every_s` old and the
        pair has new ranges (`range_hypothesis.fit_range_hypothesis`); None: no hypothesis."""
        s, ev = self.settings, self.evidence
        pair = (a, b) if a <= b else (b, a)
        count = ev.range_count(a, b)
        fitted_s, fitted_n, h = self._hypotheses.get(pair, (-np.inf, -1, None))
        if now_s - fitted_s >= s.hypothesis_every_s and count != fitted_n:
            h = fit_range_hypothesis(ev, *pair, now_s, s.hypothesis) if count else None
            self._hypotheses[pair] = (now_s, count, h)
            self._count("hypothesis_fits" if h is not None else "hypothesis_refused")
        if h is None:
            return None
        return h.H_a_b if h.agent_a == a else se2.inverse(h.H_a_b)

    def _moved(self, xyt: np.ndarray, agent: str, from_s: float, to_s: float) -> np.ndarray:
        """An estimate at from_s carried to to_s by the agent's own-frame odometry."""
        ev = self.evidence
        return se2.compose(xyt, se2.between(ev.pose(agent, from_s), ev.pose(agent, to_s)))

    # --- range-only frame hypotheses that free space confirms (`frame_hypothesis.py`)
    def _frame_hypothesis_merges(self, now_s: float) -> list[RelativePoseMeasurement]:
        """Every `every_s`, fit each pair of graph frames that range with each other: every
        frame against the world group, then the unknown frames against each other (a chain
        of unknown frames that only one of them links to the world merges as one); a pair
        whose fits pass the gates, the free-space check and agree over time gets two relative
        poses between them (the graph's merge rule takes two consistent ones)."""
        s, ev = self.settings.frame_hypothesis, self.evidence
        if not s.enabled or now_s - self._frame_round_s < s.every_s or not ev.ranges:
            return []
        self._frame_round_s = now_s
        est = self.estimates()
        groups: dict[str, list[str]] = {}
        for agent, e in est.items():
            if agent in ev.tracks:
                groups.setdefault(e.frame, []).append(agent)
        if WORLD_FRAME not in groups:
            return []
        unknown = sorted(f for f in groups if f != WORLD_FRAME)
        pairs = [(WORLD_FRAME, f) for f in unknown]
        if s.between_unknown_frames:
            pairs += [(a, b) for i, a in enumerate(unknown) for b in unknown[i + 1 :]]
        out: list[RelativePoseMeasurement] = []
        for frame_a, frame_b in pairs:
            fitted = self._fit_frames(
                now_s, est, frame_a, groups[frame_a], frame_b, groups[frame_b]
            )
            if fitted is None:
                continue
            h, (g, b) = fitted
            self.frame_log.append(h)
            self._count(f"frame_{h.verdict}")
            if h.verdict != "passed":
                continue
            passed = self._frame_passed.setdefault((frame_a, frame_b), [])
            passed.append(h)
            # no scans to test (radio, `free` None): more fits must agree
            rule = (
                s.model_copy(update={"min_agreeing": s.min_agreeing_without_scans})
                if h.free is None
                else s
            )
            if agreeing(passed, h.ref_pose_b, rule):
                out.extend(self._frame_measurements(h, est, g, b))
                passed.clear()
        return out

    def _placed(self, e: Any, agent: str, stamps_s: np.ndarray) -> np.ndarray:
        """(n, 3) poses of an agent in its graph frame at the stamps: its latest estimate `e`
        carried by its own-frame odometry (as `_moved`, vectorised)."""
        ev = self.evidence
        anchor = se2.compose(e.xyt, se2.inverse(ev.pose(agent, e.stamp_s)))
        return se2.compose(anchor, ev.poses_at(agent, np.asarray(stamps_s, float)))

    def _fit_frames(
        self,
        now_s: float,
        est: dict[str, Any],
        frame_a: str,
        group_a: list[str],
        frame_b: str,
        group_b: list[str],
    ) -> tuple[FrameHypothesis, tuple[str, str]] | None:
        """The range-only T_A_B over the last `window_s` of ranges between the agents of graph
        frames A and B, with tests (1) and (2) of `frame_hypothesis.py`, and the agent pair that
        ranged most; None when there are too few ranges or none new since the last fit."""
        s, ev = self.settings.frame_hypothesis, self.evidence
        p_a, p_b, values, sigmas = [], [], [], []
        most: tuple[int, str, str] = (0, "", "")
        for g in group_a:
            for b in group_b:
                stamps, ranges = ev.ranges_between(g, b)
                keep = (stamps >= now_s - s.window_s) & (stamps <= now_s + 1e-6)
                if not keep.any():
                    continue
                p_a.append(self._placed(est[g], g, stamps[keep]))
                p_b.append(self._placed(est[b], b, stamps[keep]))
                values.append(ranges[keep])
                sigma = 0.5 * (ev.tracks[g].spec.range_sigma_m + ev.tracks[b].spec.range_sigma_m)
                sigmas.append(np.full(int(keep.sum()), sigma))
                most = max(most, (int(keep.sum()), g, b))
        n = sum(len(v) for v in values)
        total = sum(ev.range_count(g, b) for g in group_a for b in group_b)  # new ranges?
        key = (frame_a, frame_b)
        if n < s.min_ranges or self._frame_fitted.get(key) == total:
            return None
        self._frame_fitted[key] = total
        self._count("frame_fits")
        A, B = np.concatenate(p_a), np.concatenate(p_b)
        fit = align_frames_from_ranges(
            A[:, :2], B[:, :2], np.concatenate(values), np.concatenate(sigmas)
        )
        T = np.array([fit.T_A_B.x(), fit.T_A_B.y(), fit.T_A_B.theta()])
        sigma_m = point_sigma_m(fit.cov_xyt, B[:, :2].mean(axis=0))
        sigma_rad = float(np.sqrt(max(fit.cov_xyt[2, 2], 0.0)))
        verdict = fit_verdict(fit.rms_whitened, sigma_m, sigma_rad, fit.runner_up_gap, s)
        free, nearest_m = None, float("inf")
        # a frame B that carries no lidar (radio) gives free space nothing to test: its fit
        # stays "passed" with `free` None, and more fits must agree (`_frame_hypothesis_merges`)
        if verdict == "passed" and any(self._keyframes.get(m) for m in group_b):
            scans_a = self._placed_scans(now_s, est, group_a, None)
            scans_b = self._placed_scans(now_s, est, group_b, T)
            nearest_m = _nearest_m(scans_a, scans_b)
            if s.leave_shared_views_to_scans and nearest_m <= self._reach_m():
                verdict = "near"
            elif s.leave_shared_views_to_scans and self._scan_matches_pending(
                group_a, group_b, now_s - s.window_s
            ):
                verdict = "scans"
            else:
                free = free_space_consistency(scans_a, scans_b, s.free_space)
                verdict = free_space_verdict(free, s)
        _, g, b = most
        ref = self._placed(est[b], b, np.array([now_s]))[0]
        h = FrameHypothesis(
            frame_a=frame_a,
            frame_b=frame_b,
            stamp_s=now_s,
            T_A_B=T,
            cov_xyt=np.asarray(fit.cov_xyt, float),
            ranges=n,
            rms_whitened=float(fit.rms_whitened),
            sigma_m=sigma_m,
            sigma_rad=sigma_rad,
            runner_up_gap=float(fit.runner_up_gap),
            free=free,
            verdict=verdict,
            ref_pose_b=ref,
            ref_agent_b=b,
            nearest_m=nearest_m,
        )
        return h, (g, b)

    def _scan_matches_pending(self, world: list[str], members: list[str], since_s: float) -> bool:
        """Does a kept scan match between the two groups, taken since `since_s`, wait in
        verification? (Then the scans have something to say, and the verified path is the more
        exact one: `FrameHypothesisSettings.leave_shared_views_to_scans`.)"""
        for g in world:
            for b in members:
                pending = self._pending.get((g, b) if g <= b else (b, g))
                if pending and any(
                    max(m.stamp_a_s, m.stamp_b_s) >= since_s for m in pending.matches
                ):
                    return True
        return False

    def _placed_scans(
        self, now_s: float, est: dict[str, Any], agents: list[str], T: np.ndarray | None
    ) -> list[tuple[np.ndarray, np.ndarray]]:
        """The agents' keyframe scans of the last `scan_window_s`, placed in their graph frame
        (then moved by T, when given)."""
        window = self.settings.frame_hypothesis.scan_window_s
        out: list[tuple[np.ndarray, np.ndarray]] = []
        for agent in agents:
            kfs = [k for k in self._keyframes.get(agent, []) if k.stamp_s >= now_s - window]
            if not kfs:
                continue
            poses = self._placed(est[agent], agent, np.array([k.stamp_s for k in kfs]))
            if T is not None:
                poses = se2.compose(T, poses)
            out.extend(zip(poses, (k.points_xy for k in kfs), strict=True))
        return out

    def _frame_measurements(
        self, h: FrameHypothesis, est: dict[str, Any], g: str, b: str
    ) -> list[RelativePoseMeasurement]:
        """Two relative poses between g (of frame A) and b (of frame B) implied by h, 4 s apart:
        T_g_b = X_g^-1 T_A_B X_b; T_A_B Exp(xi) X_b = T_A_B X_b Exp(Ad(X_b^-1) xi)."""
        s = self.settings
        t1 = min(est[g].stamp_s, est[b].stamp_s)
        out = []
        for t in (t1 - 4.0, t1):
            X_g = self._placed(est[g], g, np.array([t]))[0]
            X_b = self._placed(est[b], b, np.array([t]))[0]
            ad = se2.adjoint(se2.inverse(X_b))
            floor = np.diag([s.min_sigma_xy_m**2, s.min_sigma_xy_m**2, s.min_sigma_rad**2])
            cov = s.frame_hypothesis.cov_inflation * ad @ h.cov_xyt @ ad.T + floor
            out.append(
                RelativePoseMeasurement(
                    agent_a=g,
                    agent_b=b,
                    stamp_a_s=t,
                    stamp_b_s=t,
                    T_a_b_xyt=se2.between(X_g, se2.compose(h.T_A_B, X_b)),
                    cov_xyt=0.5 * (cov + cov.T),
                    confidence=1.0 - (h.free.violation_frac if h.free else 0.0),
                    # radio frames (no scans, `free` None) pass on agreeing fits instead
                    provenance="gpc:range+free_space" if h.free else "gpc:range+agreement",
                )
            )
        self._count("frame_emitted", len(out), pair=(g, b))
        return out

    def _reach_m(self) -> float:
        """Largest keyframe distance the search can align: its translation box, plus ICP's reach."""
        c = self.calibrator.config
        return float(np.sqrt(2) * c.search_radius_m + self.settings.icp_gate_m + 0.5)

    def _distance_bounds(self, a: _Keyframe, b: _Keyframe) -> tuple[float | None, float | None]:
        """Lower and upper bounds of the distance of two keyframes from the ranges (None: none)."""
        ev = self.evidence
        if a.agent_id not in ev.tracks or b.agent_id not in ev.tracks:
            return None, None
        args = (a.agent_id, a.stamp_s, b.agent_id, b.stamp_s)
        return ev.min_distance_m(*args), ev.max_distance_m(*args)

    # --- the budget: calibrate the best queued pairs
    def _spend_budget(self, stamp_s: float) -> list[RelativePoseMeasurement]:
        credit, at = self._budget
        rate = self.settings.calibrations_per_s
        credit = min(credit + rate * max(stamp_s - at, 0.0), 1.0) if at > -np.inf else 1.0
        out: list[RelativePoseMeasurement] = []
        while self._queue and credit >= 1.0:
            _, _, a, b, how = heapq.heappop(self._queue)
            if stamp_s - b.stamp_s > self.settings.queue_max_age_s:
                self._count("expired")
                continue
            if not self._open(a.agent_id, b.agent_id):
                self._count("merged_meanwhile")
                continue
            credit -= 1.0
            m = self._calibrate(a, b) if how is None else self._ring_calibrate(a, b, how)
            if m is not None:
                out.extend(self.submit(m))
        self._budget = (credit, stamp_s)
        return out

    def _calibrate(self, a: _Keyframe, b: _Keyframe) -> RelativePoseMeasurement | None:
        """T_a_b of keyframe b in keyframe a's frame, or None when ICP disagrees."""
        s = self.settings
        pair = (a.agent_id, b.agent_id)
        self._count("calibrations", pair=pair)
        rel = self.calibrator.search(a.latents, b.obs, min_coarse_g=s.min_coarse_g)
        if rel.confidence < s.min_confidence:
            self._count("low_confidence", pair=pair)
            return None
        refined = icp_refine_planar(a.points_xy, b.points_xy, rel.T_a_b)
        if refined is None:
            self._count("icp_rejected", pair=pair)
            return None
        T, cov = refined
        dyaw = abs((T[2] - rel.T_a_b[2] + np.pi) % (2 * np.pi) - np.pi)
        if np.hypot(*(T[:2] - rel.T_a_b[:2])) > s.icp_gate_m or dyaw > s.icp_gate_rad:
            self._count("icp_disagrees", pair=pair)
            return None
        floor = np.diag([s.min_sigma_xy_m**2, s.min_sigma_xy_m**2, s.min_sigma_rad**2])
        self._count("matched", pair=pair)
        return RelativePoseMeasurement(
            agent_a=a.agent_id,
            agent_b=b.agent_id,
            stamp_a_s=a.stamp_s,
            stamp_b_s=b.stamp_s,
            T_a_b_xyt=np.asarray(T, float),
            cov_xyt=s.cov_inflation * np.asarray(cov, float) + floor,
            confidence=float(rel.confidence),
            provenance=f"gpc:{b.sensor_kind}+icp",
        )

    def _ring_calibrate(
        self, a: _Keyframe, b: _Keyframe, how: tuple[Any, ...]
    ) -> RelativePoseMeasurement | None:
        """T_a_b from the range ring search (`wide_search.ring_search`) on ("ring", lo, hi), or
        from its box around a prior on ("prior", T_a_b) or a range hypothesis on ("hyp", T_a_b);
        None when nothing is accepted."""
        s = self.settings
        pair = (a.agent_id, b.agent_id)
        kind = how[0]
        self._count(f"{kind}_searches", pair=pair)
        if kind == "ring":
            found = ring_search(a.points_xy, b.points_xy, how[1], how[2], s.ring)
        else:
            box = (np.asarray(how[1], float), s.prior_box_m, s.prior_yaw_rad)
            found = ring_search(a.points_xy, b.points_xy, 0.0, 0.0, s.ring, around=box)
        if found is None or found.overlap < s.ring_min_overlap:
            self._count(f"{kind}_no_match", pair=pair)
            return None
        floor = np.diag([s.min_sigma_xy_m**2, s.min_sigma_xy_m**2, s.min_sigma_rad**2])
        self._count(f"{kind}_matched", pair=pair)
        return RelativePoseMeasurement(
            agent_a=a.agent_id,
            agent_b=b.agent_id,
            stamp_a_s=a.stamp_s,
            stamp_b_s=b.stamp_s,
            T_a_b_xyt=found.T_a_b,
            cov_xyt=s.cov_inflation * found.cov_xyt + floor,
            confidence=found.overlap,
            provenance=f"gpc:{kind}:{b.sensor_kind}+icp",
        )

    # --- verification before the graph sees a match
    def submit(self, m: RelativePoseMeasurement) -> list[RelativePoseMeasurement]:
        """A kept match enters verification: what may go to the graph now (the match itself, a
        verified clique of held matches, or nothing; module docstring)."""
        ev = self.evidence
        if m.agent_a not in ev.tracks or m.agent_b not in ev.tracks:
            self._count("emitted_unverified")
            return [m]
        pair = (m.agent_a, m.agent_b) if m.agent_a <= m.agent_b else (m.agent_b, m.agent_a)
        proven = self._verified.get(pair)
        if proven is not None:
            if agree(ev, oriented(m, proven.agent_a), proven):
                self._count("emitted", pair=pair)
                return [m]
            self._count("disagrees_with_verified", pair=pair)
            return []
        pending = self._pending.setdefault(pair, PairEvidence(pair[0], self.settings.max_pending))
        pending.add(ev, m)
        verdict = verify(ev, pending)
        self._count(f"verify_{verdict.reason}", pair=pair)
        if verdict.reason != "verified":
            return []
        self._verified[pair] = verdict.accepted[0]
        self._join(*pair)
        del self._pending[pair]
        self._count("emitted", len(verdict.accepted), pair=pair)
        log.info(
            "verified %s-%s: %d matches, range median %s m",
            *pair,
            len(verdict.accepted),
            verdict.range_median_m,
        )
        return verdict.accepted

    def _seq(self) -> int:
        self._count("queued_total")
        return self.counts["queued_total"]

    def _count(self, key: str, n: int = 1, *, pair: tuple[str, str] | None = None) -> None:
        self.counts[key] = self.counts.get(key, 0) + n
        if pair is not None:
            per = self._pair_counts.setdefault("-".join(sorted(pair)), {})
            per[key] = per.get(key, 0) + n


class GPCEstimator(GraphEstimator):
    """Method `gpc`: the graph estimator (odometry, ranges, ICP within a merged frame) fed by
    `GPCFrontEnd`, which also sees every packet's odometry and ranges (for verification)."""

    def __init__(
        self, meta: RunMeta, cfg: GPCConfig, *, frontend: GPCFrontEnd, use_icp: bool = True
    ) -> None:
        super().__init__(meta, cfg, use_ranges=True, use_icp=use_icp, frontend=frontend)
        self.frontend = frontend
        frontend.frame_of = self._frame_of
        frontend.estimates = self._graph_estimates

    def _frame_of(self, agent_id: str) -> str:
        return self.graph.merge_info(agent_id).frame

    def _graph_estimates(self) -> dict[str, Any]:
        return dict(self.graph.latest_poses())  # the front-end reads poses and frames only

    def add_agent(self, spec: AgentSpec) -> None:
        super().add_agent(spec)
        self.frontend.add_agent(spec)

    def ingest(self, packet: MeasurementPacket) -> None:
        self.frontend.record(packet)  # ignores what ingest refuses (unknown agent, old stamp)
        super().ingest(packet)

    def stats(self) -> dict[str, Any]:
        return {**super().stats(), "frontend": self.frontend.stats()}


def make_gpc_estimator(
    meta: RunMeta,
    cfg: GPCConfig,
    *,
    variant: str | None = None,
    model: Any = None,
) -> GPCEstimator:
    """Method `gpc`; `variant` "no_gumbel" / "no_gestalt" runs the shipped weights as those
    ablations; `model` replaces the shipped weights (e.g. the no_perceiver checkpoint). The
    front-end's settings are the config's `frontend` section."""
    frontend = GPCFrontEnd(cfg, model=model, variant=variant)
    return GPCEstimator(meta, cfg, frontend=frontend)


def _append_within_reach(
    out: list[tuple[float, _Keyframe, np.ndarray]], ka: _Keyframe, kb: _Keyframe, T: np.ndarray
) -> None:
    """Keep (distance, ka, T_a_b) if b, at T_a_b from a, is within both scans' ring reach."""
    d = float(np.hypot(T[0], T[1]))
    if d <= min(ka.ring_reach_m, kb.ring_reach_m):
        out.append((d, ka, T))


def _nearest_m(
    scans_a: list[tuple[np.ndarray, np.ndarray]], scans_b: list[tuple[np.ndarray, np.ndarray]]
) -> float:
    """Smallest distance between a scan pose of one list and one of the other (inf: none)."""
    if not scans_a or not scans_b:
        return float("inf")
    pa = np.array([p[:2] for p, _ in scans_a])
    pb = np.array([p[:2] for p, _ in scans_b])
    return float(np.sqrt(((pa[:, None, :] - pb[None, :, :]) ** 2).sum(axis=-1).min()))
