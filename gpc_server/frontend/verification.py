"""Verifying cross-frame matches before they may merge two agents' frames.

Perceptual aliasing (repeated rooms) makes about one emitted pose in five false, and the false
ones of one aliased place agree with each other over consecutive keyframes, so "two consistent
relative poses" (the graph's PCM merge rule) is no proof. Before the front-end lets a pair of
agents merge, it asks for three things, each cheap:

1. **Independent agreement over time** (eq. 15's consensus, taken over the keyframe pairs of one
   agent pair instead of over agents): every match (T_a_b between keyframes at t_a, t_b) implies a
   transform between the two agents' own odometry frames,
   `H_Fa_Fb = P_a(t_a) T_a_b P_b(t_b)^-1`, with P the agent's dead-reckoned pose since its start.
   Matches agree when their transforms put both matches' b-keyframes within `agree_m` (plus
   `drift_frac` of the path between them) and their headings within `agree_rad`; the largest set
   of mutually agreeing matches (a PCM clique) must hold `min_support` matches from at least two
   distinct keyframes of each agent.
2. **Ranges** (UWB, where the fleet has them): a hypothesis predicts every range measured
   between the two agents, `|p_a(t) - H p_b(t)|`; the median absolute residual must be at most
   `max_range_median_m` and `min_range_inlier_frac` of them within `range_inlier_m`, over at least
   `min_ranges` ranges near the matches' stamps. A pair with too few ranges waits when the
   fleet measures ranges at all (measured in repeated rooms: five mutually consistent matches
   of agents that never came within UWB reach were all 8 m off, one room over); a fleet
   without ranges needs `min_support_without_ranges` matches, and aliasing can fool that.
   Silence is evidence too, where agents declare their radio's reach (`AgentSpec.range_reach_m`):
   a hypothesis that keeps the two well within reach for `min_ranges` stamps or more while
   nearly none of them carried a range between them is refuted like a range misfit. Found on
   held-out outdoor 6002 (session 8): no agent of the fleet ever ranged, and five aliased
   matches (a1-a4, 90 degrees and about 100 m off, repeated buildings) merged a1 101 m off;
   under that hypothesis a1 and a4 were 1-18 m apart at 68-89 stamps (34-44 s, radio reach
   20 m) and never ranged.
3. **No rival**: a second clique, disjoint and inconsistent with the first, that also passes (2)
   and holds `min_support` refuses the merge (ambiguous) until one side grows.

Ranges also prune the search before any calibration: `overlap_possible` bounds the distance of
two keyframes from below by a range and the paths walked since, and a pair that cannot be within
the calibrator's search radius is not calibrated (`FleetEvidence.min_distance_m`).
"""

from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass, field

import numpy as np

from api.schemas import AgentSpec, MeasurementPacket
from gpc_server import se2
from gpc_server.frontend.settings import VerifySettings
from gpc_server.odometry import odometry_increment
from graph.types import RelativePoseMeasurement


@dataclass
class _Track:
    """Own-frame dead reckoning of one agent: P(t) and the path length walked up to t."""

    spec: AgentSpec
    stamps_s: list[float] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)
    path_m: list[float] = field(default_factory=list)

    def index(self, stamp_s: float) -> int:
        return max(0, bisect_right(self.stamps_s, stamp_s + 1e-6) - 1)


