"""Graph methods: packets -> factors of the iSAM2 fleet graph (eq. (16)-(19)).

`GraphEstimator` is the online estimator behind `odom-range`, `odom-range-icp` and `gpc`:
- eq. (1)/(16) odometry between factors, with Q from `odometry_increment` for the wheels or the
  scan odometry's model (`fusion.odometry_source`, below);
- eq. (3)/(17) inter-agent ranges;
- range-bearing to agents and to known landmarks (the measurement model h_i against a known map);
- optional 2D ICP relative poses (intra-agent loops and inter-agent), and an optional front-end
  whose relative poses are eq. (18)'s x_ij^*;
- with a known map M (`fusion.use_map`), the measurement model h_i of eq. (2)/(17): RSSI against
  the known beacons (radio; by default, once the fleet's world frame is the map's and the run has
  a wall map) and, under "all", scan-to-map ICP as absolute pose factors (lidar2d);
- odometry (`fusion.odometry_source`): for lidar2d agents by default scan-to-local-map ICP seeded
  by the wheels (`lidar_odometry.ScanOdometry`), for lidar3d agents optionally KISS-ICP, for the
  others (and packets without a scan) the wheels;
- optional injection of false inter-agent relative poses, to measure robustness.

Bounded cost on long runs: keyframing and range thinning always (the default); with
`fusion.window_s` set, the graph is also re-anchored every window: each agent's latest pose and
marginal covariance become the prior of a fresh graph and the finished window's estimates are
frozen. Re-anchoring drops the cross-agent correlations of the marginals (each agent gets an
independent prior), which is the price of constant memory; `gpc bench long` measures both.

The world frame (`fusion.world_anchor`): registered start poses define it. A fleet with no
world reference at all (no start pose, no known landmark, no map) would have none, and so
nothing to merge into; under `auto` (the default) its first agent to start is then put at the
world origin with the prior of a known start, as evo's `--align_origin` and multi-robot SLAM
systems put the first robot (Swarm-SLAM, Kimera-Multi). The others merge into its frame as they
would into a surveyed one; `stats()["world_anchor"]` names it, and the metrics compare against
the truth seen from that agent's true pose at that stamp (`metrics.truth_in_world_of`). Whether
a fleet is anchored is decided at its first packet, from the agents registered by then
(`world_anchored_by`); a start pose registered later would be read in the wrong frame, so
`add_agent` refuses it (`start_pose_refusal`), and the service refuses it before storing it.

Packets from different agents arrive interleaved; the graph needs every agent's odometry up to a
stamp before the ranges of that stamp. Packets are therefore buffered by stamp and a stamp is
applied once every agent has reached it, or once the newest stamp seen is `sync_window_s` later
(a silent agent does not stall the fleet). `trajectories()` applies what is left.
"""

from __future__ import annotations

import bisect
import itertools
import logging
import math
from collections import defaultdict
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from api.errors import InputError
from api.schemas import (
    AgentSpec,
    Lidar2DParams,
    Lidar3DParams,
    MeasurementPacket,
    RadioParams,
    RangeBearing,
    Scan,
    ScanOdometryNoise,
)
from gpc_server import se2
from gpc_server.config import GPCConfig
from gpc_server.lidar_odometry import (
    KissOdometry,
    ScanOdometry,
    odometry_from_scans,
    repeatable_match,
)
from gpc_server.methods.base import AgentEstimate
from gpc_server.odometry import odometry_increment
from gpc_server.runlog import RunMeta
from gpc_server.sim.sensors import walls_crossed
from gpc_server.sim.worlds import World
from gpc_server.trajectory import Trajectory
from graph import factors, gating
from graph.batch import solve_gnc, solve_lm
from graph.config import ScanMatchConfig
from graph.fleet_graph import FleetGraph
from graph.lie import as_xyt, inverse_cov_xyt, pose2, symmetric
from graph.scan_matching import ScanMatch, ranges_to_points
from graph.types import RelativePoseMeasurement, to_stamp_us

_log = logging.getLogger(__name__)
# cross-frame ICP starts from Scan Context's (0, 0, yaw): a coarser first level (1.2 m reach)
_CROSS_FRAME_ICP = ScanMatchConfig(voxel_sizes_m=(0.4, 0.2, 0.1, 0.05))
# uncertain loops kept per agent while they wait for a consistent partner (`_verify_loops`:
# a clique search over all of them at each arrival); the oldest go to the final batch only
_PENDING_LOOPS = 16

# `fusion.two_way_ranges = "combine"`: two ranges of one pair at one stamp agree when they are
# within this many sigmas of their difference (sqrt(sigma_1^2 + sigma_2^2)), a 3-sigma test
TWO_WAY_AGREE_SIGMAS = 3.0


def combine_two_way_ranges(
    ranges: list[tuple[str, str, float, float]],
) -> list[tuple[str, str, float, float] | None]:
    """A stamp's ranges (agent, to_agent, range_m, sigma_m) in order, each pair's made one.

    The first range of an unordered pair takes every later range of that pair that agrees with
    the mean so far (within `TWO_WAY_AGREE_SIGMAS` of their difference's sigma): their
    inverse-variance mean sum(d_k / s_k^2) / sum(1 / s_k^2) with sigma (sum(1 / s_k^2))^-1/2, the
    maximum-likelihood distance of independent Gaussian ranges of one distance. Those later
    ranges read None. One that disagrees stays as it was (the graph's thinning then drops it, as
    it dropped every second range before), so where the first range is the outlier it is kept,
    as under "first": nothing is averaged with an outlier, but the first is not judged.
    Eq. (3) is one range per pair and stamp; two-way ranging measures it twice."""
    out: list[tuple[str, str, float, float] | None] = list(ranges)
    first: dict[frozenset[str], int] = {}
    for k, (a, b, range_m, sigma_m) in enumerate(ranges):
        pair = frozenset((a, b))
        if pair not in first:
            first[pair] = k
            continue
        j = first[pair]
        a0, b0, mean_m, mean_sigma_m = out[j]  # type: ignore[misc]
        if abs(range_m - mean_m) > TWO_WAY_AGREE_SIGMAS * math.hypot(mean_sigma_m, sigma_m):
            continue
        # the weights 1 / s^2 as ratios of sigmas: no overflow or underflow for any sigma > 0
        ratio = sigma_m / mean_sigma_m
        to_new = 1.0 / (1.0 + ratio * ratio)  # a product overflows to inf, ** would raise
        mean = mean_m + to_new * (range_m - mean_m)
        out[j] = (a0, b0, mean, mean_sigma_m * (sigma_m / math.hypot(mean_sigma_m, sigma_m)))
        out[k] = None
    return out


class FrontEnd(Protocol):
    """A source of relative poses from scans (the learned GPC front-end plugs in here)."""

    def observe(
        self, agent_id: str, stamp_s: float, scan: Scan, spec: AgentSpec
    ) -> list[RelativePoseMeasurement]: ...


@dataclass
class _ScanKeyframe:
    agent_id: str
    stamp_s: float
    points_xy: np.ndarray
    xyt_at_store: np.ndarray  # estimate when stored (or refreshed): the ICP initial guess later
    index: int = 0  # position among the agent's stored scans
    descriptor: np.ndarray | None = None  # Scan Context, for cross-frame place recognition


@dataclass
class _AgentLog:
    spec: AgentSpec
    started: bool = False
    last_applied_us: int = -1
    # per applied packet: stamp, body increment since the previous packet, its covariance
    stamps_s: list[float] = field(default_factory=list)
    deltas: list[np.ndarray] = field(default_factory=list)
    covs: list[np.ndarray] = field(default_factory=list)
    last_scan_xyt: np.ndarray | None = None
    last_map_s: float = -np.inf
    kiss: KissOdometry | None = None
    kiss_ready: bool = False  # the previous packet's scan was registered
    scan_odometry: ScanOdometry | None = None
    sighting_anchor: int | None = None  # index into stamps_s of the last sighting keyframe
    # `fusion.icp_loop_verify_sigma_m`: the stretch since the agent's last loop back into the
    # map (its start stamp) and the covariance of the latest pose relative to that loop's end
    stretch_start_s: float = -np.inf
    drift_cov: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))