@dataclass
class FleetEvidence:
    """What the front-end knows besides scans: each agent's odometry and the inter-agent ranges."""

    settings: VerifySettings = VerifySettings()
    tracks: dict[str, _Track] = field(default_factory=dict)
    # unordered agent pair -> (stamps, ranges), thinned to one per `range_every_s`
    ranges: dict[tuple[str, str], tuple[list[float], list[float]]] = field(default_factory=dict)
    ranging_s: dict[str, list[float]] = field(default_factory=dict)  # when an agent ranged at all
    max_range_m: float = 0.0  # the longest range seen: a lower bound of the radios' reach

    def add_agent(self, spec: AgentSpec) -> None:
        self.tracks[spec.agent_id] = _Track(spec)

    def record(self, packet: MeasurementPacket) -> None:
        """Odometry and ranges of one packet (packets of an agent in stamp order)."""
        track = self.tracks.get(packet.agent_id)
        if track is None or (track.stamps_s and packet.stamp_s <= track.stamps_s[-1]):
            return
        if not track.stamps_s:
            pose, walked = np.zeros(3), 0.0
        elif packet.odometry is None:
            pose, walked = track.poses[-1], track.path_m[-1]
        else:
            delta, _ = odometry_increment(packet.odometry, track.spec.odometry_noise)
            pose = se2.compose(track.poses[-1], delta)
            walked = track.path_m[-1] + float(np.hypot(delta[0], delta[1]))
        track.stamps_s.append(packet.stamp_s)
        track.poses.append(pose)
        track.path_m.append(walked)
        if packet.ranges:
            ranged = self.ranging_s.setdefault(packet.agent_id, [])
            if not ranged or packet.stamp_s - ranged[-1] >= self.settings.range_every_s:
                ranged.append(packet.stamp_s)
        for r in packet.ranges:
            self.max_range_m = max(self.max_range_m, r.range_m)
            key = _pair(packet.agent_id, r.to_agent)
            stamps, values = self.ranges.setdefault(key, ([], []))
            if not stamps or packet.stamp_s - stamps[-1] >= self.settings.range_every_s:
                stamps.append(packet.stamp_s)
                values.append(r.range_m)

    def pose(self, agent_id: str, stamp_s: float) -> np.ndarray:
        t = self.tracks[agent_id]
        return t.poses[t.index(stamp_s)]

    def walked_m(self, agent_id: str, t0_s: float, t1_s: float) -> float:
        t = self.tracks[agent_id]
        return abs(t.path_m[t.index(t1_s)] - t.path_m[t.index(t0_s)])

    def min_distance_m(self, a: str, t_a: float, b: str, t_b: float) -> float | None:
        """Lower bound of |p_a(t_a) - p_b(t_b)| (None: nothing known): a range r(t) between a and
        b near t_a or t_b bounds it by r(t) minus the paths both walked between t and their
        stamps. So does a missing one: when a ranged with others at t but not with b, b was out
        of reach, farther than `max_range_m` (the longest range seen)."""
        stamps, values = self.ranges.get(_pair(a, b), ([], []))
        best = -math.inf
        for t in (t_a, t_b):
            i = min(bisect_right(stamps, t), len(stamps) - 1)
            for j in {max(i - 1, 0), i} if stamps else set():
                s = stamps[j]
                best = max(best, values[j] - self._walked_both(a, t_a, b, t_b, s))
            if self._near(self.ranging_s.get(a, []), t) and not self._near(stamps, t):
                best = max(best, self.max_range_m - self._walked_both(a, t_a, b, t_b, t))
        return None if best == -math.inf else best

    def max_distance_m(self, a: str, t_a: float, b: str, t_b: float) -> float | None:
        """Upper bound of |p_a(t_a) - p_b(t_b)|: a range near t_a or t_b plus the paths walked
        (None: no range between a and b near either stamp)."""
        stamps, values = self.ranges.get(_pair(a, b), ([], []))
        best = math.inf
        for t in (t_a, t_b):
            i = min(bisect_right(stamps, t), len(stamps) - 1)
            for j in {max(i - 1, 0), i} if stamps else set():
                best = min(best, values[j] + self._walked_both(a, t_a, b, t_b, stamps[j]))
        return None if best == math.inf else best

    def _walked_both(self, a: str, t_a: float, b: str, t_b: float, t: float) -> float:
        return self.walked_m(a, t, t_a) + self.walked_m(b, t, t_b)

    def _near(self, stamps: list[float], t: float) -> bool:
        """Is a stamp within two thinning periods of t?"""
        i = bisect_right(stamps, t)
        gap = 2 * self.settings.range_every_s
        return any(abs(stamps[j] - t) <= gap for j in (i - 1, i) if 0 <= j < len(stamps))

    def range_count(self, a: str, b: str) -> int:
        """How many (thinned) ranges between agents a and b are kept."""
        return len(self.ranges.get(_pair(a, b), ([], []))[0])

    def ranges_between(self, a: str, b: str) -> tuple[np.ndarray, np.ndarray]:
        """Stamps and values of the (thinned) ranges between agents a and b."""
        stamps, values = self.ranges.get(_pair(a, b), ([], []))
        return np.asarray(stamps, float), np.asarray(values, float)

    def frame_transform(self, m: RelativePoseMeasurement) -> np.ndarray:
        """H_Fa_Fb = P_a(t_a) T_a_b P_b(t_b)^-1: agent b's own odometry frame in agent a's."""
        P_a, P_b = self.pose(m.agent_a, m.stamp_a_s), self.pose(m.agent_b, m.stamp_b_s)
        return se2.compose(se2.compose(P_a, m.T_a_b_xyt), se2.inverse(P_b))

    def range_residuals(
        self, a: str, b: str, H_a_b: np.ndarray, around_s: list[float]
    ) -> np.ndarray:
        """Measured minus predicted ranges between a and b under H (a's frame <- b's), for the
        ranges within `range_window_s` of any of the stamps `around_s`."""
        stamps_l, values_l = self.ranges.get(_pair(a, b), ([], []))
        stamps, values = np.asarray(stamps_l), np.asarray(values_l)
        near = np.abs(stamps[:, None] - np.asarray(around_s)[None]).min(axis=1, initial=np.inf)
        keep = near <= self.settings.range_window_s
        return values[keep] - self.predicted_m(a, b, H_a_b, stamps[keep])

    def predicted_m(self, a: str, b: str, H_a_b: np.ndarray, stamps_s: np.ndarray) -> np.ndarray:
        """|p_a(t) - H_a_b p_b(t)| at the stamps: the distance of a and b under H (a's frame <-
        b's), from their dead reckoning."""
        p_a = self.poses_at(a, stamps_s)
        p_b = se2.compose(H_a_b, self.poses_at(b, stamps_s))
        return np.hypot(*(p_a[:, :2] - p_b[:, :2]).T)

    def unheard(self, a: str, b: str, H_a_b: np.ndarray, around_s: list[float]) -> tuple[int, int]:
        """(stamps at which H_a_b puts a and b well within both radios' reach, of those the
        ones with no range between them): one stamp per `range_every_s` within
        `range_window_s` of `around_s`, while both agents were sending. (0, 0) unless both
        declare `range_reach_m`."""
        s = self.settings
        reach_a, reach_b = (self.tracks[x].spec.range_reach_m for x in (a, b))
        if reach_a is None or reach_b is None:
            return 0, 0
        ta, tb = self.tracks[a], self.tracks[b]
        lo = max(min(around_s) - s.range_window_s, ta.stamps_s[0], tb.stamps_s[0])
        hi = min(max(around_s) + s.range_window_s, ta.stamps_s[-1], tb.stamps_s[-1])
        if hi <= lo:
            return 0, 0
        stamps = np.arange(lo, hi + 1e-9, s.range_every_s)
        reach_m = s.silence_reach_frac * min(reach_a, reach_b)
        close = self.predicted_m(a, b, H_a_b, stamps) < reach_m
        heard, _ = self.ranges.get(_pair(a, b), ([], []))
        silent = sum(not self._near(heard, float(t)) for t in stamps[close])
        return int(close.sum()), int(silent)

    def poses_at(self, agent_id: str, stamps_s: np.ndarray) -> np.ndarray:
        """(n, 3) own-frame dead-reckoned poses of an agent at the stamps."""
        t = self.tracks[agent_id]
        i = np.searchsorted(np.asarray(t.stamps_s), stamps_s + 1e-6, side="right") - 1
        return np.asarray(t.poses).reshape(-1, 3)[np.clip(i, 0, None)]


@dataclass(frozen=True)
class Verdict:
    """The outcome of `verify` for one agent pair: `accepted` matches may merge their frames."""

    accepted: list[RelativePoseMeasurement]
    reason: str  # "verified", "support", "ranges", "no_ranges", "ambiguous"
    range_median_m: float | None = None


def agree(
    ev: FleetEvidence,
    m1: RelativePoseMeasurement,
    m2: RelativePoseMeasurement,
    H1: np.ndarray | None = None,
    H2: np.ndarray | None = None,
) -> bool:
    """Do two matches of the same agent pair (same orientation) imply the same frame transform?
    `H1`, `H2`: their `frame_transform`s when already known."""
    s = ev.settings
    H1 = ev.frame_transform(m1) if H1 is None else H1
    H2 = ev.frame_transform(m2) if H2 is None else H2
    if abs(float(se2.wrap_angle(H1[2] - H2[2]))) > s.agree_rad:
        return False
    drift = s.drift_frac * (
        ev.walked_m(m1.agent_a, m1.stamp_a_s, m2.stamp_a_s)
        + ev.walked_m(m1.agent_b, m1.stamp_b_s, m2.stamp_b_s)
    )
    for m in (m1, m2):
        P_b = ev.pose(m.agent_b, m.stamp_b_s)
        gap = se2.compose(H1, P_b)[:2] - se2.compose(H2, P_b)[:2]
        if float(np.hypot(*gap)) > s.agree_m + drift:
            return False
    return True