class GraphEstimator:
    """Online fleet estimator over `graph.fleet_graph.FleetGraph`."""

    def __init__(
        self,
        meta: RunMeta,
        cfg: GPCConfig,
        *,
        use_ranges: bool = True,
        use_icp: bool = False,
        frontend: FrontEnd | None = None,
    ) -> None:
        self._cfg, self._fusion = cfg, cfg.fusion
        self._meta = meta
        self._graph = FleetGraph(cfg.graph)
        self._use_ranges, self._use_icp, self._frontend = use_ranges, use_icp, frontend
        self._agents: dict[str, _AgentLog] = {}
        self._pending: dict[int, dict[str, MeasurementPacket]] = defaultdict(dict)
        self._newest_us = -1
        self._scans: list[_ScanKeyframe] = []
        self._agent_scans: dict[str, list[_ScanKeyframe]] = defaultdict(list)
        self._rejected: list[RelativePoseMeasurement] = []
        self._places: list[RelativePoseMeasurement] = []  # unverified cross-frame matches
        # uncertain same-frame loops waiting for a consistent partner, per agent of the new end
        self._loops: dict[str, list[RelativePoseMeasurement]] = defaultdict(list)
        self._stored_since_refresh = 0
        self._merges_at_refresh = 0
        self._counts: dict[str, int] = defaultdict(int)
        self._rng = np.random.default_rng(self._fusion.false_factor_seed)
        self._landmarks = meta.landmarks_xy_m or {}
        self._frozen: dict[str, list[Trajectory]] = defaultdict(list)
        self._window_start_s: float | None = None
        self._retired_counts: dict[str, int] = defaultdict(int)
        # decided at the first packet (`world_anchored_by`; None before it): is the first agent
        # to start the world? Then (agent, stamp_s) names it once it started
        self._anchored: bool | None = None
        self._world_anchor: tuple[str, float] | None = None
        # the known map M: its wall points for scan-to-map ICP, its walls for the wall loss of
        # the RSSI factors (`_apply_map`)
        mode = self._fusion.use_map
        walls = (
            np.asarray(meta.map_walls_xy_m, dtype=float)
            if mode != "off" and meta.map_walls_xy_m
            else None
        )
        # "radio" needs the walls known (an empty list: known, none); "all" takes none as none
        self._radio_map = mode == "all" or (mode == "radio" and meta.map_walls_xy_m is not None)
        self._map_xy = (
            None
            if walls is None or mode != "all"
            else _map_points(walls, self._fusion.map_point_spacing_m)
        )
        self._map_world = (
            None if walls is None else World("map", walls, (0.0,) * 4, np.zeros((0, 4)))
        )

    @property
    def graph(self) -> FleetGraph:
        """The current FleetGraph (read access for front-ends: frames, merges, estimates); a
        window restart (`fusion.window_s`) replaces it, so read it anew each time."""
        return self._graph

    # --- Estimator protocol ------------------------------------------------------------------

    def add_agent(self, spec: AgentSpec) -> None:
        if spec.agent_id in self._agents:
            raise InputError(f"agent {spec.agent_id!r} is already registered")
        refusal = self.start_pose_refusal(spec, bool(self._anchored))
        if refusal is not None:
            raise InputError(refusal)
        log = _AgentLog(spec)
        if odometry_from_scans(self._fusion.odometry_source, spec.sensor.kind):
            if isinstance(spec.sensor, Lidar3DParams):
                log.kiss = KissOdometry(spec.sensor)
            elif isinstance(spec.sensor, Lidar2DParams):
                noise = spec.scan_odometry_noise or ScanOdometryNoise(
                    sigma_xy_m=self._fusion.scan_odometry_sigma_xy_m,
                    sigma_theta_rad=self._fusion.scan_odometry_sigma_theta_rad,
                )
                log.scan_odometry = ScanOdometry(
                    spec.sensor, sigma_xy_m=noise.sigma_xy_m, sigma_theta_rad=noise.sigma_theta_rad
                )
        self._agents[spec.agent_id] = log

    def ingest(self, packet: MeasurementPacket) -> None:
        log = self._agents.get(packet.agent_id)
        if log is None:
            raise InputError(f"agent {packet.agent_id!r} is not registered: register it first")
        stamp_us = to_stamp_us(packet.stamp_s)
        if stamp_us <= log.last_applied_us:
            raise InputError(
                f"packet of {packet.agent_id!r} at {packet.stamp_s} s is older than its last "
                "applied stamp: send each agent's packets in stamp order"
            )
        if self._anchored is None:
            self._anchored = self.world_anchored_by(log.spec for log in self._agents.values())
        self._pending[stamp_us][packet.agent_id] = packet
        self._newest_us = max(self._newest_us, stamp_us)
        self._apply_ready()

    def latest(self) -> dict[str, AgentEstimate]:
        return {
            a: AgentEstimate(a, e.stamp_s, e.xyt, e.cov_xyt, e.frame, e.merge_state)
            for a, e in self._graph.latest_estimates().items()
        }

    def trajectories(self) -> dict[str, Trajectory]:
        self._apply_ready(flush=True)
        self._retire_pending_loops()
        solved = self._batch_solution() if self._fusion.batch != "none" else None
        return {
            a: _concatenate([*self._frozen[a], *filter(None, [self._trajectory(a, solved)])])
            for a, log in self._agents.items()
            if log.started
        }

    def stats(self) -> dict[str, Any]:
        counts = dict(self._retired_counts)
        for k, v in {**self._graph.counts(), **self._counts}.items():
            counts[k] = counts.get(k, 0) + v
        started = [a for a, g in self._agents.items() if g.started]
        merges = {a: self._graph.merge_info(a).state for a in started}
        # merge_state says "merged" only in the world frame: agents of a split log that merged
        # into one another's frame stay "unmerged" there, `frames` shows which frame each is in
        frames = {a: self._graph.merge_info(a).frame for a in started}
        anchor = self._world_anchor
        return {
            "counts": counts,
            "merge_state": merges,
            "frames": frames,
            "world_anchor": None if anchor is None else {"agent": anchor[0], "stamp_s": anchor[1]},
        }

    def world_anchored_by(self, registered: Iterable[AgentSpec]) -> bool:
        """Is a fleet whose first packet comes with `registered` agents put in its first agent's
        start frame (`fusion.world_anchor`, module docstring)? `auto`: when none of them has a
        start pose, the run knows no landmark, and neither the map nor radio factors are used.
        It reads only the config and the run's meta, so the service asks it as it accepts the
        first packet, before the estimator sees it."""
        mode = self._fusion.world_anchor
        if mode != "auto":
            return mode == "first_agent"
        world_reference = (
            any(spec.start_pose is not None for spec in registered)
            or bool(self._landmarks)
            or self._fusion.use_map == "all"
            or self._cfg.frontend.radio_factors
        )
        return not world_reference

    def start_pose_refusal(self, spec: AgentSpec, anchored: bool) -> str | None:
        """Why registering `spec` is refused, or None: under `auto`, a fleet anchored at its first
        packet (`world_anchored_by`) reads every pose in its first agent's start frame, so a start
        pose registered after that packet, given in some other world frame, would be misread.
        `anchored` is `world_anchored_by`'s answer at the first packet (False before it), so the
        service can check a registration before storing it."""
        if spec.start_pose is None or not anchored or self._fusion.world_anchor != "auto":
            return None
        first = "" if self._world_anchor is None else f" ({self._world_anchor[0]!r})"
        return (
            f"agent {spec.agent_id!r} registers a start pose after the fleet's first packet, and "
            "no agent registered before that packet had one: the fleet's world frame is the start "
            f"of its first agent to start{first} (fusion.world_anchor=auto), where a start pose "
            "given in another frame would be misread. Register agents with start poses before "
            "the first packet, set fusion.world_anchor=first_agent to read start poses in the "
            f"first agent's frame, or register {spec.agent_id!r} without a start pose"
        )

    def _anchors_world(self, spec: AgentSpec) -> bool:
        """Does this agent, starting now without a start pose, define the world frame?
        (`fusion.world_anchor`, module docstring: only the first agent to start can.)"""
        if spec.start_pose is not None or not self._anchored:
            return False
        return not any(log.started for log in self._agents.values())

    # --- applying stamps ---------------------------------------------------------------------

    def _apply_ready(self, flush: bool = False) -> None:
        window_us = to_stamp_us(self._fusion.sync_window_s)
        while self._pending:
            stamp_us = min(self._pending)
            reached = all(
                log.last_applied_us >= stamp_us or self._has_packet_at_or_after(a, stamp_us)
                for a, log in self._agents.items()
            )
            if not (flush or reached or self._newest_us - stamp_us >= window_us):
                return
            self._apply_stamp(stamp_us, self._pending.pop(stamp_us))

    def _has_packet_at_or_after(self, agent_id: str, stamp_us: int) -> bool:
        return any(agent_id in pk for s, pk in self._pending.items() if s >= stamp_us)

    def _apply_stamp(self, stamp_us: int, packets: dict[str, MeasurementPacket]) -> None:
        """One stamp of the fleet: every agent's motion, then the inter-agent measurements.

        The odometry goes to the graph as one `FleetGraph.add_step` (one compiled call for the
        fleet), and the ranges join it when nothing else of the stamp must come between them
        (range-bearings, landmark ranges, injected false factors, an agent without motion at the
        stamp): the graph is then the one the per-packet calls give, bit for bit, in either case.
        """
        ordered = [packets[a] for a in self._agents if a in packets]
        stamp_s = ordered[0].stamp_s  # the sender's float stamp, not a rounded copy
        rows: list[tuple[str, np.ndarray, np.ndarray]] = []
        for p in ordered:
            self._apply_motion(p, stamp_s, rows)
        here = {p.agent_id for p in ordered}
        moved = {a for a, log in self._agents.items() if log.last_applied_us == stamp_us}
        stamp_ranges, unsynchronised = self._stamp_ranges(ordered, here)
        two_way = self._fusion.two_way_ranges
        if two_way != "first":
            combined = combine_two_way_ranges(stamp_ranges)
            self._counts["ranges_two_way_combined"] += sum(r is None for r in combined)
        else:
            combined = list(stamp_ranges)
        # "combine_after_fit": the merge fits read a combined range's first direction
        fit_of = [
            None if c is None or c is r or two_way != "combine_after_fit" else (r[2], r[3])
            for c, r in zip(combined, stamp_ranges, strict=True)
        ]
        ranges = [r for r in combined if r is not None]
        fits = [f for c, f in zip(combined, fit_of, strict=True) if c is not None]
        together = (
            self._fusion.false_factor_fraction <= 0
            and not any(p.range_bearings or p.landmark_ranges for p in ordered)
            and all(a in moved and b in moved for a, b, _, _ in ranges)
        )
        self._graph.add_step(
            self._graph.step_packets(
                stamp_s,
                rows,
                ranges if together else (),
                fits if together and any(fits) else None,
            )
        )
        if together and unsynchronised:
            self._counts["ranges_unsynchronised"] += unsynchronised
        if not together:
            # `_stamp_ranges`' order: packets, then each packet's ranges
            kept = zip(combined, fit_of, strict=True)
            for p in ordered:
                self._apply_inter_agent(p, stamp_s, here, kept)
        self._graph.update()
        if (
            self._use_icp
            or self._frontend is not None
            or any(p.scan is not None and self._uses_map(p.agent_id) for p in ordered)
        ):
            estimates = self._graph.latest_poses()  # a scan needs where, not how sure
            for p in ordered:
                if p.scan is not None:
                    self._apply_scan(p, stamp_s, estimates)
            self._graph.update()
        self._maybe_reanchor(stamp_s)

    def _maybe_reanchor(self, stamp_s: float) -> None:
        """Start a fresh graph from the latest marginals once a window is full (see above)."""
        window = self._fusion.window_s
        if window is None:
            return
        if self._window_start_s is None:
            self._window_start_s = stamp_s
        started = [a for a, log in self._agents.items() if log.started]
        if stamp_s - self._window_start_s < window or any(
            self._graph.merge_info(a).state != "merged" for a in started
        ):
            return
        latest = self._graph.latest_estimates()
        for a in started:
            seg = self._trajectory(a, None)
            if seg is not None:
                self._frozen[a].append(seg)
            log = self._agents[a]
            log.stamps_s, log.deltas, log.covs = [], [], []
            log.sighting_anchor = None
        for k, v in self._graph.counts().items():
            self._retired_counts[k] += v
        self._graph = FleetGraph(self._cfg.graph)
        for a in started:
            e = latest[a]
            self._graph.add_agent(a, e.xyt, stamp_s=e.stamp_s, start_cov_xyt=e.cov_xyt)
        self._graph.update()
        self._window_start_s = stamp_s
        self._counts["reanchors"] += 1

    def _stamp_ranges(
        self, ordered: list[MeasurementPacket], here: set[str]
    ) -> tuple[list[tuple[str, str, float, float]], int]:
        """The stamp's agent-to-agent ranges in packet order, as `add_range` takes them, and how
        many name an agent without a packet at the stamp (`_apply_inter_agent` skips those)."""
        out, skipped = [], 0
        for p in ordered if self._use_ranges else []:
            default = self._agents[p.agent_id].spec.range_sigma_m
            for r in p.ranges:
                if r.to_agent not in here or r.to_agent not in self._agents:
                    skipped += 1
                else:
                    out.append((p.agent_id, r.to_agent, r.range_m, r.sigma_m or default))
        return out, skipped

    def _apply_motion(
        self, p: MeasurementPacket, stamp_s: float, rows: list[tuple[str, np.ndarray, np.ndarray]]
    ) -> None:
        """An agent's motion at a stamp: registered in the graph at its first packet, else its
        odometry appended to `rows` (the stamp's `add_step`)."""
        log = self._agents[p.agent_id]
        kiss_step = self._kiss_step(log, p) or self._scan_step(log, p)
        if not log.started:
            sp = log.spec.start_pose
            start = None if sp is None else np.array([sp.x, sp.y, sp.theta])
            start_cov = self._declared_start_cov(log.spec)
            if self._anchors_world(log.spec):
                start, start_cov = np.zeros(3), None
                self._world_anchor = (p.agent_id, stamp_s)
            if rows:  # the odometry before it first, in packet order (the graph's factor order)
                self._graph.add_step(self._graph.step_packets(stamp_s, rows))
                rows.clear()
            self._graph.add_agent(p.agent_id, start, stamp_s=stamp_s, start_cov_xyt=start_cov)
            log.started = True
            log.stretch_start_s = stamp_s
            delta, cov = np.zeros(3), np.zeros((3, 3))
        elif kiss_step is not None:
            delta, cov = kiss_step
            rows.append((p.agent_id, delta, cov))
            self._counts["odometry_kiss_icp" if log.kiss else "odometry_scan_icp"] += 1
        elif p.odometry is None:
            self._counts["packets_without_odometry"] += 1
            return
        else:
            delta, cov = odometry_increment(p.odometry, log.spec.odometry_noise)
            rows.append((p.agent_id, delta, cov))
        log.last_applied_us = to_stamp_us(stamp_s)
        log.stamps_s.append(stamp_s)
        log.deltas.append(delta)
        log.covs.append(cov)
        if self._fusion.icp_loop_verify_sigma_m is not None:
            ad = se2.adjoint(se2.inverse(delta))
            log.drift_cov = ad @ log.drift_cov @ ad.T + cov

    def _kiss_step(
        self, log: _AgentLog, p: MeasurementPacket
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """KISS-ICP increment when this and the previous packet both carry a lidar3d scan."""
        if log.kiss is None:
            return None
        if p.scan is None or p.scan.ranges_m is None:
            log.kiss_ready = False
            return None
        step = log.kiss.register(p.scan.ranges_m)
        ready, log.kiss_ready = log.kiss_ready, True
        return step if ready else None

    def _scan_step(
        self, log: _AgentLog, p: MeasurementPacket
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """Scan-to-local-map ICP increment of a lidar2d scan, seeded by the wheel increment."""
        if log.scan_odometry is None:
            return None
        wheel = wheel_cov = None
        if p.odometry is not None:
            wheel, wheel_cov = odometry_increment(p.odometry, log.spec.odometry_noise)
        if p.scan is None or p.scan.ranges_m is None:
            log.scan_odometry.coast(wheel)  # this packet's motion is the wheels' (the caller's)
            return None
        return log.scan_odometry.register(p.scan.values(), wheel, wheel_cov)

    def _apply_inter_agent(
        self,
        p: MeasurementPacket,
        stamp_s: float,
        here: set[str],
        kept: Iterator[tuple[tuple[str, str, float, float] | None, tuple[float, float] | None]],
    ) -> None:
        """One packet's inter-agent measurements, one call each; its ranges as `kept` (the
        stamp's `_stamp_ranges`, two-way pairs combined, each with what the merge fits read)
        has them: None for a range combined into an earlier one."""
        if self._use_ranges:
            for r in p.ranges:
                if r.to_agent not in here or r.to_agent not in self._agents:
                    self._counts["ranges_unsynchronised"] += 1
                    continue
                one, fit = next(kept)
                if one is None:
                    continue
                _, _, range_m, sigma = one
                outcome = self._graph.add_range(
                    p.agent_id, r.to_agent, stamp_s, range_m, sigma, fit
                )
                if outcome != "thinned":
                    self._inject_false_factors(stamp_s, here)
        for rb in p.range_bearings:
            self._apply_range_bearing(p.agent_id, stamp_s, rb, here)
        for lr in p.landmark_ranges if self._use_ranges else []:
            if lr.landmark_id not in self._landmarks:
                self._counts["landmark_ranges_unknown_landmark"] += 1
                continue
            sigma = lr.sigma_m or self._agents[p.agent_id].spec.range_sigma_m
            self._graph.add_landmark_range(
                p.agent_id,
                stamp_s,
                np.asarray(self._landmarks[lr.landmark_id]),
                lr.range_m,
                sigma_m=sigma,
            )

    def _apply_range_bearing(
        self, agent_id: str, stamp_s: float, rb: RangeBearing, here: set[str]
    ) -> None:
        """Range-bearing to a known landmark (h_i against the map M) or to another agent."""
        sig_r = rb.sigma_range_m or self._fusion.range_bearing_sigma_range_m
        sig_b = rb.sigma_bearing_rad or self._fusion.range_bearing_sigma_bearing_rad
        if rb.landmark_id is not None:
            if rb.landmark_id not in self._landmarks:
                self._counts["range_bearings_unknown_landmark"] += 1
                return
            at_s, r, b, sig_r, sig_b = self._sighting_frame(
                agent_id, stamp_s, rb.range_m, rb.bearing_rad, sig_r, sig_b
            )
            outcome = self._graph.add_landmark_range_bearing(
                agent_id,
                at_s,
                np.asarray(self._landmarks[rb.landmark_id]),
                r,
                b,
                sigma_range_m=sig_r,
                sigma_bearing_rad=sig_b,
            )
        elif rb.to_agent in here:
            outcome = self._graph.add_range_bearing(
                agent_id,
                str(rb.to_agent),
                stamp_s,
                rb.range_m,
                rb.bearing_rad,
                sigma_range_m=sig_r,
                sigma_bearing_rad=sig_b,
            )
        else:
            outcome = "unsynchronised"
        self._counts[f"range_bearing_{outcome}"] += 1

    def _sighting_frame(
        self, agent_id: str, stamp_s: float, r: float, b: float, sig_r: float, sig_b: float
    ) -> tuple[float, float, float, float, float]:
        """(stamp, range, bearing, sigmas) of a landmark sighting on the pose it attaches to.

        With `fusion.landmark_attach_s` > 0, a sighting up to that long after the agent's last
        sighting keyframe is moved into that keyframe's body frame through the odometry
        composed since (`move_range_bearing`, covariance included), instead of forcing a new
        keyframe: MRCLAM sees a landmark 3.5 times a second per robot."""
        log = self._agents[agent_id]
        window = self._fusion.landmark_attach_s
        k = log.sighting_anchor
        now = len(log.stamps_s) - 1
        if now < 0 or to_stamp_us(log.stamps_s[now]) != to_stamp_us(stamp_s):
            log.sighting_anchor = None  # this packet brought no odometry: no pose to attach to
            return stamp_s, r, b, sig_r, sig_b
        if window <= 0 or k is None or stamp_s - log.stamps_s[k] > window or k == now:
            log.sighting_anchor = now
            return stamp_s, r, b, sig_r, sig_b
        T, cov = _chain(np.zeros(3), np.zeros((3, 3)), log.deltas[k + 1 :], log.covs[k + 1 :])
        self._counts["landmark_sightings_attached"] += 1
        return (log.stamps_s[k], *move_range_bearing(r, b, sig_r, sig_b, T, cov))

    # --- scans: ICP and the front-end ----------------------------------------------------------

    def _apply_scan(self, p: MeasurementPacket, stamp_s: float, estimates: dict[str, Any]) -> None:
        assert p.scan is not None
        log = self._agents[p.agent_id]
        if self._frontend is not None:
            for m in self._frontend.observe(p.agent_id, stamp_s, p.scan, log.spec):
                self._add_relative_pose(m)
        if self._uses_map(p.agent_id) and stamp_s - log.last_map_s >= self._fusion.map_every_s:
            log.last_map_s = stamp_s
            self._apply_map(p, stamp_s, estimates[p.agent_id].xyt)
        if not self._use_icp or not isinstance(log.spec.sensor, Lidar2DParams):
            return
        est = estimates[p.agent_id]
        moved = log.last_scan_xyt is None or (
            np.hypot(*(est.xyt[:2] - log.last_scan_xyt[:2])) > self._fusion.icp_keyframe_distance_m
        )
        if not moved:
            return
        log.last_scan_xyt = est.xyt
        sensor = log.spec.sensor
        points = ranges_to_points(
            p.scan.values(),
            sensor.beam_angles_rad(),
            range_min_m=sensor.range_min_m,
            range_max_m=sensor.range_max_m,
        )
        mine = self._agent_scans[p.agent_id]
        new = _ScanKeyframe(p.agent_id, stamp_s, points, est.xyt, len(mine))
        self._maybe_refresh_scan_poses()
        matched = False
        for old in self._icp_candidates(new, estimates):
            matched = self._match(old, new) or matched
        if self._fusion.icp_cross_frame:
            lost = self._lost(p.agent_id)
            self._match_places(new, estimates, same_frame=not matched or lost)
        self._scans.append(new)
        mine.append(new)

    def _match_places(
        self, new: _ScanKeyframe, estimates: dict[str, Any], *, same_frame: bool
    ) -> None:
        """Place recognition (`_place_match`) against the stored scans of other frames; an
        accepted match is a cross-frame candidate (`_verify_places`). With `same_frame`
        (the proximity search found no ICP match, or only uncertain ones that wait for
        verification, `_loop_is_uncertain`) also against the scans of the own frame
        (own ones at least `icp_loop_min_age_s` old): after a long excursion the estimate is
        too far off for ICP from it (on split Intel agent r3 came back 1.6 m / 5.7 deg off
        after 40 s alone; no ICP from the estimate converged and then wrong ones did), while
        Scan Context does not depend on the estimate. Such a loop goes through the ordinary
        gate; refused, it still reaches the final GNC (`fusion.batch_rejected_loops`)."""
        from frontend_model import scan_context as sc

        pts3 = np.c_[new.points_xy, np.zeros(len(new.points_xy))]
        new.descriptor = sc.describe(pts3, sc.ScanContextConfig(), mount_height_m=None)
        frame = estimates[new.agent_id].frame
        others = [o for o in self._scans if estimates[o.agent_id].frame != frame]
        found = self._place_match(new, others, "place")
        if found is not None:
            old, res = found
            self._places.append(self._icp_measurement(old, new, res, provenance="scan-context+icp"))
            del self._places[: -self._cfg.graph.merge_buffer_size]
            self._verify_places()
        if not same_frame:
            return
        age = self._fusion.icp_loop_min_age_s
        own = [
            o
            for o in self._scans
            if estimates[o.agent_id].frame == frame
            and (o.agent_id != new.agent_id or new.stamp_s - o.stamp_s >= age)
        ]
        found = self._place_match(new, own, "place_loop")
        if found is not None:
            old, res = found
            self._add_icp_match(old, new, res, provenance="scan-context+icp")

    def _place_match(
        self, new: _ScanKeyframe, pool: list[_ScanKeyframe], what: str
    ) -> tuple[_ScanKeyframe, ScanMatch] | None:
        """The stored scan of `pool` nearest in Scan Context (ring keys, then the column-shift
        distance, which gives the yaw), refined by coarse-to-fine ICP from (0, 0, yaw);
        None unless ICP accepts it with `icp_cross_min_fitness`."""
        from frontend_model import scan_context as sc

        fz = self._fusion
        pool = [o for o in pool if o.descriptor is not None]
        descriptors = [o.descriptor for o in pool if o.descriptor is not None]
        if not pool or new.descriptor is None:
            return None
        i = sc.ScanContextIndex(descriptors, sc.ScanContextConfig()).query(new.descriptor)[0]
        old = pool[i]
        guess, d = sc.relative_pose(descriptors[i], new.descriptor)  # T_old_new = (0, 0, yaw)
        self._counts[f"{what}_queries"] += 1
        if d > fz.icp_cross_max_distance:
            return None
        res = repeatable_match(
            new.points_xy, self._submap(old), initial_xyt=guess, config=_CROSS_FRAME_ICP
        )
        self._counts[f"{what}_icp_matches"] += 1
        if not res.accepted or res.fitness < fz.icp_cross_min_fitness:
            self._counts[f"{what}_icp_failed"] += 1
            return None
        return old, res

    def _verify_places(self) -> None:
        """PCM over all buffered place matches (Scan Context + ICP) between two frames, not
        only those agreeing with the newest: the largest pairwise-consistent set (the same
        chi-square test as `FleetGraph`'s merge) goes to the graph, which merges on it, only
        if it has `graph.merge_min_consistent` members and no rival set of matches that
        disagrees with it is as large. On Intel split in 4, 180-degree flips in its
        symmetric corridors came in pairs that agreed with each other (two flips, 2.1 and
        0.8 m off, merged agent r1 wrongly: 2.04 m relation error), while the two correct
        matches of the same frames waited unseen because neither was the newest. Re-checked
        after every merge (frames change); matches whose frames have merged go through the
        graph's ordinary gate, which refuses the flips."""
        while True:
            frame = {
                a: self._graph.merge_info(a).frame for a, g in self._agents.items() if g.started
            }
            intra = [m for m in self._places if frame[m.agent_a] == frame[m.agent_b]]
            self._places = [m for m in self._places if frame[m.agent_a] != frame[m.agent_b]]
            for m in intra:
                self._add_relative_pose(m)
            if intra:
                continue
            if not self._merge_verified_places(frame):
                return

    def _merge_verified_places(self, frame: dict[str, str]) -> bool:
        """Send the best verified set of one frame pair to the graph; True if it merged."""
        need = self._cfg.graph.merge_min_consistent
        pairs: dict[tuple[str, str], list[RelativePoseMeasurement]] = defaultdict(list)
        for m in self._places:
            fa, fb = frame[m.agent_a], frame[m.agent_b]
            pairs[(fa, fb) if fa <= fb else (fb, fa)].append(m)
        ends = _EndPoses(self)
        threshold = gating.chi2_threshold(self._cfg.graph.gate_probability, 3)
        for (frame_a, _), matches in sorted(pairs.items()):
            if len(matches) < need:
                continue
            implied = [ends.implied_transform(m, frame_a) for m in matches]
            ok = np.array(
                [
                    [gating.frame_transforms_distance_sq(*t1, *t2) <= threshold for t2 in implied]
                    for t1 in implied
                ]
            )
            best = verified_clique(ok, need)
            if best is None:
                self._counts["place_merges_deferred"] += 1
                continue
            chosen = [matches[i] for i in best]
            self._places = [m for m in self._places if all(m is not c for c in chosen)]
            for m in chosen:
                self._add_relative_pose(m)
            self._counts["place_merges_verified"] += 1
            return True
        return False

    def _maybe_refresh_scan_poses(self) -> None:
        """Every `fusion.icp_refresh_every` stored scans, move the stored scans' poses to the
        graph's current estimate (loop closures move the past; proximity search needs it)."""
        every = self._fusion.icp_refresh_every
        self._stored_since_refresh += 1
        merges = self._graph.counts().get("merges", 0)
        merged_since = merges != self._merges_at_refresh
        # After a merge always: the merged agents' stored scans still sat in their old frame's
        # coordinates, so the proximity search compared them with world positions. Until
        # session 14, `icp_refresh_every` 0 (the default) skipped this too: on lidar indoor
        # 17002 the stale scans took the two candidate slots of a0's loops (`gpc`, ICP failed
        # 24 of 102 with a0's start known, 46 of 84 with it anchored at the origin, RMSE
        # 0.266 vs 1.059 m: the stale coordinates differ between the two frames).
        if not merged_since and (every == 0 or self._stored_since_refresh < every):
            return
        self._merges_at_refresh = merges
        self._refresh_scan_poses()

    def _refresh_scan_poses(self) -> None:
        """Move every stored scan's pose to the graph's current estimate."""
        self._stored_since_refresh = 0
        for agent_id, scans in self._agent_scans.items():
            poses = self._packet_poses(agent_id)
            for sc in scans:
                xyt = poses.get(to_stamp_us(sc.stamp_s))
                if xyt is not None:
                    sc.xyt_at_store = xyt
        self._counts["icp_pose_refreshes"] += 1

    def _packet_poses(self, agent_id: str) -> dict[int, np.ndarray]:
        """stamp (us) -> current pose of every applied packet of the window (no covariances)."""
        log = self._agents[agent_id]
        kf = self._graph.trajectory(agent_id)
        kf_us = {to_stamp_us(s): i for i, s in enumerate(kf.stamps_s)}
        out: dict[int, np.ndarray] = {}
        pose = kf.xyt[0]
        for s, d in zip(log.stamps_s, log.deltas, strict=True):
            us = to_stamp_us(s)
            k = kf_us.get(us)
            pose = kf.xyt[k] if k is not None else se2.compose(pose, d)
            out[us] = pose
        return out

    def _uses_map(self, agent_id: str) -> bool:
        """Do this agent's scans make map factors (`fusion.use_map`)? Under "radio" a radio
        agent's, in a fleet whose world frame is the map's: not anchored at its first agent
        (`world_anchored_by`), where the beacons' coordinates would be read in that agent's
        start frame. Under "all" every radio and lidar2d agent's."""
        sensor = self._agents[agent_id].spec.sensor
        if self._fusion.use_map == "all":
            return isinstance(sensor, (RadioParams, Lidar2DParams))
        return isinstance(sensor, RadioParams) and self._radio_map and self._anchored is False

    def _apply_map(self, p: MeasurementPacket, stamp_s: float, xyt: np.ndarray) -> None:
        """h_i(x, M): scan-to-map ICP (lidar2d) or RSSI of known beacons (radio)."""
        assert p.scan is not None
        sensor = self._agents[p.agent_id].spec.sensor
        if isinstance(sensor, RadioParams) and p.scan.rssi_dbm is not None:
            rssi = np.asarray(p.scan.rssi_dbm, dtype=float)
            heard = rssi > sensor.floor_dbm
            # the beacons it did not hear, as censored readings (`fusion.rssi_below_floor`)
            censored = self._fusion.rssi_below_floor == "censored"
            unheard = ~heard if censored else np.zeros_like(heard)
            if not heard.any() and not unheard.any():
                return
            all_xy = np.asarray(sensor.beacon_xy_m, dtype=float)
            beacons_xy, rssi = all_xy[heard], rssi[heard]
            walls = np.zeros(len(all_xy), dtype=int)
            if self._map_world is not None:  # counted at the estimate (`factors.rssi_factor`)
                at = np.broadcast_to(xyt[:2], all_xy.shape)
                walls = walls_crossed(self._map_world, at, all_xy)
            loss_db = sensor.wall_attenuation_db * walls
            self._graph.add_rssi_scan(
                p.agent_id,
                stamp_s,
                beacons_xy,
                rssi,
                sigma_db=sensor.shadowing_sigma_db + self._fusion.rssi_model_sigma_db,
                tx_power_dbm=sensor.p0_dbm,
                path_loss_exponent=sensor.path_loss_exponent,
                wall_loss_db=loss_db[heard],
                floor_dbm=sensor.floor_dbm,
                unheard_xy_m=all_xy[unheard],
                unheard_wall_loss_db=loss_db[unheard],
            )
            self._counts["rssi_factors"] += len(rssi)  # readings, one factor per scan
            return
        if self._map_xy is None or not isinstance(sensor, Lidar2DParams):
            return
        points = ranges_to_points(
            p.scan.values(),
            sensor.beam_angles_rad(),
            range_min_m=sensor.range_min_m,
            range_max_m=sensor.range_max_m,
        )
        near = np.linalg.norm(self._map_xy - xyt[:2], axis=1) < sensor.range_max_m
        res = repeatable_match(
            points, self._map_xy[near], initial_xyt=xyt, config=self._cfg.graph.scan_matching
        )
        self._counts["map_matches"] += 1
        if not res.accepted:
            self._counts["map_match_failed"] += 1
            return
        outcome = self._graph.add_absolute_pose(
            p.agent_id, stamp_s, res.T_target_source_xyt, self._icp_cov(res.cov_xyt)
        )
        self._counts[f"map_pose_{outcome}"] += 1

    def _icp_candidates(self, new: _ScanKeyframe, estimates: dict[str, Any]) -> list[_ScanKeyframe]:
        """Stored scans in the same frame within `icp_radius_m` (newest first; nearest first when
        poses are refreshed), intra-agent ones at least `icp_loop_min_age_s` old."""
        frame = estimates[new.agent_id].frame
        fz = self._fusion
        near = []
        for old in reversed(self._scans):
            if estimates[old.agent_id].frame != frame:
                continue
            same = old.agent_id == new.agent_id
            if same and new.stamp_s - old.stamp_s < fz.icp_loop_min_age_s:
                continue
            dist = float(np.hypot(*(old.xyt_at_store[:2] - new.xyt_at_store[:2])))
            if dist < fz.icp_radius_m:
                near.append((dist, old))
                if fz.icp_refresh_every == 0 and len(near) >= fz.icp_max_matches_per_scan:
                    break
        if fz.icp_refresh_every:
            near.sort(key=lambda pair: pair[0])
        return [old for _, old in near[: fz.icp_max_matches_per_scan]]

    def _submap(self, old: _ScanKeyframe) -> np.ndarray:
        """The old scan's points and those of `icp_submap_scans` stored neighbours each side,
        in the old scan's frame (through the stored poses)."""
        n = self._fusion.icp_submap_scans
        scans = self._agent_scans[old.agent_id]
        if n == 0 or not scans:
            return old.points_xy
        parts = []
        for nb in scans[max(0, old.index - n) : old.index + n + 1]:
            T = se2.between(old.xyt_at_store, nb.xyt_at_store)
            c, s = np.cos(T[2]), np.sin(T[2])
            parts.append(nb.points_xy @ np.array([[c, s], [-s, c]]) + T[:2])
        return np.concatenate(parts)

    def _match(self, old: _ScanKeyframe, new: _ScanKeyframe, provenance: str = "icp") -> bool:
        """ICP of `new` onto `old`'s submap from the stored poses; True if ICP accepted it."""
        guess = se2.between(old.xyt_at_store, new.xyt_at_store)  # T_old_new
        res = repeatable_match(
            new.points_xy,
            self._submap(old),
            initial_xyt=guess,
            config=self._cfg.graph.scan_matching,
        )
        self._counts["icp_matches"] += 1
        if not res.accepted:
            self._counts["icp_failed"] += 1
            return False
        return self._add_icp_match(old, new, res, provenance=provenance)

    def _add_icp_match(
        self, old: _ScanKeyframe, new: _ScanKeyframe, res: ScanMatch, *, provenance: str
    ) -> bool:
        """A same-frame loop from an accepted fit; False if it only waits for verification
        (`_loop_is_uncertain`), so that the caller still tries Scan Context for the place."""
        m = self._icp_measurement(old, new, res, provenance=provenance)
        if not self._loop_is_uncertain(m):
            self._add_relative_pose(m)
            return True
        if res.fitness < self._fusion.icp_cross_min_fitness:
            self._counts["loop_uncertain_low_fitness"] += 1
            self._refuse(m)
            return False
        pending = self._loops[m.agent_b]
        pending.append(m)
        self._counts["loop_uncertain_buffered"] += 1
        for stale in pending[:-_PENDING_LOOPS]:
            self._refuse(stale)
        del pending[:-_PENDING_LOOPS]
        self._verify_loops(m.agent_b)
        return False

    def _loop_is_uncertain(self, m: RelativePoseMeasurement) -> bool:
        """`fusion.icp_loop_verify_sigma_m`: whether the loop's ends may be further off relative
        to each other than ICP's reach, so that an accepted fit from the estimate is no
        evidence by itself.

        ICP from the estimate converges only within a few decimetres of the truth. After a
        long stretch on odometry alone the estimate may be off by more: split Intel agent r3
        came back 1.6 m / 5.7 deg off after 40 s alone, no ICP from its estimate converged to
        the truth, and fits into wrong local minima near the wrong estimate (fitness 0.50-0.56)
        passed the gate, whose marginal was wide enough for them, and bent r3. The uncertainty
        is the odometry's: between the two ends when both lie on the new end's agent's current
        stretch (`_restart_stretch`), else along the whole stretch (`_AgentLog.drift_cov`).
        Largest 1-sigma of the translation, against the limit."""
        limit = self._fusion.icp_loop_verify_sigma_m
        if limit is None:
            return False
        log = self._agents[m.agent_b]
        if m.agent_a == m.agent_b and m.stamp_a_s >= log.stretch_start_s:
            _, cov = self._odometry_between(m.agent_b, m.stamp_a_s, m.stamp_b_s)
        else:
            cov = log.drift_cov
        return _sigma_xy(cov) > limit

    def _lost(self, agent_id: str) -> bool:
        """The agent's stretch since its last loop back into the map is longer than
        `fusion.icp_loop_verify_sigma_m`: loops back need verification, and Scan Context (which
        does not depend on the estimate) is tried for every scan keyframe."""
        limit = self._fusion.icp_loop_verify_sigma_m
        return limit is not None and _sigma_xy(self._agents[agent_id].drift_cov) > limit

    def _restart_stretch(self, m: RelativePoseMeasurement) -> None:
        """A committed loop ties the new end to the map again (one from a part of the map
        before the stretch, from another agent, or verified by a second loop): the stretch
        restarts at it, with the fit's covariance carried along the odometry since."""
        log = self._agents[m.agent_b]
        if self._fusion.icp_loop_verify_sigma_m is None or m.stamp_b_s < log.stretch_start_s:
            return
        T, since = self._odometry_between(m.agent_b, m.stamp_b_s, log.stamps_s[-1])
        ad = se2.adjoint(se2.inverse(T))
        log.stretch_start_s = m.stamp_b_s
        log.drift_cov = ad @ np.asarray(m.cov_xyt) @ ad.T + since

    def _odometry_between(
        self, agent_id: str, from_s: float, to_s: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """The agent's odometry from one applied packet stamp to a later one: the pose of the
        later packet in the earlier one's body frame and its covariance (later body frame)."""
        log = self._agents[agent_id]
        i0, i1 = bisect.bisect_left(log.stamps_s, from_s), bisect.bisect_left(log.stamps_s, to_s)
        deltas, covs = log.deltas[i0 + 1 : i1 + 1], log.covs[i0 + 1 : i1 + 1]
        return _chain(np.zeros(3), np.zeros((3, 3)), deltas, covs)

    def _verify_loops(self, agent_id: str) -> None:
        """PCM over the agent's buffered uncertain loops (`_loop_is_uncertain`): the largest
        pairwise-consistent set (`verified_clique`: `graph.merge_min_consistent` members, no
        rival set as large) goes to the graph's gate; then the rest too, which the corrected
        estimate now judges (the wrong ones are refused and reach only the final GNC)."""
        pending = self._loops[agent_id]
        need = self._cfg.graph.merge_min_consistent
        if len(pending) < need:
            return
        threshold = gating.chi2_threshold(self._cfg.graph.gate_probability, 3)
        n, old = len(pending), self._stored_poses()
        ok = np.eye(n, dtype=bool)
        for i, j in itertools.combinations(range(n), 2):
            ok[i, j] = ok[j, i] = self._loop_pair_sq(pending[i], pending[j], old) <= threshold
        best = verified_clique(ok, need)
        if best is None:
            self._counts["loop_verifications_deferred"] += 1
            return
        self._counts["loop_verifications"] += 1
        chosen = [pending[i] for i in best]
        rest = [m for i, m in enumerate(pending) if i not in best]
        self._loops[agent_id] = []
        for m in chosen:
            if self._add_relative_pose(m) in ("committed", "merged"):
                self._restart_stretch(m)
        for m in rest:
            self._add_relative_pose(m)

    def _loop_pair_sq(
        self,
        mi: RelativePoseMeasurement,
        mj: RelativePoseMeasurement,
        old: dict[tuple[str, int], np.ndarray],
    ) -> float:
        """PCM distance of two loops whose new ends lie on one agent: where loop i puts its new
        end (old end's pose composed with the fit), carried along the odometry to loop j's new
        end, against where loop j puts it; covariance from both fits, the odometry between the
        new ends and the ICP floor for each old end's pose in the map."""
        if mj.stamp_b_s < mi.stamp_b_s:
            mi, mj = mj, mi
        claim_i = se2.compose(old[(mi.agent_a, to_stamp_us(mi.stamp_a_s))], mi.T_a_b_xyt)
        claim_j = se2.compose(old[(mj.agent_a, to_stamp_us(mj.stamp_a_s))], mj.T_a_b_xyt)
        T_ij, cov_ij = self._odometry_between(mj.agent_b, mi.stamp_b_s, mj.stamp_b_s)
        error = se2.log(se2.between(se2.compose(claim_i, T_ij), claim_j))
        floor = self._icp_floor()
        ad_i = se2.adjoint(se2.inverse(T_ij))  # new end i -> new end j
        ad_oi = se2.adjoint(se2.inverse(se2.compose(mi.T_a_b_xyt, T_ij)))  # old end i -> j
        ad_oj = se2.adjoint(se2.inverse(mj.T_a_b_xyt))
        cov = (
            np.asarray(mj.cov_xyt)
            + ad_i @ np.asarray(mi.cov_xyt) @ ad_i.T
            + cov_ij
            + ad_oi @ floor @ ad_oi.T
            + ad_oj @ floor @ ad_oj.T
        )
        return float(error @ np.linalg.solve(symmetric(cov), error))

    def _stored_poses(self) -> dict[tuple[str, int], np.ndarray]:
        """(agent, stamp us) -> stored pose of every stored scan keyframe."""
        return {(k.agent_id, to_stamp_us(k.stamp_s)): k.xyt_at_store for k in self._scans}

    def _refuse(self, m: RelativePoseMeasurement) -> None:
        """A loop kept out of the online graph: it still reaches the final batch (GNC decides
        on it with all others) under `fusion.batch_rejected_loops`."""
        if self._fusion.batch_rejected_loops:
            self._rejected.append(m)

    def _retire_pending_loops(self) -> None:
        """Loops still waiting for a partner at read-out go to the final batch only."""
        for agent_id, pending in self._loops.items():
            for m in pending:
                self._refuse(m)
            self._counts["loop_uncertain_unverified"] += len(pending)
            self._loops[agent_id] = []

    def _icp_measurement(
        self, old: _ScanKeyframe, new: _ScanKeyframe, res: ScanMatch, *, provenance: str
    ) -> RelativePoseMeasurement:
        """An accepted ICP fit of `new` onto `old` as a relative pose (eq. 18)."""
        return RelativePoseMeasurement(
            agent_a=old.agent_id,
            agent_b=new.agent_id,
            stamp_a_s=old.stamp_s,
            stamp_b_s=new.stamp_s,
            T_a_b_xyt=res.T_target_source_xyt,
            cov_xyt=self._icp_cov(res.cov_xyt),
            confidence=float(res.fitness),
            provenance=provenance,
        )

    def _declared_start_cov(self, spec: AgentSpec) -> np.ndarray | None:
        """The start pose's covariance where the agent declares how well it knows it
        (`AgentSpec.start_sigma_*`, a sigma left out the graph's `prior_sigma_*`); None: the
        graph's own prior, as before the sigmas could be declared."""
        if spec.start_sigma_xy_m is None and spec.start_sigma_theta_rad is None:
            return None
        g = self._graph.config
        return spec.start_cov_xyt(g.prior_sigma_xy_m, g.prior_sigma_theta_rad)

    def _icp_cov(self, cov_xyt: np.ndarray) -> np.ndarray:
        """ICP's sigma^2 H^-1 treats every point as independent, which is optimistic for dense
        scans (on the Intel log it reached ~1e-8 m^2 and iSAM2 stopped, ill-conditioned):
        inflate it and add a floor (`fusion.icp_cov_inflation`, `icp_min_sigma_*`)."""
        return self._fusion.icp_cov_inflation * np.asarray(cov_xyt) + self._icp_floor()

    def _icp_floor(self) -> np.ndarray:
        """The least covariance of an ICP fit (`fusion.icp_min_sigma_xy_m` / `_rad`)."""
        fz = self._fusion
        return np.diag(
            [fz.icp_min_sigma_xy_m**2, fz.icp_min_sigma_xy_m**2, fz.icp_min_sigma_rad**2]
        )

    def _add_relative_pose(self, m: RelativePoseMeasurement) -> str:
        outcome = self._graph.add_relative_pose(m)
        self._counts[f"relative_pose_{outcome}"] += 1
        log = self._agents[m.agent_b]
        back = m.agent_a != m.agent_b or m.stamp_a_s < log.stretch_start_s
        if back and outcome in ("committed", "merged"):
            self._restart_stretch(m)
        if outcome == "rejected" and self._fusion.batch_rejected_loops:
            self._rejected.append(m)
        if m.agent_a != m.agent_b:
            here = {a for a, log in self._agents.items() if log.started}
            self._inject_false_factors(m.stamp_b_s, here)
        return outcome

    def _inject_false_factors(self, stamp_s: float, here: set[str]) -> None:
        """False inter-agent relative poses, so that `false_factor_fraction` of all are false.

        Each is a random pose (+-10 m, any heading) claiming 5 cm / 0.02 rad precision.
        """
        frac = self._fusion.false_factor_fraction
        if frac <= 0 or len(here) < 2:
            return
        expected = frac / (1.0 - frac)
        n = int(expected) + int(self._rng.random() < expected - int(expected))
        agents = sorted(here)
        for _ in range(n):
            a, b = self._rng.choice(agents, size=2, replace=False)
            wrong = np.array([*self._rng.uniform(-10, 10, 2), self._rng.uniform(-np.pi, np.pi)])
            m = RelativePoseMeasurement(
                agent_a=str(a),
                agent_b=str(b),
                stamp_a_s=stamp_s,
                stamp_b_s=stamp_s,
                T_a_b_xyt=wrong,
                cov_xyt=np.diag([0.05**2, 0.05**2, 0.02**2]),
                confidence=1.0,
                provenance="injected-false",
            )
            self._counts["false_factors_injected"] += 1
            outcome = self._graph.add_relative_pose(m)
            self._counts[f"false_factor_{outcome}"] += 1
            if outcome == "rejected" and self._fusion.batch_rejected_loops:
                self._rejected.append(m)

    # --- read-out -----------------------------------------------------------------------------

    def _batch_solution(self) -> dict[str, np.ndarray]:
        """Keyframe poses of the batch solve (LM, or GNC with known inliers) of all factors."""
        problem = self._graph.batch_problem()
        self._add_rejected_to(problem)
        result = solve_gnc(problem) if self._fusion.batch == "gnc" else solve_lm(problem)
        self._counts["batch_iterations"] = int(result.iterations or 0)
        return {
            a: np.array([as_xyt(result.values.atPose2(k)) for k in self._graph.keyframe_keys(a)])
            for a, log in self._agents.items()
            if log.started
        }

    def _add_rejected_to(self, problem: Any) -> None:
        """`fusion.batch_rejected_loops`: the relative poses the online chi-square gate refused
        (against marginals that a wrong factor may have bent) go into the final batch as well,
        robust and not known inliers, so that GNC decides on all of them together."""
        if not self._rejected:
            return
        anchors = {a: self._keyframe_index(a) for a, log in self._agents.items() if log.started}
        for m in self._rejected:
            at_a = self._keyframe_offset(m.agent_a, m.stamp_a_s, anchors)
            at_b = self._keyframe_offset(m.agent_b, m.stamp_b_s, anchors)
            if at_a is None or at_b is None or at_a[0] == at_b[0]:
                continue
            T = se2.compose(se2.compose(at_a[1], m.T_a_b_xyt), se2.inverse(at_b[1]))
            cov = np.asarray(m.cov_xyt)
            gcfg = self._cfg.graph
            robust = factors.relative_pose_factor(
                at_a[0], at_b[0], T, cov, kernel=gcfg.robust_kernel, width=gcfg.robust_kernel_width
            )
            problem.graph.add(robust)
            if problem.gaussian_graph is not None:
                problem.gaussian_graph.add(factors.relative_pose_factor(at_a[0], at_b[0], T, cov))
            self._counts["batch_rejected_loops_added"] += 1

    def _keyframe_index(self, agent_id: str) -> tuple[np.ndarray, list[int]]:
        kf = self._graph.trajectory(agent_id)
        return np.array([to_stamp_us(s) for s in kf.stamps_s]), self._graph.keyframe_keys(agent_id)

    def _keyframe_offset(
        self, agent_id: str, stamp_s: float, anchors: dict[str, tuple[np.ndarray, list[int]]]
    ) -> tuple[int, np.ndarray] | None:
        """(key of the keyframe at or before the stamp, pose of the stamp in its frame)."""
        log = self._agents[agent_id]
        kf_us, keys = anchors[agent_id]
        us = to_stamp_us(stamp_s)
        k = int(np.searchsorted(kf_us, us, side="right")) - 1
        if k < 0:
            return None
        stamps_us = np.array([to_stamp_us(s) for s in log.stamps_s])
        i0, i1 = np.searchsorted(stamps_us, [kf_us[k], us])
        if i1 >= len(stamps_us) or stamps_us[i1] != us or stamps_us[i0] != kf_us[k]:
            return None
        T = np.zeros(3)
        for d in log.deltas[i0 + 1 : i1 + 1]:
            T = se2.compose(T, d)
        return keys[k], T

    def _trajectory(self, agent_id: str, solved: dict[str, np.ndarray] | None) -> Trajectory | None:
        """Per-packet poses of the current window: keyframes composed with the odometry since."""
        log = self._agents[agent_id]
        if not log.stamps_s:
            return None
        kf = self._graph.trajectory(agent_id)
        kf_xyt = solved[agent_id] if solved is not None else kf.xyt
        kf_cov = self._graph.keyframe_covariances(agent_id)
        kf_us = {to_stamp_us(s): i for i, s in enumerate(kf.stamps_s)}
        xyt = np.zeros((len(log.stamps_s), 3))
        cov = np.zeros((len(log.stamps_s), 3, 3))
        pose, p = kf_xyt[0], kf_cov[0]
        for i, (s, d, q) in enumerate(zip(log.stamps_s, log.deltas, log.covs, strict=True)):
            k = kf_us.get(to_stamp_us(s))
            if k is not None:
                pose, p = kf_xyt[k], kf_cov[k]
            else:
                ad = se2.adjoint(se2.inverse(d))
                pose, p = se2.compose(pose, d), ad @ p @ ad.T + q
            xyt[i], cov[i] = pose, p
        return Trajectory(stamps_s=np.array(log.stamps_s), xyt=xyt, cov_xyt=cov, frame=kf.frame)


# `laser-slam`: what it sets in `fusion` and `graph` unless the config sets it explicitly
LASER_SLAM_FUSION: dict[str, Any] = {
    "odometry_source": "scan-icp",
    "icp_submap_scans": 2,
    "icp_refresh_every": 10,
    "icp_max_matches_per_scan": 3,
    "icp_cross_frame": True,
    # final GNC over every loop, the ones the online gate refused included (split Intel: 0.103
    # -> 0.025 m; a wrong early factor had bent an agent and the gate then kept it bent)
    "batch": "gnc",
    "batch_rejected_loops": True,
    # not set: `fusion.icp_loop_verify_sigma_m = 0.3` (loops back after a lone stretch verified)
    # fixed split Intel's r3 (0.0206 m, and 0.0200 m on the replayed unrounded odometry that
    # had given 0.105 m) but made the one-robot run 0.101 m and the split bag run 0.093 m
}
LASER_SLAM_GRAPH: dict[str, Any] = {
    # loops reach back over the whole log: their old ends attach through the odometry history
    "odometry_history_s": 1e6,
    # chi-square gate at 99.99 % (threshold 21.1 for 3 dof, 11.3 at the default 99 %): the
    # scan odometry's drift is correlated (corridors), not the white per-packet model, so true
    # loops after long excursions scored 12-30 on Intel; the Cauchy kernel covers what passes
    "gate_probability": 0.9999,
}


def laser_slam(meta: RunMeta, cfg: GPCConfig) -> GraphEstimator:
    """`laser-slam`: 2D laser SLAM in the one iSAM2 graph. Odometry from scan-to-local-map ICP
    seeded by the wheels (`ScanOdometry`), loop closures by ICP of each new scan keyframe
    (every `icp_keyframe_distance_m`) against a submap of stored scans near it in the current,
    refreshed estimate, gated by chi-square against the marginals and kept under the Cauchy
    kernel; between unmerged frames (a split log) Scan Context + ICP (`fusion.icp_cross_frame`).
    Optionally a loop after a long stretch on odometry alone needs a consistent second one
    (`fusion.icp_loop_verify_sigma_m`, `GraphEstimator._loop_is_uncertain`; off). The final
    estimate is a GNC batch over all factors plus the loops the gate refused or that were never
    verified (`fusion.batch_rejected_loops`). `LASER_SLAM_FUSION`, `LASER_SLAM_GRAPH`; any field the
    config sets explicitly wins."""
    fusion = _defaults(cfg.fusion, LASER_SLAM_FUSION)
    graph = _defaults(cfg.graph, LASER_SLAM_GRAPH)
    return GraphEstimator(
        meta,
        cfg.model_copy(update={"fusion": fusion, "graph": graph}),
        use_ranges=True,
        use_icp=True,
    )


class _EndPoses:
    """Pose and marginal covariance of an agent at a packet stamp in its current frame: the
    keyframe at or before the stamp (iSAM2 estimate and marginal) composed with the odometry
    since. Read from the graph once per agent (one `_verify_places` check)."""

    def __init__(self, est: GraphEstimator) -> None:
        self._est = est
        self._cache: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}

    def at(self, agent_id: str, stamp_s: float) -> tuple[np.ndarray, np.ndarray]:
        log = self._est._agents[agent_id]
        if agent_id not in self._cache:
            graph = self._est._graph
            kf = graph.trajectory(agent_id)
            self._cache[agent_id] = (
                np.array([to_stamp_us(s) for s in kf.stamps_s]),
                kf.xyt,
                graph.keyframe_covariances(agent_id),
                np.array([to_stamp_us(s) for s in log.stamps_s]),
            )
        kf_us, kf_xyt, kf_cov, stamps_us = self._cache[agent_id]
        us = to_stamp_us(stamp_s)
        k = max(int(np.searchsorted(kf_us, us, side="right")) - 1, 0)
        i0, i1 = np.searchsorted(stamps_us, [kf_us[k], us])
        deltas, covs = log.deltas[i0 + 1 : i1 + 1], log.covs[i0 + 1 : i1 + 1]
        return _chain(kf_xyt[k], kf_cov[k], deltas, covs)

    def implied_transform(self, m: RelativePoseMeasurement, frame_a: str) -> tuple[Any, np.ndarray]:
        """T_A_B between the frames of m's agents (A = `frame_a`) and its covariance."""
        (pa, ca), (pb, cb) = self.at(m.agent_a, m.stamp_a_s), self.at(m.agent_b, m.stamp_b_s)
        T, cov = gating.implied_frame_transform(
            pose2(pa), ca, pose2(pb), cb, pose2(m.T_a_b_xyt), np.asarray(m.cov_xyt)
        )
        if self._est._graph.merge_info(m.agent_a).frame == frame_a:
            return T, cov
        return T.inverse(), inverse_cov_xyt(T, cov)


def _chain(
    pose: np.ndarray, cov: np.ndarray, deltas: list[np.ndarray], covs: list[np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """`pose` and its covariance carried along odometry increments `deltas` (covariances
    `covs`, each in the body frame after its increment): P <- Ad(d^-1) P Ad(d^-1)^T + Q."""
    for d, q in zip(deltas, covs, strict=True):
        ad = se2.adjoint(se2.inverse(d))
        pose, cov = se2.compose(pose, d), ad @ cov @ ad.T + q
    return pose, cov


def _sigma_xy(cov: np.ndarray) -> float:
    """Largest 1-sigma of the translation block of a pose covariance."""
    return float(np.sqrt(max(np.linalg.eigvalsh(symmetric(cov[:2, :2]))[-1], 0.0)))


def verified_clique(ok: np.ndarray, need: int) -> list[int] | None:
    """The largest set of pairwise-consistent matches (`ok[i, j]`: i and j agree), if it has at
    least `need` members and is larger than every consistent set among the other matches (a
    rival hypothesis of the same frame pair, e.g. a 180-degree flip seen twice); else None."""
    best = _max_clique(ok)
    rest = [i for i in range(len(ok)) if i not in best]
    rival = _max_clique(ok[np.ix_(rest, rest)]) if rest else []
    return best if len(best) >= need and len(best) > len(rival) else None


def _max_clique(ok: np.ndarray) -> list[int]:
    """Indices of a largest clique of the symmetric boolean matrix `ok`, sorted (networkx's
    exact branch and bound, `max_weight_clique` with unit weights; deterministic for a given
    matrix). networkx is imported here: only split logs' place and loop verification call it,
    and it adds about 0.18 s to every start-up."""
    import networkx as nx

    adj = np.asarray(ok, dtype=bool) & ~np.eye(len(ok), dtype=bool)
    clique, _ = nx.max_weight_clique(nx.from_numpy_array(adj.astype(np.int8)), weight=None)
    return sorted(int(i) for i in clique)


def _defaults(section: Any, values: dict[str, Any]) -> Any:
    """`section` with `values` for the fields its source left unset."""
    given = section.model_fields_set
    return section.model_copy(update={k: v for k, v in values.items() if k not in given})


def move_range_bearing(
    r: float, b: float, sig_r: float, sig_b: float, T_a_s: np.ndarray, cov_T: np.ndarray
) -> tuple[float, float, float, float]:
    """A range-bearing taken in frame s, as seen from frame a with T_a_s (cov_T: right
    perturbation at s): p_a = t + R p_s, its covariance from the measurement's and T's to first
    order, then back to (range, bearing). Returns range, bearing and their sigmas (the diagonal
    of the moved covariance; the small range-bearing correlation is dropped)."""
    c, s = np.cos(T_a_s[2]), np.sin(T_a_s[2])
    rot = np.array([[c, -s], [s, c]])
    p_s = np.array([r * np.cos(b), r * np.sin(b)])
    p_a = T_a_s[:2] + rot @ p_s
    d_meas = rot @ np.array([[np.cos(b), -r * np.sin(b)], [np.sin(b), r * np.cos(b)]])
    d_pose = np.c_[rot, rot @ np.array([-p_s[1], p_s[0]])]
    cov_p = d_meas @ np.diag([sig_r**2, sig_b**2]) @ d_meas.T + d_pose @ cov_T @ d_pose.T
    r_a = float(np.hypot(*p_a))
    polar = np.array([[p_a[0] / r_a, p_a[1] / r_a], [-p_a[1] / r_a**2, p_a[0] / r_a**2]])
    cov = polar @ cov_p @ polar.T
    return (
        r_a,
        float(np.arctan2(p_a[1], p_a[0])),
        float(np.sqrt(cov[0, 0])),
        float(np.sqrt(cov[1, 1])),
    )


def _map_points(walls_xy_m: np.ndarray, spacing_m: float) -> np.ndarray:
    """Points every `spacing_m` along the map's wall segments, (P, 2), for scan-to-map ICP."""
    out = []
    for x0, y0, x1, y1 in walls_xy_m:
        n = max(2, int(np.hypot(x1 - x0, y1 - y0) / spacing_m) + 1)
        t = np.linspace(0.0, 1.0, n)[:, None]
        out.append(np.array([x0, y0]) + t * np.array([x1 - x0, y1 - y0]))
    return np.concatenate(out)


def _concatenate(parts: list[Trajectory]) -> Trajectory:
    """One trajectory from consecutive windows (all in the frame of the last one)."""
    if len(parts) == 1:
        return parts[0]
    return Trajectory(
        stamps_s=np.concatenate([t.stamps_s for t in parts]),
        xyt=np.concatenate([t.xyt for t in parts]),
        cov_xyt=np.concatenate([t.cov_xyt for t in parts if t.cov_xyt is not None]),
        frame=parts[-1].frame,
    )