def oriented(m: RelativePoseMeasurement, a: str) -> RelativePoseMeasurement:
    """The same match with `a` as agent_a (T_a_b inverted if needed; covariance to first order)."""
    if m.agent_a == a:
        return m
    ad = se2.adjoint(m.T_a_b_xyt)
    return RelativePoseMeasurement(
        agent_a=m.agent_b,
        agent_b=m.agent_a,
        stamp_a_s=m.stamp_b_s,
        stamp_b_s=m.stamp_a_s,
        T_a_b_xyt=se2.inverse(m.T_a_b_xyt),
        cov_xyt=ad @ m.cov_xyt @ ad.T,
        confidence=m.confidence,
        provenance=m.provenance,
    )


@dataclass
class PairEvidence:
    """The unverified matches of one agent pair, oriented from `agent_a`, with their frame
    transforms and the agreement matrix (each new match costs one `agree` per old one)."""

    agent_a: str
    max_matches: int = 30
    originals: list[RelativePoseMeasurement] = field(default_factory=list)
    matches: list[RelativePoseMeasurement] = field(default_factory=list)
    H: list[np.ndarray] = field(default_factory=list)
    adjacency: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), bool))

    def add(self, ev: FleetEvidence, m: RelativePoseMeasurement) -> None:
        if len(self.matches) >= self.max_matches:  # forget the oldest
            del self.originals[0], self.matches[0], self.H[0]
            self.adjacency = self.adjacency[1:, 1:]
        o = oriented(m, self.agent_a)
        h = ev.frame_transform(o)
        row = np.array(
            [agree(ev, o, old, h, h_old) for old, h_old in zip(self.matches, self.H, strict=True)],
            dtype=bool,
        )
        n = len(self.matches)
        adj = np.zeros((n + 1, n + 1), bool)
        adj[:n, :n], adj[n, :n], adj[:n, n], adj[n, n] = self.adjacency, row, row, True
        self.originals.append(m)
        self.matches.append(o)
        self.H.append(h)
        self.adjacency = adj

    def largest_clique(self, among: np.ndarray | None = None) -> list[int]:
        """Greedy PCM on the agreement matrix: from each seed (most confident first) add every
        match that agrees with all members so far; the largest set wins (ties: first seed)."""
        idx = range(len(self.matches)) if among is None else np.flatnonzero(among).tolist()
        order = sorted(idx, key=lambda i: -self.matches[i].confidence)
        best: list[int] = []
        for seed in order:
            clique, open_ = [seed], self.adjacency[seed].copy()
            for j in order:
                if j != seed and open_[j]:
                    clique.append(j)
                    open_ &= self.adjacency[j]
            if len(clique) > len(best):
                best = clique
        return best


def verify(ev: FleetEvidence, pair: PairEvidence) -> Verdict:
    """Decide whether the pending matches of one agent pair prove a frame transform (module doc);
    the accepted matches keep their original orientation."""
    s = ev.settings
    refuted = np.zeros(len(pair.matches), bool)
    verdicts = [_verify_clique(ev, pair, refuted)]
    while verdicts[-1].reason == "ranges" and len(verdicts) < s.max_cliques:
        verdicts.append(_verify_clique(ev, pair, refuted))
    return verdicts[-1] if verdicts[-1].reason == "verified" else verdicts[0]


def _verify_clique(ev: FleetEvidence, pair: PairEvidence, refuted: np.ndarray) -> Verdict:
    """`verify` on the largest clique among the matches not `refuted`; a clique the ranges
    refute is marked in `refuted` (in place), so that the caller may try the next one."""
    s = ev.settings
    clique = pair.largest_clique(~refuted)
    members = [pair.matches[i] for i in clique]
    distinct = min(len({m.stamp_a_s for m in members}), len({m.stamp_b_s for m in members}))
    if len(clique) < s.min_support or distinct < 2:
        return Verdict([], "support")
    ok, median = _ranges_agree(ev, members, pair.H[clique[0]])
    if ok is None and _silence_refutes(ev, members, pair.H[clique[0]]):
        ok = False
    if ok is False:
        refuted[clique] = True
        return Verdict([], "ranges", median)
    if ok is None and (ev.ranges or len(clique) < s.min_support_without_ranges):
        return Verdict([], "no_ranges")
    outside = np.asarray(~pair.adjacency[clique].any(axis=0) & ~refuted)
    rival = pair.largest_clique(outside) if outside.sum() >= s.min_support else []
    if len(rival) >= s.min_support:
        rival_ok, _ = _ranges_agree(ev, [pair.matches[i] for i in rival], pair.H[rival[0]])
        if rival_ok is not False:
            return Verdict([], "ambiguous", median)
    return Verdict([pair.originals[i] for i in clique], "verified", median)


def _ranges_agree(
    ev: FleetEvidence, clique: list[RelativePoseMeasurement], H_a_b: np.ndarray
) -> tuple[bool | None, float | None]:
    """(True / False, median |residual|) under the hypothesis H_a_b of the clique's most
    confident match; (None, None) when too few ranges join the two agents near its stamps."""
    s = ev.settings
    best = clique[0]
    around = [m.stamp_a_s for m in clique] + [m.stamp_b_s for m in clique]
    res = np.abs(ev.range_residuals(best.agent_a, best.agent_b, H_a_b, around))
    if len(res) < s.min_ranges:
        return None, None
    median = float(np.median(res))
    inliers = float(np.mean(res <= s.range_inlier_m))
    return median <= s.max_range_median_m and inliers >= s.min_range_inlier_frac, median


def _silence_refutes(
    ev: FleetEvidence, clique: list[RelativePoseMeasurement], H_a_b: np.ndarray
) -> bool:
    """Does the clique's hypothesis put the two agents within their radios' reach for long
    while they never ranged (`VerifySettings.silence_*`; module docstring, item 2)?"""
    s = ev.settings
    best = clique[0]
    around = [m.stamp_a_s for m in clique] + [m.stamp_b_s for m in clique]
    close, silent = ev.unheard(best.agent_a, best.agent_b, H_a_b, around)
    return close >= s.min_ranges and silent >= s.silence_refute_frac * close


def _pair(a: str, b: str) -> tuple[str, str]:
    return (a, b) if a <= b else (b, a)
