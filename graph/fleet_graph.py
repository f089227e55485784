"""The online multi-agent MAP estimator on iSAM2 (paper section 4.3, eq. (16)-(19)).

One Pose2 variable per agent per keyframe. Measurements arrive per agent and stamp: call
`add_odometry` for every agent at a stamp first, then `add_range` / `add_relative_pose` for that
stamp, then `update()` once. A range needs a variable for both agents at its stamp, so it forces
a keyframe on both (ranges of a pair closer than `range_min_interval_s` are thinned, across frames
`range_min_interval_across_frames_s`); a relative pose at an older stamp is attached to the
keyframe before it through the odometry composed since.
Odometry between keyframes is composed in scalars (graph.odometry_chain), so a packet that closes
no keyframe touches no GTSAM object; `gpc bench graph` measures this layer against bare iSAM2.

Agents without a start pose live in their own frame, pinned by a gauge prior on their first
pose, until inter-agent factors connect them to another component: then the absorbed component is
moved into the other's frame, its gauge prior dropped, and iSAM2 rebuilt once from the stored
factors (merges are rare; the rebuild keeps every linearisation point sane).
"""

from __future__ import annotations

import functools
import logging
import math
from collections import defaultdict
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import gtsam
import numpy as np

from api.errors import GraphError, InputError
from graph import factors, gating, range_bearing
from graph.agent_state import (
    DUPLICATE_AGENT,
    HISTORY_FULL,
    LAST_US,
    NO_STAMP,
    RANGE_NOT_REACHED,
    RANGE_SELF,
    STAMP_NOT_AFTER,
    UNKNOWN_AGENT,
    AgentState,
    close_keyframe,
    odometry_packet,
    step_unchecked,
)
from graph.batch import BatchProblem
from graph.config import GraphConfig, RobustKernel
from graph.keys import key_label, pose_key, split_pose_key
from graph.lie import as_xyt, inverse_cov_xyt, pose2, symmetric
from graph.odometry_chain import (
    IDENTITY,
    Increment,
    compose_increments,
    cov_of,
    from_arrays,
    odometry_arrays,
)
from graph.types import (
    WORLD_FRAME,
    LatestPose,
    MergeInfo,
    MergeState,
    PoseEstimate,
    Rejection,
    RelativePoseMeasurement,
    StepPackets,
    Trajectory,
    own_frame,
    to_stamp_us,
)

_log = logging.getLogger(__name__)
_INLIER_KINDS = frozenset({"prior", "gauge", "anchor", "odometry", "range", "rssi"})
# range-bearings between two frames needed (as inliers) before they can merge the frames
RANGE_BEARING_MERGE_MIN = 4

_F = TypeVar("_F", bound=Callable[..., Any])
_UPDATE_ENTRY = ("update", (), None)
# a journal entry: (method name, positional args, keyword args), plus "raised" if the call raised
JournalEntry = tuple[Any, ...]


def _moved_frame_sigma_m(
    frame_b: str, T_A_B: gtsam.Pose2, cov_xyt: np.ndarray, p_a: np.ndarray, p_b: np.ndarray
) -> float:
    """Translation sigma of a frame alignment where the agents of the frame it moves measured.

    `_merge` moves B (the sigma of T_A_B at the mean of p_b, B's ends of the measurements),
    unless B is the world: then A moves, by T_B_A (its sigma at the mean of p_a). The range and
    range-bearing merges gate on it, so neither a measurement's order nor where a frame's origin
    lies decides a merge (session 12 for ranges, session 13 for range-bearings, which until then
    gated at B's origin: a world origin 300 m from the agents refused a merge,
    `test_a_range_bearing_merge_gates_the_moved_frame_whichever_agent_observes`)."""
    if frame_b == WORLD_FRAME:
        return gating.point_sigma_m(inverse_cov_xyt(T_A_B, cov_xyt), p_a.mean(axis=0))
    return gating.point_sigma_m(cov_xyt, p_b.mean(axis=0))


def _checked_fit(fit: tuple[float, float]) -> tuple[float, float]:
    """A range's (fit_range_m, fit_sigma_m) (`FleetGraph.add_range`), checked."""
    try:
        range_m, sigma_m = (float(v) for v in fit)
    except (TypeError, ValueError):
        range_m = sigma_m = math.nan
    if not (math.isfinite(range_m) and math.isfinite(sigma_m) and sigma_m > 0):
        raise InputError(
            f"a range's fit value {fit!r}: (range_m, sigma_m), finite, with sigma_m > 0"
        )
    return range_m, sigma_m


def _journaled(method: _F) -> _F:
    """Append the call (name + arguments, by reference) to the graph's journal, outermost only.

    Every state change and every iSAM2 readout of a FleetGraph happens inside one of these
    public calls, and each is a deterministic function of the calls before it, so re-issuing the
    journal on a fresh graph (`FleetGraph.from_journal`) rebuilds the same iSAM2, bit for bit.
    Calls made from inside another journaled call (the `update()` of a gate) are not recorded:
    the outer call repeats them. Cost: one tuple and one list append per call.
    """
    return _journaled_as(method.__name__)(method)


def _journaled_as(name: str) -> Callable[[_F], _F]:
    """`_journaled`, recorded under the public `name` (for the slow half of a split method)."""
    return functools.partial(_journal_wrapper, name)


def _journal_wrapper(name: str, method: _F) -> _F:
    @functools.wraps(method)
    def wrapper(self: FleetGraph, *args: Any, **kwargs: Any) -> Any:
        if self._journal_depth:
            return method(self, *args, **kwargs)
        journal = self._journal
        journal.append((name, args, kwargs or None))
        self._journal_depth = 1
        try:
            return method(self, *args, **kwargs)
        except BaseException:
            journal[-1] = (name, args, kwargs or None, "raised")
            raise
        finally:
            self._journal_depth = 0

    return wrapper  # type: ignore[return-value]


@dataclass(slots=True)
class _Record:
    """A committed factor; `gaussian` is the same factor without robust kernel (for GNC)."""

    factor: gtsam.NonlinearFactor
    kind: str
    gaussian: gtsam.NonlinearFactor | None = None
    gauge_of: str | None = None
    removed: bool = False


@dataclass(slots=True)
class _Agent:
    """An agent's keyframes and frame; its per-packet state (last stamp, odometry since the
    latest keyframe, odometry history) is row `index` of `FleetGraph._state`
    (graph/agent_state.py)."""

    agent_id: str
    index: int
    frame: str
    keyframe_stamps_us: list[int]
    latest_key: int  # key of the latest keyframe
    keyframe_by_stamp: dict[int, int] = field(default_factory=dict)
    merged_by: list[str] = field(default_factory=list)


@dataclass
class _Candidate:
    """A cross-frame relative pose waiting for a merge: between keyframes, offsets folded in."""

    agent_a: str
    agent_b: str
    key_a: int
    key_b: int
    T_a_b: gtsam.Pose2
    cov_xyt: np.ndarray
    kind: str
    label: str
    measurement: RelativePoseMeasurement


@dataclass
class _PendingRange:
    """A range whose two ends are in different frames. It becomes the factor (range_m,
    sigma_m) once they share one; the range-merge fits read (fit_range_m, fit_sigma_m), the
    same unless the caller gave another (`FleetGraph.add_range`)."""

    agent_a: str
    agent_b: str
    key_a: int
    key_b: int
    range_m: float
    sigma_m: float
    fit_range_m: float
    fit_sigma_m: float


@dataclass
class _PendingRangeBearing:
    """A range-bearing whose two ends are in different frames (a landmark is in the world)."""

    observer: str
    key_observer: int
    target: str | None  # agent id, or None for a landmark
    key_target: int | None
    landmark_xy_m: np.ndarray | None
    range_m: float
    bearing_rad: float
    sigma_range_m: float
    sigma_bearing_rad: float


class FleetGraph:
    """iSAM2 over all agents of a fleet; see the module docstring for the calling order.

    `config` is read once, here: the per-packet limits below are cached from it.
    """

    def __init__(self, config: GraphConfig | None = None) -> None:
        self.config = cfg = config or GraphConfig()
        self._keyframe_distance_m = cfg.keyframe_distance_m
        self._keyframe_angle_rad = cfg.keyframe_angle_rad
        # NaN for None: the compiled keyframe test skips it then (graph/agent_state.py)
        max_s = cfg.keyframe_max_interval_s
        self._keyframe_max_interval_s = math.nan if max_s is None else float(max_s)
        self._history_us = to_stamp_us(cfg.odometry_history_s)
        self._range_min_interval_us = to_stamp_us(cfg.range_min_interval_s)
        self._range_min_interval_across_us = to_stamp_us(cfg.range_min_interval_across_frames_s)
        self._range_merge_interval_us = to_stamp_us(cfg.range_merge_interval_s)
        self._isam = self._new_isam()
        self._agents: dict[str, _Agent] = {}
        self._agent_list: list[_Agent] = []  # by index
        self._state = AgentState()  # the agents' per-packet state, in arrays
        self._records: list[_Record] = []
        self._new_records: list[_Record] = []
        self._new_values = gtsam.Values()
        self._new_guesses: dict[int, gtsam.Pose2] = {}  # the poses in _new_values, by key
        self._rejections: list[Rejection] = []
        # counts by name; a defaultdict, not a Counter: `+= 1` on a Counter costs ~0.3 us in
        # CPython 3.11 (a dict subclass without __getitem__ fast path), twice a defaultdict's
        self._counts: defaultdict[str, int] = defaultdict(int)
        self._candidates: list[_Candidate] = []
        self._pending_ranges: list[_PendingRange] = []
        # ranges pushed out of `_pending_ranges` (the alignment's bounded buffer): kept, up to
        # `config.merge_overflow_size`, and committed once their agents share a frame
        self._overflow_ranges: list[_PendingRange] = []
        # each agent's frame as the per-pair range thinning sees it (`_set_range_intervals`),
        # and, after a merge, the stamp after which it follows the agents' frames again
        self._interval_frames: list[str] = []
        self._intervals_due_us: int | None = None
        # cross-frame ranges closer than `range_merge_interval_s` after their pair's latest
        # buffered one: never fitted, kept (up to `merge_unfitted_size`) for the graph, and each
        # pair's latest buffered stamp (`_range_at`)
        self._unfitted_ranges: list[_PendingRange] = []
        self._fitted_range_us: dict[tuple[str, str], int] = {}
        self._pending_range_bearings: list[_PendingRangeBearing] = []
        self._last_range_bearing_us: dict[tuple[str, str], int] = {}
        self._journal: list[JournalEntry] = []  # see `_journaled`
        self._journal_depth = 0
        self._estimates: dict[int, gtsam.Pose2] = {}  # see `_estimate`
        self._estimates_of: Any = None  # the iSAM2 they were read from
        # rebases (graph/graph_state.py): the plain-data state of the last one (None: none yet),
        # how many records were built from it, the record count of the next one
        self._base: dict[str, Any] | None = None
        self._base_records = 0
        self._rebase_at: int | None = cfg.rebase_every_factors
        self._rebase_blocked: str | None = None  # why this graph cannot rebase

    # --- agents and odometry -----------------------------------------------------------------

    @_journaled
    def add_agent(
        self,
        agent_id: str,
        start_xyt: np.ndarray | None = None,
        *,
        stamp_s: float = 0.0,
        start_cov_xyt: np.ndarray | None = None,
    ) -> None:
        """Register an agent: anchored in the world with `start_xyt`, else in its own frame."""
        if agent_id in self._agents:
            raise InputError(f"agent {agent_id!r} is already registered: register each id once")
        anchored = start_xyt is not None
        index = len(self._agents)
        key = pose_key(index, 0)
        start = np.asarray(start_xyt, dtype=float) if anchored else np.zeros(3)
        guess = pose2(start)
        if anchored and start_cov_xyt is not None:
            first = factors.absolute_pose_factor(key, start, start_cov_xyt)
            kind, gauge_of = "prior", None
        elif anchored:
            first = factors.prior_factor(
                key,
                start,
                sigma_xy_m=self.config.prior_sigma_xy_m,
                sigma_theta_rad=self.config.prior_sigma_theta_rad,
            )
            kind, gauge_of = "prior", None
        else:
            first = factors.prior_factor(
                key,
                start,
                sigma_xy_m=self.config.gauge_sigma_xy_m,
                sigma_theta_rad=self.config.gauge_sigma_theta_rad,
            )
            kind, gauge_of = "gauge", agent_id
        # nothing below raises: the agent is registered whole or not at all
        stamp_us = to_stamp_us(stamp_s)
        agent = _Agent(
            agent_id=agent_id,
            index=self._state.add(stamp_us),
            frame=WORLD_FRAME if anchored else own_frame(agent_id),
            keyframe_stamps_us=[stamp_us],
            latest_key=key,
        )
        agent.keyframe_by_stamp[stamp_us] = 0
        self._agents[agent_id] = agent
        self._agent_list.append(agent)
        self._insert_guess(key, guess)
        self._commit(first, kind, gauge_of=gauge_of)
        self._interval_frames.append(agent.frame)
        self._set_range_intervals()

    def _set_range_intervals(self) -> None:
        """Each pair's range thinning interval from `_interval_frames`: `range_min_interval_s`
        in one frame, `range_min_interval_across_frames_s` across."""
        frames = self._interval_frames
        same = np.equal.outer(np.array(frames, dtype=object), np.array(frames, dtype=object))
        n = len(frames)
        self._state.range_interval_us[:n, :n] = np.where(
            same, self._range_min_interval_us, self._range_min_interval_across_us
        )

    def _refresh_range_intervals(self, stamp_us: int) -> None:
        """After a merge the intervals follow the new frames from the next stamp on, not within
        the stamp of the merge: `add_step` thins a whole stamp's ranges in one compiled call
        before any of them can merge, and the per-range path must give the same outcomes
        (`tests/graph/test_add_step.py`)."""
        due = self._intervals_due_us
        if due is not None and stamp_us > due:
            self._interval_frames = [a.frame for a in self._agent_list]
            self._set_range_intervals()
            self._intervals_due_us = None

    def add_odometry(
        self, agent_id: str, stamp_s: float, delta_xyt: np.ndarray, cov_xyt: np.ndarray
    ) -> None:
        """Body-frame motion since the agent's previous packet, eq. (1), with covariance Q.

        The per-packet path: one compiled call (graph/agent_state.py: the composition, the
        history entry, the keyframe test); GTSAM only when the motion since the latest keyframe
        closes a new one. `add_step` takes a whole stamp of agents in one call.
        """
        agent = self._agents.get(agent_id) or self._agent(agent_id)
        stamp_us = round(stamp_s * 1e6)  # to_stamp_us, inlined
        st = self._state
        try:  # the compiled kernel at once: float64 C-ordered arrays, as the odometry models give
            status = odometry_packet(
                st.ints,
                st.hist_i,
                st.hist_f,
                agent.index,
                stamp_us,
                delta_xyt,
                cov_xyt,
                self._keyframe_distance_m,
                self._keyframe_angle_rad,
                self._keyframe_max_interval_s,
                self._history_us,
                st.closed,
                st.closed_cov,
            )
        except (TypeError, ValueError):  # any other input (~100 us: numba's dispatch error)
            delta_xyt, cov_xyt = odometry_arrays(delta_xyt, cov_xyt)
            return self.add_odometry(agent_id, stamp_s, delta_xyt, cov_xyt)
        if status > 0:
            if status == HISTORY_FULL:
                st.grow_history()
                return self.add_odometry(agent_id, stamp_s, delta_xyt, cov_xyt)
            raise InputError(
                f"odometry of {agent_id!r} at {stamp_s} s is not after its previous stamp "
                f"{st.last_us(agent.index) * 1e-6} s: send packets in stamp order"
            )
        # journaled inline, once it cannot raise (it never nests; a decorator costs ~0.5 us)
        self._journal.append(("add_odometry", (agent_id, stamp_s, delta_xyt, cov_xyt), None))
        if status:
            self._new_keyframe(agent, stamp_us, st.closed[0], st.closed_cov[0])

    def add_step(self, packets: StepPackets) -> list[str]:
        """One stamp of a fleet in one call: `add_odometry` for each odometry row, then
        `add_range` for each range, in that order, with the same result and the range outcomes.

        The fleet's per-packet work (composition, history, keyframe tests, range thinning, the
        keyframes ranges force) is one compiled call (graph/agent_state.py `step`); only what
        GTSAM builds comes back to Python. Build `packets` with `step_packets`. Everything is
        checked before anything changes: a refused step leaves the graph as it was.
        """
        if self._journal_depth:  # journaled inline (an outermost call: nothing calls it inside)
            raise GraphError("add_step inside another FleetGraph call")
        entry = ("add_step", (packets,), None)
        self._journal.append(entry)
        stamp_us = round(packets.stamp_s * 1e6)  # to_stamp_us, inlined
        if self._intervals_due_us is not None:
            self._refresh_range_intervals(stamp_us)
        st = self._state
        odometry, agents = packets.odometry, packets.agents
        n_ranges = len(packets.range_m)
        events = st.events
        if st.count + n_ranges > len(events):  # room for every keyframe and range it may list
            events = st.events_for(n_ranges)
        while True:
            st.serial += 1
            status, where, n_events = step_unchecked(  # the arrays' types: see agent_state
                st.ints,
                st.hist_i,
                st.hist_f,
                st.last_range_us,
                st.count,
                st.serial,
                stamp_us,
                odometry,
                agents,
                len(odometry),
                self._keyframe_distance_m,
                self._keyframe_angle_rad,
                self._keyframe_max_interval_s,
                self._history_us,
                st.range_interval_us,
                events,
                st.closed,
                st.closed_cov,
            )
            if status != HISTORY_FULL:
                break
            st.grow_history()
        if status:
            self._journal[-1] = (*entry, "raised")
            raise InputError(self._step_refusal(packets, status, where))
        outcomes = ["thinned"] * n_ranges
        if not n_events:
            if n_ranges:
                self._counts["ranges_thinned"] += n_ranges
            return outcomes
        self._journal_depth = 1
        try:
            self._step_events(packets, stamp_us, events[:n_events].tolist(), outcomes)
        except BaseException:
            self._journal[-1] = (*entry, "raised")
            raise
        finally:
            self._journal_depth = 0
        return outcomes

    def _step_events(
        self, packets: StepPackets, stamp_us: int, events: list[int], outcomes: list[str]
    ) -> None:
        """The GTSAM side of a step's events (graph/agent_state.py `step`), in their order."""
        agents, closed, closed_cov = self._agent_list, self._state.closed, self._state.closed_cov
        first_range = len(packets.odometry)
        pairs, ranges, sigmas = packets.agents, packets.range_m, packets.range_sigma_m
        fit_ranges, fit_sigmas = packets.fit_range_m, packets.fit_range_sigma_m  # set by now
        assert fit_ranges is not None and fit_sigmas is not None
        m = 0
        for e in events:
            if e >= 0:
                self._new_keyframe(agents[e], stamp_us, closed[m], closed_cov[m])
                m += 1
                continue
            r = -1 - e
            a = agents[pairs[first_range + 2 * r]]
            b = agents[pairs[first_range + 2 * r + 1]]
            # both have their latest keyframe at the stamp now (`_key_at` would return them)
            outcomes[r] = self._range_at(
                a,
                b,
                stamp_us,
                a.latest_key,
                b.latest_key,
                float(ranges[r]),
                float(sigmas[r]),
                float(fit_ranges[r]),
                float(fit_sigmas[r]),
            )
        kept = sum(1 for e in events if e < 0)
        if kept < len(outcomes):
            self._counts["ranges_thinned"] += len(outcomes) - kept

    def step_packets(
        self,
        stamp_s: float,
        odometry: Iterable[tuple[str, Any, Any]] = (),
        ranges: Iterable[tuple[str, str, float, float | None]] = (),
        fits: Iterable[tuple[float, float] | None] | None = None,
    ) -> StepPackets:
        """`add_step`'s input from (agent, delta_xyt, cov_xyt) odometry and (agent, other,
        range_m, sigma_m or None: the config's) ranges; agent ids checked, arrays converted.
        `fits`, one per range: what the range-merge fits read, as `add_range`'s `fit`."""
        odometry, ranges = list(odometry), list(ranges)
        rows = [self._agent(a).index for a, _, _ in odometry]
        for a, b, _, _ in ranges:
            rows += (self._agent(a).index, self._agent(b).index)
        packed = np.empty((len(odometry), 12))
        for row, (_, d, q) in zip(packed, odometry, strict=True):
            delta, cov = odometry_arrays(d, q)
            row[:3], row[3:] = delta, cov.reshape(9)
        default = self.config.range_sigma_m
        range_m = np.array([r for _, _, r, _ in ranges], dtype=float)
        sigma_m = np.array([default if s is None else s for _, _, _, s in ranges], dtype=float)
        fit_m, fit_sigma_m = None, None
        if fits is not None:
            fits = list(fits)
            if len(fits) != len(ranges):
                raise InputError(f"{len(fits)} fits for {len(ranges)} ranges: one each (or None)")
            fit_m, fit_sigma_m = range_m.copy(), sigma_m.copy()
            for k, f in enumerate(fits):
                if f is not None:
                    fit_m[k], fit_sigma_m[k] = _checked_fit(f)
        return StepPackets(
            stamp_s=float(stamp_s),
            odometry=packed,
            agents=np.array(rows, dtype=np.int64),
            range_m=range_m,
            range_sigma_m=sigma_m,
            fit_range_m=fit_m,
            fit_range_sigma_m=fit_sigma_m,
        )

    def _step_refusal(self, packets: StepPackets, status: int, where: int) -> str:
        """What is wrong with a refused step, and how to fix it."""
        ids, stamp_s = self._agent_list, packets.stamp_s
        if status == UNKNOWN_AGENT:
            return (
                f"step at {stamp_s} s names agent index {packets.agents[where]}, but the graph "
                f"has {len(ids)} agents: build the step with FleetGraph.step_packets"
            )
        if status in (STAMP_NOT_AFTER, DUPLICATE_AGENT):
            agent = ids[packets.odometry_agents[where]]
            if status == DUPLICATE_AGENT:
                return f"step at {stamp_s} s has two odometry rows of {agent.agent_id!r}: one each"
            last_s = self._state.last_us(agent.index) * 1e-6
            return (
                f"odometry of {agent.agent_id!r} at {stamp_s} s is not after its previous stamp "
                f"{last_s} s: send packets in stamp order"
            )
        a, b = (ids[i].agent_id for i in packets.range_agents[where])
        if status == RANGE_SELF:
            return f"range from {a!r} to itself: ranges are between two agents"
        assert status == RANGE_NOT_REACHED, status
        return (
            f"range {a!r}-{b!r} at {stamp_s} s: both agents need odometry up to that stamp "
            "first (an odometry row in the step, or an earlier add_odometry at that stamp)"
        )

    def _new_keyframe(
        self, agent: _Agent, stamp_us: int, odometry_xyt: np.ndarray, cov_xyt: np.ndarray
    ) -> int:
        """The GTSAM side of a keyframe just closed at `stamp_us` (the agent's state already
        says so): the between factor of the closed odometry and the new pose's guess."""
        key_prev = agent.latest_key
        stamps = agent.keyframe_stamps_us
        index = len(stamps)
        stamps.append(stamp_us)
        agent.keyframe_by_stamp[stamp_us] = index
        key = agent.latest_key = pose_key(agent.index, index)
        x, y, theta = odometry_xyt.tolist()
        delta = gtsam.Pose2(x, y, theta)
        guess = self._new_guesses.get(key_prev)
        if guess is None:
            guess = self._estimate(key_prev)
        guess = guess.compose(delta)
        self._new_values.insert(j=key, pose2=guess)  # `_insert_guess`, inlined
        self._new_guesses[key] = guess
        factor = factors.keyframe_odometry_factor(key_prev, key, delta, cov_xyt)
        self._new_records.append(_Record(factor, "odometry"))  # `_commit`, inlined
        return key

    def _add_keyframe(self, agent: _Agent) -> int:
        """Close the pending odometry into a between factor to a new keyframe at the last stamp."""
        st = self._state
        close_keyframe(st.ints, st.hist_i, st.hist_f, agent.index, st.closed, st.closed_cov)
        return self._new_keyframe(agent, st.last_us(agent.index), st.closed[0], st.closed_cov[0])

    def _key_at(self, agent: _Agent, stamp_us: int) -> int | None:
        """Keyframe key at exactly this stamp, making one at the agent's latest stamp if needed."""
        if stamp_us in agent.keyframe_by_stamp:
            return pose_key(agent.index, agent.keyframe_by_stamp[stamp_us])
        if stamp_us == self._state.ints[agent.index, LAST_US]:
            return self._add_keyframe(agent)
        return None

    def _attach(self, agent: _Agent, stamp_us: int) -> tuple[int, Increment] | None:
        """(keyframe key, odometry from it to the stamp) for a stamp in the odometry history."""
        key = self._key_at(agent, stamp_us)
        if key is not None:
            return key, IDENTITY
        if stamp_us < self._state.last_us(agent.index) - self._history_us:
            return None
        entry = self._state.history_at(agent.index, stamp_us)
        if entry is None:
            return None
        return pose_key(agent.index, entry[0]), entry[1]

    # --- ranges, eq. (3) / (17) ----------------------------------------------------------------

    def add_range(
        self,
        agent_a: str,
        agent_b: str,
        stamp_s: float,
        range_m: float,
        sigma_m: float | None = None,
        fit: tuple[float, float] | None = None,
    ) -> str:
        """Range d_ab at a stamp both agents have reached; returns committed/buffered/thinned.

        `fit` (range_m, sigma_m): what the range-merge fits read while the agents are in
        different frames, where it is not the range committed (default: the range itself).
        `fusion.two_way_ranges = "combine_after_fit"` commits a two-way pair's mean and fits its
        first direction, the one the merge gates were tuned on (`_try_range_merge`).

        The per-packet path: most ranges are thinned (a pair's previous range is younger than
        `range_min_interval_s`, across frames `range_min_interval_across_frames_s`; after a
        merge, the new frames count from the next stamp: `_refresh_range_intervals`); that case
        is decided first and journaled inline (a pair has a previous range only if both agents
        exist and differ, so nothing below could raise).
        """
        if fit is not None:
            _checked_fit(fit)  # before anything changes, thinned or not
        agents = self._agents
        a, b = agents.get(agent_a), agents.get(agent_b)
        if a is not None and b is not None:
            stamp_us = round(stamp_s * 1e6)  # to_stamp_us, inlined
            if self._intervals_due_us is not None:
                self._refresh_range_intervals(stamp_us)
            st = self._state
            last_us = int(st.last_range_us[a.index, b.index])
            if last_us != NO_STAMP and stamp_us - last_us < st.range_interval_us[a.index, b.index]:
                if not self._journal_depth:
                    self._journal.append(
                        ("add_range", (agent_a, agent_b, stamp_s, range_m, sigma_m, fit), None)
                    )
                self._counts["ranges_thinned"] += 1
                return "thinned"
        return self._add_range(agent_a, agent_b, stamp_s, range_m, sigma_m, fit)

    @_journaled_as("add_range")
    def _add_range(
        self,
        agent_a: str,
        agent_b: str,
        stamp_s: float,
        range_m: float,
        sigma_m: float | None,
        fit: tuple[float, float] | None = None,
    ) -> str:
        if agent_a == agent_b:
            raise InputError(f"range from {agent_a!r} to itself: ranges are between two agents")
        agents = self._agents
        a = agents.get(agent_a) or self._agent(agent_a)
        b = agents.get(agent_b) or self._agent(agent_b)
        stamp_us = to_stamp_us(stamp_s)
        key_a, key_b = self._key_at(a, stamp_us), self._key_at(b, stamp_us)
        if key_a is None or key_b is None:
            raise InputError(
                f"range {agent_a!r}-{agent_b!r} at {stamp_s} s: both agents need odometry up to "
                "that stamp first (add_odometry for every agent, then the ranges)"
            )
        sigma = sigma_m if sigma_m is not None else self.config.range_sigma_m
        fit_m, fit_sigma = (range_m, sigma) if fit is None else _checked_fit(fit)
        last = self._state.last_range_us
        last[a.index, b.index] = last[b.index, a.index] = stamp_us
        return self._range_at(a, b, stamp_us, key_a, key_b, range_m, sigma, fit_m, fit_sigma)

    def _range_at(
        self,
        a: _Agent,
        b: _Agent,
        stamp_us: int,
        key_a: int,
        key_b: int,
        range_m: float,
        sigma_m: float,
        fit_range_m: float,
        fit_sigma_m: float,
    ) -> str:
        """A range that is not thinned, between two keyframes: committed, or buffered while the
        agents are in different frames (then it may merge them; the fits read `fit_*`).

        Across frames the graph keeps a range every `range_min_interval_across_frames_s` (0.1
        s), but only those `range_merge_interval_s` (0.5 s) apart per pair go to the merge
        buffer that the alignment fits; the rest wait in `_unfitted_ranges` and become factors
        with the others once the pair shares a frame. Until session 15 the graph kept one range
        per 0.5 s per pair across frames, so at 10 Hz it dropped 4 of 5 of the ranges that
        place a merged frame: batch LM started from the truth over its factors landed on the
        same estimate, mixed radio 18001's a2, a3 and a5 2.4-2.6 m off (about 1 m now). The fit
        keeps its 0.5 s: session 13 fitted ranges 0.2 s apart, whose shared dead-reckoning error
        the rigid fit counts as independent, and merged falsely (docs/frontend.md, sessions 13
        and 15). In the graph that error is the odometry's, modelled."""
        if a.frame == b.frame:  # no _PendingRange for a range committed at once
            self._commit_range(key_a, key_b, range_m, sigma_m)
            return "committed"
        pending = _PendingRange(
            a.agent_id, b.agent_id, key_a, key_b, range_m, sigma_m, fit_range_m, fit_sigma_m
        )
        pair = (a.agent_id, b.agent_id) if a.agent_id < b.agent_id else (b.agent_id, a.agent_id)
        fitted_us = self._fitted_range_us.get(pair)
        if fitted_us is not None and stamp_us - fitted_us < self._range_merge_interval_us:
            self._counts["ranges_buffered_unfitted"] += 1
            self._keep_unmerged(self._unfitted_ranges, pending, self.config.merge_unfitted_size)
            return "buffered"
        self._fitted_range_us[pair] = stamp_us
        self._pending_ranges.append(pending)
        self._counts["ranges_buffered"] += 1
        oldest = self._oldest_past_bound(pending)
        if oldest is not None:
            # oldest first out of the alignment's buffer (bounded cost of the fit), but kept for
            # the graph: until 2026-12-14 it was dropped, so a frame merged after more than
            # `merge_buffer_size` cross-frame ranges lost the older ones. On radio (ranges are
            # all there is) the merged agents then sat 2-4 m off: held-out radio outdoor 9003's
            # a5 2.07 m, dev indoor 4002's a1, a3, a4 2.6-3.8 m (docs/frontend.md, session 9)
            self._counts["ranges_overflowed"] += 1
            overflow = self._pending_ranges.pop(oldest)
            self._keep_unmerged(self._overflow_ranges, overflow, self.config.merge_overflow_size)
        self._try_range_merge(a.frame, b.frame)
        return "committed" if a.frame == b.frame else "buffered"

    def _range_frames(self, r: _PendingRange) -> frozenset[str]:
        return frozenset((self._agents[r.agent_a].frame, self._agents[r.agent_b].frame))

    def _buffer_key(self, r: _PendingRange) -> frozenset[str] | None:
        """The bound a buffered range counts against: its frame pair's
        (`range_buffer_per_frame_pair`), else the one buffer all pairs share (None)."""
        return self._range_frames(r) if self.config.range_buffer_per_frame_pair else None

    def _oldest_past_bound(self, new: _PendingRange) -> int | None:
        """Index in `_pending_ranges` of the range to push out after `new` was appended, or
        None while within `merge_buffer_size`: the oldest that counts against the same bound
        (`_buffer_key`).

        Per frame pair since session 21: with one buffer for all pairs, pairs that range at
        once shared it, and a new range fits only at `range_merge_min_count` + 4 k of its
        pair's, so a pair whose share stalls at another count is never fitted again. Fresh
        radio outdoor 22004's a1 ranged a0 for 21 s (43 ranges 0.5 s apart) while two other
        pairs ranged: its count stalled at 21 after 10.5 s, and its last fit was of the first
        20 ranges (9.5 s, sigma 1.25 m where a1 ranged, gate 0.5 m); a1 stayed unmerged.
        `reachable` (gpc_server/frontend/bench.py) fits each pair's own window."""
        key = self._buffer_key(new)
        same = [k for k, r in enumerate(self._pending_ranges) if self._buffer_key(r) == key]
        return same[0] if len(same) > self.config.merge_buffer_size else None

    def _keep_unmerged(self, kept: list[_PendingRange], r: _PendingRange, size: int) -> None:
        """Append a cross-frame range to a list that holds it until a merge, at most `size`:
        the oldest is dropped (and counted) first."""
        kept.append(r)
        if len(kept) > size:
            kept.pop(0)
            self._counts["ranges_dropped_unmerged"] += 1

    # --- relative poses, eq. (18) --------------------------------------------------------------

    @_journaled
    def add_relative_pose(self, measurement: RelativePoseMeasurement) -> str:
        """Gate and commit a relative pose (front-end or scan matching); returns its outcome.

        Outcomes: `committed`, `rejected` (see `rejections`), `pending` (waits for a consistent
        partner before merging two frames) or `merged`.
        """
        m = measurement
        kind = "loop" if m.agent_a == m.agent_b else "relative_pose"
        a, b = self._agent(m.agent_a), self._agent(m.agent_b)
        if m.confidence < self.config.min_relative_pose_confidence:
            return self._reject(kind, m, f"confidence {m.confidence:.2f} below the minimum")
        at_a, at_b = (
            self._attach(a, to_stamp_us(m.stamp_a_s)),
            self._attach(b, to_stamp_us(m.stamp_b_s)),
        )
        if at_a is None or at_b is None:
            return self._reject(kind, m, "stamp not in the odometry history of the agent")
        (key_a, inc_a), (key_b, inc_b) = at_a, at_b
        off_a, cov_off_a = pose2(inc_a[:3]), cov_of(inc_a)
        off_b, cov_off_b = pose2(inc_b[:3]), cov_of(inc_b)
        if key_a == key_b:
            return self._reject(kind, m, "both ends on the same keyframe")
        # T_ka_kb = off_a * T_a_b * off_b^-1, covariance to first order (offsets independent)
        T_a_b = pose2(m.T_a_b_xyt)
        T_kf = off_a.compose(T_a_b).compose(off_b.inverse())
        ad_a = T_a_b.compose(off_b.inverse()).inverse().AdjointMap()
        ad_b = off_b.AdjointMap()
        cov = ad_a @ cov_off_a @ ad_a.T + ad_b @ (np.asarray(m.cov_xyt) + cov_off_b) @ ad_b.T
        label = f"{kind} {key_label(key_a)}->{key_label(key_b)} ({m.provenance})"
        candidate = _Candidate(
            m.agent_a, m.agent_b, key_a, key_b, T_kf, symmetric(cov), kind, label, m
        )
        if a.frame == b.frame:
            return self._gate_and_commit(candidate)
        self._candidates.append(candidate)
        if len(self._candidates) > self.config.merge_buffer_size:
            oldest = self._candidates.pop(0)
            self._reject(oldest.kind, oldest.measurement, "merge candidate expired")
        return self._try_pose_merge(candidate)

    def _gate_and_commit(self, c: _Candidate) -> str:
        """Chi-square gate of the innovation against the current joint marginal of both ends."""
        self.update()
        T_w_a = self._isam.calculateEstimatePose2(c.key_a)
        T_w_b = self._isam.calculateEstimatePose2(c.key_b)
        joint = self._isam.jointMarginalCovariance(gtsam.KeyVector([c.key_a, c.key_b]))
        joint_cov = np.block(
            [
                [joint.at(c.key_a, c.key_a), joint.at(c.key_a, c.key_b)],
                [joint.at(c.key_b, c.key_a), joint.at(c.key_b, c.key_b)],
            ]
        )
        d2 = gating.relative_pose_innovation_sq(T_w_a, T_w_b, joint_cov, c.T_a_b, c.cov_xyt)
        threshold = gating.chi2_threshold(self.config.gate_probability, 3)
        if d2 > threshold:
            return self._reject(c.kind, c.measurement, "chi-square gate", d2, threshold)
        self._commit_relative(c)
        return "committed"

    def _commit_relative(self, c: _Candidate) -> None:
        robust = factors.relative_pose_factor(
            c.key_a,
            c.key_b,
            as_xyt(c.T_a_b),
            c.cov_xyt,
            kernel=self.config.robust_kernel,
            width=self.config.robust_kernel_width,
        )
        plain = factors.relative_pose_factor(c.key_a, c.key_b, as_xyt(c.T_a_b), c.cov_xyt)
        self._commit(robust, c.kind, gaussian=plain)
        self._counts[c.kind] += 1

    # --- map measurements, eq. (17) h_i(x, M) ---------------------------------------------------

    @_journaled
    def add_absolute_pose(
        self, agent_id: str, stamp_s: float, T_world_body_xyt: np.ndarray, cov_xyt: np.ndarray
    ) -> str:
        """Scan-to-map pose in the world frame; gated like a relative pose, merges if unmerged."""
        agent = self._agent(agent_id)
        key = self._key_at(agent, to_stamp_us(stamp_s))
        if key is None:
            raise InputError(
                f"absolute pose of {agent_id!r} at {stamp_s} s: send its odometry up to that "
                "stamp first"
            )
        z, cov = pose2(T_world_body_xyt), symmetric(np.asarray(cov_xyt, dtype=float))
        factor = factors.absolute_pose_factor(key, as_xyt(z), cov)
        if agent.frame != WORLD_FRAME:
            self.update()
            T_W_A = z.compose(self._isam.calculateEstimatePose2(key).inverse())
            self._commit(factor, "absolute_pose")
            frame = agent.frame
            self._merge(WORLD_FRAME, frame, T_W_A, "absolute pose")
            self._settle_after_merge(WORLD_FRAME, frame)
            return "merged"
        self.update()
        estimate = self._isam.calculateEstimatePose2(key)
        innovation = gtsam.Pose2.Logmap(estimate.between(z))
        d2 = float(
            innovation @ np.linalg.solve(self._isam.marginalCovariance(key) + cov, innovation)
        )
        threshold = gating.chi2_threshold(self.config.gate_probability, 3)
        if d2 > threshold:
            stamp_s = self._state.last_us(agent.index) * 1e-6
            m = RelativePoseMeasurement(
                agent_id, agent_id, stamp_s, stamp_s, as_xyt(z), cov, provenance="scan-to-map"
            )
            return self._reject("absolute_pose", m, "chi-square gate", d2, threshold)
        self._commit(factor, "absolute_pose")
        self._counts["absolute_pose"] += 1
        return "committed"

    def _world_key(self, agent_id: str, stamp_s: float, what: str) -> int | None:
        """Key of a merged agent's pose at a stamp, for a factor against the known map M; None
        (counted as `<what>_skipped_unmerged`) while the agent is in its own frame."""
        agent = self._agent(agent_id)
        if agent.frame != WORLD_FRAME:
            self._counts[f"{what}_skipped_unmerged"] += 1
            return None
        key = self._key_at(agent, to_stamp_us(stamp_s))
        if key is None:
            raise InputError(
                f"{what} of {agent_id!r} at {stamp_s} s: send its odometry up to that stamp first"
            )
        return key

    @_journaled
    def add_rssi(
        self,
        agent_id: str,
        stamp_s: float,
        beacon_xy_m: np.ndarray,
        rssi_dbm: float,
        *,
        sigma_db: float,
        tx_power_dbm: float,
        path_loss_exponent: float,
        wall_loss_db: float = 0.0,
    ) -> str:
        """RSSI of a beacon at a known world position (radio agents); needs a merged agent.
        `wall_loss_db`: the attenuation of the walls between them (`factors.rssi_factor`)."""
        return self._commit_rssi(
            factors.rssi_factor,
            1,
            agent_id,
            stamp_s,
            beacon_xy_m,
            rssi_dbm,
            sigma_db=sigma_db,
            tx_power_dbm=tx_power_dbm,
            path_loss_exponent=path_loss_exponent,
            wall_loss_db=wall_loss_db,
        )

    @_journaled
    def add_rssi_scan(
        self,
        agent_id: str,
        stamp_s: float,
        beacons_xy_m: np.ndarray,
        rssi_dbm: np.ndarray,
        *,
        sigma_db: float,
        tx_power_dbm: float,
        path_loss_exponent: float,
        wall_loss_db: np.ndarray,
        floor_dbm: float | None = None,
        unheard_xy_m: np.ndarray | None = None,
        unheard_wall_loss_db: np.ndarray | None = None,
    ) -> str:
        """`add_rssi` for every beacon of one scan, as one factor (`factors.rssi_scan_factor`);
        with `floor_dbm` and `unheard_xy_m`, the beacons it did not hear too (censored
        readings, `factors.unheard_residuals`), counted as `rssi_unheard`."""
        censored: dict[str, Any] = {}
        unheard = 0 if unheard_xy_m is None else len(np.asarray(unheard_xy_m).reshape(-1, 2))
        if unheard:
            censored = {
                "floor_dbm": floor_dbm,
                "unheard_xy_m": unheard_xy_m,
                "unheard_wall_loss_db": unheard_wall_loss_db,
            }
        done = self._commit_rssi(
            factors.rssi_scan_factor,
            len(np.atleast_1d(rssi_dbm)),
            agent_id,
            stamp_s,
            beacons_xy_m,
            rssi_dbm,
            sigma_db=sigma_db,
            tx_power_dbm=tx_power_dbm,
            path_loss_exponent=path_loss_exponent,
            wall_loss_db=wall_loss_db,
            **censored,
        )
        if done == "committed" and unheard:
            self._counts["rssi_unheard"] += unheard
        return done

    def _commit_rssi(
        self, builder: Any, readings: int, agent_id: str, stamp_s: float, *args: Any, **kw: Any
    ) -> str:
        """The factor `builder(key, *args, **kw)` at the agent's keyframe of `stamp_s`, if the
        agent is in the world frame (RSSI of known beacons); `readings` count as RSSI."""
        key = self._world_key(agent_id, stamp_s, "rssi")
        if key is None:
            return "skipped"
        self._commit(builder(key, *args, **kw), "rssi")
        self._counts["rssi"] += readings
        return "committed"

    # --- range and bearing: to known landmarks (eq. (17) h_i(x, M)) and between agents ---------

    @_journaled
    def add_landmark_range(
        self,
        agent_id: str,
        stamp_s: float,
        landmark_xy_m: np.ndarray,
        range_m: float,
        *,
        sigma_m: float,
    ) -> str:
        """Range to a fixed landmark (UWB anchor) of the known map; needs a merged agent.

        Like inter-agent ranges it is a Gaussian known inlier (GNC never drops it); an unmerged
        agent's landmark ranges are skipped and counted (one range cannot fix a frame).
        """
        key = self._world_key(agent_id, stamp_s, "landmark_ranges")
        if key is None:
            return "skipped"
        self._commit(
            factors.landmark_range_factor(key, landmark_xy_m, range_m, sigma_m=sigma_m), "range"
        )
        self._counts["landmark_ranges"] += 1
        return "committed"

    @_journaled
    def add_landmark_range_bearing(
        self,
        agent_id: str,
        stamp_s: float,
        landmark_xy_m: np.ndarray,
        range_m: float,
        bearing_rad: float,
        *,
        sigma_range_m: float,
        sigma_bearing_rad: float,
    ) -> str:
        """Range and bearing to a landmark at a known world position.

        A merged agent's measurement is gated (chi-square, 2 dof, against the pose marginal) and
        committed under the robust kernel. An unmerged agent's is buffered until the buffered
        ones align its frame with the world (`range_bearing.align_frames`), then it merges.
        Outcomes: committed, rejected, buffered, merged.
        """
        agent = self._agent(agent_id)
        key = self._key_at(agent, to_stamp_us(stamp_s))
        if key is None:
            raise InputError(
                f"landmark range-bearing of {agent_id!r} at {stamp_s} s: send its odometry up to "
                "that stamp first"
            )
        m = _PendingRangeBearing(
            agent_id,
            key,
            None,
            None,
            np.asarray(landmark_xy_m, dtype=float).reshape(2),
            float(range_m),
            float(bearing_rad),
            sigma_range_m,
            sigma_bearing_rad,
        )
        if agent.frame == WORLD_FRAME:
            return self._gate_range_bearing(m)
        return self._buffer_range_bearing(m, WORLD_FRAME, agent.frame)

    @_journaled
    def add_range_bearing(
        self,
        agent_a: str,
        agent_b: str,
        stamp_s: float,
        range_m: float,
        bearing_rad: float,
        *,
        sigma_range_m: float,
        sigma_bearing_rad: float,
    ) -> str:
        """Range and bearing of agent b's position in agent a's body frame, at a stamp both reached.

        Same frame: gated against the joint marginal and committed robustly. Different frames:
        buffered until the buffered measurements align the two frames, then merged (a
        range-bearing fixes b's position relative to a; a few over time fix the frame rotation).
        Pairs closer than `range_min_interval_s` are thinned. Outcomes: committed, rejected,
        buffered, merged, thinned.
        """
        if agent_a == agent_b:
            raise InputError(f"range-bearing from {agent_a!r} to itself: it is between two agents")
        a, b = self._agent(agent_a), self._agent(agent_b)
        stamp_us = to_stamp_us(stamp_s)
        last_us = self._last_range_bearing_us.get((agent_a, agent_b))
        if last_us is not None and stamp_us - last_us < to_stamp_us(
            self.config.range_min_interval_s
        ):
            self._counts["range_bearings_thinned"] += 1
            return "thinned"
        key_a, key_b = self._key_at(a, stamp_us), self._key_at(b, stamp_us)
        if key_a is None or key_b is None:
            raise InputError(
                f"range-bearing {agent_a!r}-{agent_b!r} at {stamp_s} s: both agents need odometry "
                "up to that stamp first (add_odometry for every agent, then the measurements)"
            )
        self._last_range_bearing_us[(agent_a, agent_b)] = stamp_us
        m = _PendingRangeBearing(
            agent_a,
            key_a,
            agent_b,
            key_b,
            None,
            float(range_m),
            float(bearing_rad),
            sigma_range_m,
            sigma_bearing_rad,
        )
        self._settle_range_bearings()
        if a.frame == b.frame:
            return self._gate_range_bearing(m)
        return self._buffer_range_bearing(m, a.frame, b.frame)

    def _range_bearing_factor(
        self, m: _PendingRangeBearing, kernel: RobustKernel
    ) -> gtsam.NonlinearFactor:
        width = self.config.robust_kernel_width
        if m.key_target is None:
            assert m.landmark_xy_m is not None
            return factors.landmark_range_bearing_factor(
                m.key_observer,
                m.landmark_xy_m,
                m.range_m,
                m.bearing_rad,
                sigma_range_m=m.sigma_range_m,
                sigma_bearing_rad=m.sigma_bearing_rad,
                kernel=kernel,
                width=width,
            )
        return factors.range_bearing_factor(
            m.key_observer,
            m.key_target,
            m.range_m,
            m.bearing_rad,
            sigma_range_m=m.sigma_range_m,
            sigma_bearing_rad=m.sigma_bearing_rad,
            kernel=kernel,
            width=width,
        )

    def _commit_range_bearing(self, m: _PendingRangeBearing) -> None:
        kind = "landmark_range_bearing" if m.key_target is None else "range_bearing"
        self._commit(
            self._range_bearing_factor(m, self.config.robust_kernel),
            kind,
            gaussian=self._range_bearing_factor(m, "none"),
        )
        self._counts[kind] += 1

    def _gate_range_bearing(self, m: _PendingRangeBearing) -> str:
        """Chi-square gate (2 dof) of the innovation against the marginal of the pose(s)."""
        self.update()
        T_obs = self._isam.calculateEstimatePose2(m.key_observer)
        if m.key_target is None:
            assert m.landmark_xy_m is not None
            z, jac, _ = range_bearing.predict(T_obs, m.landmark_xy_m)
            cov = self._isam.marginalCovariance(m.key_observer)
        else:
            z, jac_a, jac_b = range_bearing.predict_between(
                T_obs, self._isam.calculateEstimatePose2(m.key_target)
            )
            keys = [m.key_observer, m.key_target]
            joint = self._isam.jointMarginalCovariance(gtsam.KeyVector(keys))
            cov = np.block([[joint.at(i, j) for j in keys] for i in keys])
            jac = np.hstack([jac_a, jac_b])
        innovation = range_bearing.residual(z, m.range_m, m.bearing_rad)
        s = jac @ cov @ jac.T + np.diag([m.sigma_range_m**2, m.sigma_bearing_rad**2])
        d2 = float(innovation @ np.linalg.solve(symmetric(s), innovation))
        threshold = gating.chi2_threshold(self.config.gate_probability, 2)
        if d2 > threshold:
            kind = "landmark_range_bearing" if m.key_target is None else "range_bearing"
            self._rejections.append(
                Rejection(
                    kind=kind,
                    agent_a=m.observer,
                    agent_b=m.target or "landmark",
                    stamp_a_s=self._stamp_of(m.key_observer),
                    stamp_b_s=self._stamp_of(m.key_observer),
                    reason="chi-square gate",
                    mahalanobis_sq=d2,
                    threshold=threshold,
                    provenance="range-bearing",
                )
            )
            self._counts["rejected:chi-square gate"] += 1
            self._counts["rejected"] += 1
            return "rejected"
        self._commit_range_bearing(m)
        return "committed"

    def _stamp_of(self, key: int) -> float:
        agent_index, keyframe = split_pose_key(key)
        agent = next(a for a in self._agents.values() if a.index == agent_index)
        return agent.keyframe_stamps_us[keyframe] * 1e-6

    def _buffer_range_bearing(self, m: _PendingRangeBearing, frame_a: str, frame_b: str) -> str:
        self._pending_range_bearings.append(m)
        self._counts["range_bearings_buffered"] += 1
        if len(self._pending_range_bearings) > self.config.merge_buffer_size:
            self._pending_range_bearings.pop(0)
            self._counts["range_bearings_dropped_unmerged"] += 1
        return "merged" if self._try_range_bearing_merge(frame_a, frame_b) else "buffered"

    def _frames_of_rb(self, m: _PendingRangeBearing) -> tuple[str, str]:
        """(observer's frame, target's frame); a landmark is in the world."""
        target = WORLD_FRAME if m.target is None else self._agents[m.target].frame
        return self._agents[m.observer].frame, target

    def _try_range_bearing_merge(self, frame_a: str, frame_b: str) -> bool:
        """Align frames A and B from the buffered range-bearings between them; merge if sound.

        Accepted when at least `RANGE_BEARING_MERGE_MIN` measurements are inliers, they are 3/4
        of the buffer, their whitened RMS is at most `range_merge_max_rms`, and the transform's
        sigmas are within `range_merge_max_sigma_m` (where the moved frame's agents measured,
        `_moved_frame_sigma_m`) / `_rad`. Outliers are dropped.
        """
        cfg = self.config
        group = [
            m
            for m in self._pending_range_bearings
            if set(self._frames_of_rb(m)) == {frame_a, frame_b}
        ]
        if len(group) < RANGE_BEARING_MERGE_MIN:
            return False
        self.update()
        observer_xyt = np.array([as_xyt(self._current_guess(m.key_observer)) for m in group])
        in_a = np.array([self._frames_of_rb(m)[0] == frame_a for m in group])
        target_xy = np.array(
            [
                m.landmark_xy_m
                if m.key_target is None
                else as_xyt(self._current_guess(m.key_target))[:2]
                for m in group
            ]
        )
        z = np.array([[m.range_m, m.bearing_rad] for m in group])
        sigmas = np.array([[m.sigma_range_m, m.sigma_bearing_rad] for m in group])
        fit = range_bearing.align_frames(observer_xyt, in_a, target_xy, z, sigmas)
        sigma_theta_rad = np.sqrt(np.abs(fit.cov_xyt[2, 2]))
        # each measurement's end in A and its end in B, in their own frames
        p_a = np.where(in_a[:, None], observer_xyt[:, :2], target_xy)
        p_b = np.where(in_a[:, None], target_xy, observer_xyt[:, :2])
        ok = (
            int(fit.inliers.sum()) >= RANGE_BEARING_MERGE_MIN
            and fit.inliers.mean() >= 0.75
            and fit.rms_whitened <= cfg.range_merge_max_rms
            and _moved_frame_sigma_m(frame_b, fit.T_A_B, fit.cov_xyt, p_a, p_b)
            <= cfg.range_merge_max_sigma_m
            and sigma_theta_rad <= cfg.range_merge_max_sigma_rad
        )
        _log.debug("range-bearing alignment %s-%s: %s accepted=%s", frame_a, frame_b, fit, ok)
        if not ok:
            self._counts["range_bearing_alignments_refused"] += 1
            return False
        for m, inlier in zip(group, fit.inliers, strict=True):
            self._pending_range_bearings.remove(m)
            if inlier:
                self._commit_range_bearing(m)
            else:
                self._counts["range_bearings_dropped_outlier"] += 1
        self._merge(frame_a, frame_b, fit.T_A_B, f"{int(fit.inliers.sum())} range-bearings")
        self._settle_after_merge(frame_a, frame_b)
        self._settle_range_bearings()
        return True

    def _settle_range_bearings(self) -> None:
        """Buffered range-bearings whose ends now share a frame (after any merge) are gated."""
        for m in [m for m in self._pending_range_bearings if len(set(self._frames_of_rb(m))) == 1]:
            self._pending_range_bearings.remove(m)
            self._gate_range_bearing(m)

    # --- merging frames --------------------------------------------------------------------------

    def _try_pose_merge(self, new: _Candidate) -> str:
        """PCM-style: merge two frames once enough pairwise-consistent relative poses agree."""
        self.update()
        frame_a = self._agents[new.agent_a].frame
        frame_b = self._agents[new.agent_b].frame
        pair = self._frames_of(new)
        same_pair = [c for c in self._candidates if self._frames_of(c) == pair]
        implied = {id(c): self._implied_transform(c, frame_a) for c in same_pair}
        threshold = gating.chi2_threshold(self.config.gate_probability, 3)

        def consistent(c1: _Candidate, c2: _Candidate) -> bool:
            (T1, S1), (T2, S2) = implied[id(c1)], implied[id(c2)]
            return gating.frame_transforms_distance_sq(T1, S1, T2, S2) <= threshold

        clique = [new]
        for c in same_pair:
            if c is not new and all(consistent(c, member) for member in clique):
                clique.append(c)
        if len(clique) < self.config.merge_min_consistent:
            self._counts["merge_candidates"] += 1
            return "pending"
        T_A_B, _ = implied[id(new)]
        for c in clique:
            self._candidates.remove(c)
            self._commit_relative(c)
        self._merge(frame_a, frame_b, T_A_B, f"{len(clique)} consistent relative poses")
        self._settle_after_merge(frame_a, frame_b)
        return "merged"

    def _frames_of(self, c: _Candidate) -> tuple[str, str]:
        frames = (self._agents[c.agent_a].frame, self._agents[c.agent_b].frame)
        return frames if frames[0] <= frames[1] else (frames[1], frames[0])

    def _implied_transform(self, c: _Candidate, frame_a: str) -> tuple[gtsam.Pose2, np.ndarray]:
        """T_A_B between the frames of c's agents, oriented so that A is `frame_a`."""
        T, cov = gating.implied_frame_transform(
            self._isam.calculateEstimatePose2(c.key_a),
            self._isam.marginalCovariance(c.key_a),
            self._isam.calculateEstimatePose2(c.key_b),
            self._isam.marginalCovariance(c.key_b),
            c.T_a_b,
            c.cov_xyt,
        )
        if self._agents[c.agent_a].frame == frame_a:
            return T, cov
        return T.inverse(), inverse_cov_xyt(T, cov)

    def _try_range_merge(self, frame_a: str, frame_b: str, *, pooled: bool = False) -> None:
        """Align two frames from buffered ranges once there are enough, and merge if unambiguous.

        A new range tries at `range_merge_min_count` ranges of the pair, then at every 4 more;
        `pooled` (after a merge, `_retry_pooled_ranges`) tries at any count past the minimum."""
        cfg = self.config
        frames = frozenset((frame_a, frame_b))
        ranges = [r for r in self._pending_ranges if self._range_frames(r) == frames]
        excess = len(ranges) - cfg.range_merge_min_count
        # a full buffer fits on every new range, whatever `merge_buffer_size` is
        if excess < 0 or (excess % 4 and not pooled and len(ranges) < cfg.merge_buffer_size):
            return
        self.update()
        p_a, p_b = np.zeros((len(ranges), 2)), np.zeros((len(ranges), 2))
        for k, r in enumerate(ranges):
            in_a = self._agents[r.agent_a].frame == frame_a
            key_in_a, key_in_b = (r.key_a, r.key_b) if in_a else (r.key_b, r.key_a)
            p_a[k] = self._isam.calculateEstimatePose2(key_in_a).translation()
            p_b[k] = self._isam.calculateEstimatePose2(key_in_b).translation()
        ranges_m = np.array([r.fit_range_m for r in ranges])
        sigmas_m = np.array([r.fit_sigma_m for r in ranges])
        # Fits on growing prefixes, each started also from the one before (`gating`'s heading
        # grid alone can miss the global minimum: radio outdoor 7001, session 8): the oldest
        # `range_merge_min_count`, all but the newest 4 (the previous attempt's), all.
        held, first = len(ranges) - 4, cfg.range_merge_min_count
        seeds: tuple[gtsam.Pose2, ...] = ()
        if held > first:
            seeds = (
                gating.align_frames_from_ranges(
                    p_a[:first], p_b[:first], ranges_m[:first], sigmas_m[:first]
                ).T_A_B,
            )
        earlier = gating.align_frames_from_ranges(
            p_a[:held], p_b[:held], ranges_m[:held], sigmas_m[:held], seeds=seeds
        )
        fit = gating.align_frames_from_ranges(p_a, p_b, ranges_m, sigmas_m, seeds=(earlier.T_A_B,))
        # the gates read each fit's covariance scaled by its residuals (`variance_factor`)
        scaled = cfg.range_merge_scale_by_residuals
        cov = fit.scaled_cov_xyt() if scaled else fit.cov_xyt
        cov_earlier = earlier.scaled_cov_xyt() if scaled else earlier.cov_xyt
        sigma_theta_rad = np.sqrt(cov[2, 2])
        chi2_3 = gating.chi2_threshold(cfg.gate_probability, 3)
        # The fit without the newest 4 ranges must agree with it: ranges along near-straight
        # paths can jump to another minimum that the gates pass (held-out radio 5002 outdoor,
        # session 8: a1-a4 went from (0.2, 7.9) m to (-6.1, -4.0) m at 20 ranges, whitened
        # RMS 0.74 -> 1.99, and merged 3.7-6.0 m off).
        # The translation sigma is taken where B's agents ranged (`point_sigma_m`, as the
        # front-end's frame rule), not at B's origin, which is wherever B's first keyframe was:
        # a heading sigma of 0.04 rad is 1.6 m at an origin 40 m away. Until session 11 it was
        # taken at the origin; held-out lidar mixed 10003's a1 (heading sigma 0.042 rad, 0.33 m
        # where it ranged, 1.56 m at its start) then stayed unmerged (docs/frontend.md).
        # B is the frame `_merge` moves, unless B is the world: then A moves, and the sigma is
        # that of T_B_A where A's agents ranged. Until session 12 it was T_A_B's at the world
        # agents even then, which a range's order picks: held-out lidar outdoor 13003's a4,
        # ranging 19 m from two world agents, was pinned to 0.22 m where it ranged, but was
        # gated on where the world agents sit in a4's frame, 1.23 m (about its heading sigma 0.058
        # rad times the 19 m), and stayed unmerged.
        ok = (
            fit.rms_whitened <= cfg.range_merge_max_rms
            and _moved_frame_sigma_m(frame_b, fit.T_A_B, cov, p_a, p_b)
            <= cfg.range_merge_max_sigma_m
            and sigma_theta_rad <= cfg.range_merge_max_sigma_rad
            and fit.runner_up_gap >= chi2_3
            and gating.frame_transforms_distance_sq(earlier.T_A_B, cov_earlier, fit.T_A_B, cov)
            <= chi2_3
        )
        _log.debug("range alignment %s-%s: %s accepted=%s", frame_a, frame_b, fit, ok)
        if not ok:
            self._counts["range_alignments_refused"] += 1
            return
        for r in ranges:
            self._pending_ranges.remove(r)
            self._commit_range(r.key_a, r.key_b, r.range_m, r.sigma_m)
        self._merge(frame_a, frame_b, fit.T_A_B, f"{len(ranges)} ranges")
        self._settle_after_merge(frame_a, frame_b)

    def _commit_range(self, key_a: int, key_b: int, range_m: float, sigma_m: float) -> None:
        factor = factors.range_factor(key_a, key_b, range_m, sigma_m=sigma_m)
        self._new_records.append(_Record(factor, "range"))  # `_commit`, inlined
        self._counts["ranges"] += 1

    def _settle_after_merge(self, frame_a: str, frame_b: str) -> None:
        """Buffered ranges and relative poses whose ends now share a frame go the normal way;
        then the ranges the merge pooled are fitted (`_retry_pooled_ranges`)."""
        self._pending_ranges = self._commit_settled(self._pending_ranges)
        self._overflow_ranges = self._commit_settled(self._overflow_ranges)
        self._unfitted_ranges = self._commit_settled(self._unfitted_ranges)
        self._rebound_range_buffer()
        for c in [c for c in self._candidates if self._same_frame(c.agent_a, c.agent_b)]:
            self._candidates.remove(c)
            self._gate_and_commit(c)
        self._retry_pooled_ranges(WORLD_FRAME if WORLD_FRAME in (frame_a, frame_b) else frame_a)

    def _rebound_range_buffer(self) -> None:
        """After a merge: the buffer holds the newest `merge_buffer_size` cross-frame ranges
        per bound (`_buffer_key`: per frame pair, or one for all). Pairs the merge joined past
        that bound push their oldest out to the overflow; where the merge committed ranges, the
        newest of the overflow come back in front (older than every buffered one of their
        bound, in the order they were pushed out). With one bound for all pairs nothing passes
        it, since a merge only commits ranges."""
        size, pending, overflow = (
            self.config.merge_buffer_size,
            self._pending_ranges,
            self._overflow_ranges,
        )
        keys = [self._buffer_key(r) for r in pending]
        left: dict[frozenset[str] | None, int] = defaultdict(int)
        for f in keys:
            left[f] += 1
        kept = []
        for r, f in zip(pending, keys, strict=True):
            if left[f] > size:  # the oldest of a pair past the bound
                left[f] -= 1
                self._counts["ranges_overflowed"] += 1
                self._keep_unmerged(overflow, r, self.config.merge_overflow_size)
            else:
                kept.append(r)
        room_of = {f: size - n for f, n in left.items()}
        returned, rest = [], []
        for r in reversed(overflow):
            f = self._buffer_key(r)
            if room_of.setdefault(f, size) > 0:
                room_of[f] -= 1
                returned.append(r)
            else:
                rest.append(r)
        self._pending_ranges = returned[::-1] + kept
        self._overflow_ranges = rest[::-1]
        if returned:
            self._counts["ranges_returned_from_overflow"] += len(returned)

    def _retry_pooled_ranges(self, joined: str) -> None:
        """Fit the joined frame against the world (or, if it is the world, the world against
        each frame) where they now share enough buffered ranges.

        A merge pools the ranges its two frames had with a third, and no new range need come to
        fit them (a new range fits only at `range_merge_min_count` + 4 k). Held-out indoor 12001
        (session 11): a2, a3 and a4 joined one frame, but the graph never fitted that frame
        against the world, whose ranges with them had gone to the overflow (160 ranges in
        all). a2-a4 stayed unmerged (merged 3 of `reachable` 6, radio and
        lidar alike). With the overflow returned (`_settle_after_merge`) and this fit, one
        fit of 50 ranges merged all three, 0.37-0.41 m off (radio). Only fits with the world:
        pooled fits between two unknown frames made a false merge on dev radio indoor 2009 (a1
        into a3 and a4's frame at 20 ranges; a3 and a4 ended 21 m off), and such a merge
        places nobody in the world."""
        counts: dict[str, int] = defaultdict(int)
        for r in self._pending_ranges:
            frames = self._range_frames(r)
            if joined in frames and len(frames) == 2 and WORLD_FRAME in frames:
                counts[next(iter(frames - {joined}))] += 1
        merges = self._counts["merges"]
        for other, n in sorted(counts.items()):
            if n >= self.config.range_merge_min_count:
                self._try_range_merge(joined, other, pooled=True)
                if self._counts["merges"] > merges:
                    return  # that merge retried its own pooled ranges

    def _commit_settled(self, buffer: list[_PendingRange]) -> list[_PendingRange]:
        """Commit the buffered ranges whose agents now share a frame, in order; the rest."""
        rest = []
        for r in buffer:
            if self._same_frame(r.agent_a, r.agent_b):
                self._commit_range(r.key_a, r.key_b, r.range_m, r.sigma_m)
            else:
                rest.append(r)
        return rest

    def _same_frame(self, agent_a: str, agent_b: str) -> bool:
        return self._agents[agent_a].frame == self._agents[agent_b].frame

    def _merge(self, frame_a: str, frame_b: str, T_A_B: gtsam.Pose2, reason: str) -> None:
        """Move every agent of frame B into frame A (or A into B if B is the world), rebuild.

        Call it after committing the factors that justify the merge: the rebuilt iSAM2 holds
        every stored factor, those included, and none of the absorbed frame's gauge priors.
        """
        if frame_b == WORLD_FRAME:
            frame_a, frame_b, T_A_B = frame_b, frame_a, T_A_B.inverse()
        values = self._isam.calculateEstimate()
        values.insert(self._new_values)
        moved = [agent for agent in self._agents.values() if agent.frame == frame_b]
        for agent in moved:
            for k in range(len(agent.keyframe_stamps_us)):
                key = pose_key(agent.index, k)
                values.update(key, T_A_B.compose(values.atPose2(key)))
            agent.frame = frame_a
            agent.merged_by.append(reason)
        st = self._state
        self._intervals_due_us = int(st.ints[: st.count, LAST_US].max())  # from the next stamp
        moved_ids = {agent.agent_id for agent in moved}
        self._records.extend(self._new_records)
        self._new_records, self._new_values, self._new_guesses = [], gtsam.Values(), {}
        for record in self._records:
            record.removed = record.removed or record.gauge_of in moved_ids
        for agent in moved:
            # The gauge prior goes; a weak one stays (merged_anchor_sigma_*: 10 m, 1 rad), so
            # that robust kernels down-weighting every inter-agent factor of an agent never
            # leave its frame nearly free: iSAM2 then stops with IndeterminateLinearSystem
            # (seen with `gpc` on 4 agents). Against 10 Hz odometry it adds next to nothing.
            # It is the agent's (`gauge_of`), so that a later merge drops it with the gauge:
            # until session 7 an agent merged twice kept its first anchor in its first frame's
            # coordinates (mixed sim seed 2010: a4's, 75 m and 63 degrees off once its frame
            # joined the world, turned the world group by 5-7 degrees and put a3 and a4 2.2-2.7
            # m off).
            key = pose_key(agent.index, 0)
            weak = factors.prior_factor(
                key,
                as_xyt(values.atPose2(key)),
                sigma_xy_m=self.config.merged_anchor_sigma_xy_m,
                sigma_theta_rad=self.config.merged_anchor_sigma_theta_rad,
            )
            self._records.append(_Record(weak, "anchor", gauge_of=agent.agent_id))
        graph = gtsam.NonlinearFactorGraph()
        for record in self._records:
            if not record.removed:
                graph.add(record.factor)
        self._isam = self._new_isam()
        self._estimates.clear()
        self._isam.update(graph, values)
        self._counts["merges"] += 1
        _log.info("merged %s into %s via %s", sorted(moved_ids), frame_a, reason)

    # --- solving and reading out -----------------------------------------------------------------

    def update(self) -> None:
        """Push the factors and values added since the last call into iSAM2 (one step).

        With nothing new it returns at once, unjournaled (on a replay it would do nothing).
        Journaled inline, as `_journaled` would (it runs once per stamp).
        """
        if not (self._new_records or self._new_guesses):
            return
        if self._journal_depth:
            self._update()
            return
        journal = self._journal
        journal.append(_UPDATE_ENTRY)
        self._journal_depth = 1
        try:
            self._update()
        except BaseException:
            journal[-1] = (*_UPDATE_ENTRY, "raised")
            raise
        finally:
            self._journal_depth = 0
        at = self._rebase_at
        if at is not None and len(self._records) >= at:
            self._rebase()  # only in an outermost update(): the journal restarts after it

    def _update(self) -> None:
        graph = gtsam.NonlinearFactorGraph()
        for record in self._new_records:
            graph.add(record.factor)
        self._estimates.clear()
        self._isam.update(graph, self._new_values)
        for _ in range(self.config.extra_iterations):
            self._isam.update()
        self._records.extend(self._new_records)
        self._new_records, self._new_values, self._new_guesses = [], gtsam.Values(), {}

    @_journaled
    def latest_estimates(self) -> dict[str, PoseEstimate]:
        """Latest pose of every agent with its marginal covariance (one joint marginal call)."""
        self.update()
        agents = list(self._agents.values())
        if not agents:
            return {}
        joint = self._isam.jointMarginalCovariance(gtsam.KeyVector([a.latest_key for a in agents]))
        estimates = {}
        for agent in agents:
            T = self._latest(agent, joint.at(agent.latest_key, agent.latest_key))
            estimates[agent.agent_id] = PoseEstimate(
                agent_id=agent.agent_id,
                stamp_s=self._state.last_us(agent.index) * 1e-6,
                xyt=np.array(T[:3]),
                cov_xyt=cov_of(T),
                frame=agent.frame,
                merge_state="merged" if agent.frame == WORLD_FRAME else "unmerged",
            )
        return estimates

    @_journaled
    def latest_poses(self) -> dict[str, LatestPose]:
        """Latest pose of every agent, as `latest_estimates` gives it, without the covariances.

        What a new scan needs (where its agent is, in which frame). The joint marginal of the
        agents' latest keys is most of what `latest_estimates` costs: on a 120 s radio run with
        the map, 5.3 of the 22.4 s the fleet's stamps took (a profile, session 18).
        """
        self.update()
        zero = np.zeros((3, 3))
        out = {}
        for agent in self._agents.values():
            T = self._latest(agent, zero)
            out[agent.agent_id] = LatestPose(
                agent_id=agent.agent_id,
                stamp_s=self._state.last_us(agent.index) * 1e-6,
                xyt=np.array(T[:3]),
                frame=agent.frame,
            )
        return out

    def _latest(self, agent: _Agent, cov_at_keyframe: np.ndarray) -> Increment:
        """The agent's latest keyframe estimate (with `cov_at_keyframe`) carried through the
        odometry since it (`compose_increments`)."""
        at_keyframe = from_arrays(as_xyt(self._estimate(agent.latest_key)), cov_at_keyframe)
        return compose_increments(at_keyframe, self._state.pending_of(agent.index))

    @_journaled
    def trajectory(self, agent_id: str) -> Trajectory:
        """Smoothed keyframe poses of one agent (per-key reads, never the whole estimate)."""
        agent = self._agent(agent_id)
        self.update()
        xyt = np.array(
            [
                as_xyt(self._isam.calculateEstimatePose2(pose_key(agent.index, k)))
                for k in range(len(agent.keyframe_stamps_us))
            ]
        )
        stamps = np.array(agent.keyframe_stamps_us) * 1e-6
        return Trajectory(agent_id=agent_id, stamps_s=stamps, xyt=xyt, frame=agent.frame)

    def keyframe_keys(self, agent_id: str) -> list[int]:
        """GTSAM keys of one agent's keyframes, oldest first (to read batch solutions)."""
        agent = self._agent(agent_id)
        return [pose_key(agent.index, k) for k in range(len(agent.keyframe_stamps_us))]

    @_journaled
    def keyframe_covariances(self, agent_id: str) -> np.ndarray:
        """(K, 3, 3) smoothed marginal covariance of every keyframe of one agent (iSAM2)."""
        agent = self._agent(agent_id)
        self.update()
        return np.array(
            [
                symmetric(self._isam.marginalCovariance(pose_key(agent.index, k)))
                for k in range(len(agent.keyframe_stamps_us))
            ]
        )

    def merge_info(self, agent_id: str) -> MergeInfo:
        agent = self._agent(agent_id)
        state: MergeState = "merged" if agent.frame == WORLD_FRAME else "unmerged"
        return MergeInfo(state=state, frame=agent.frame, merged_by=list(agent.merged_by))

    @property
    def rejections(self) -> list[Rejection]:
        return list(self._rejections)

    def counts(self) -> dict[str, int]:
        """Committed, buffered, thinned, rejected (by reason) and merge counts."""
        counts = dict(self._counts)
        counts["keyframes"] = sum(len(a.keyframe_stamps_us) for a in self._agents.values())
        counts["factors"] = sum(not r.removed for r in self._records) + len(self._new_records)
        return counts

    @_journaled
    def batch_problem(self) -> BatchProblem:
        """The committed factors (robust kernels stripped for GNC) and the current estimate."""
        self.update()
        graph, gaussian, inliers = gtsam.NonlinearFactorGraph(), gtsam.NonlinearFactorGraph(), []
        for record in (r for r in self._records if not r.removed):
            if record.kind in _INLIER_KINDS:
                inliers.append(graph.size())
            graph.add(record.factor)
            gaussian.add(record.gaussian if record.gaussian is not None else record.factor)
        return BatchProblem(
            graph=graph,
            gaussian_graph=gaussian,
            initial=self._isam.calculateEstimate(),
            known_inliers=inliers,
        )

    # --- journal (estimator snapshots) ------------------------------------------------------------

    def journal(self) -> list[JournalEntry]:
        """Every outermost public call since the last rebase (all, if none), in order (see
        `_journaled`); arrays by reference, so callers must not mutate an array after passing
        it in."""
        return list(self._journal)

    def replay_journal(self, entries: Iterable[JournalEntry]) -> None:
        """Re-issue journaled calls in order (on a fresh graph: the same iSAM2, bit for bit).

        A call that raised when it was recorded must raise again (and is then passed over); one
        that did not must not: a difference means the journal does not fit this code.
        """
        for entry in entries:
            name, args, kwargs = entry[0], entry[1], entry[2] or {}
            if name not in JOURNALED_METHODS:
                raise GraphError(f"journal entry {name!r} is not a journaled FleetGraph method")
            call = getattr(self, name)
            if len(entry) > 3:
                try:
                    call(*args, **kwargs)
                except Exception:  # noqa: BLE001 - it raised when recorded, too
                    continue
                raise GraphError(f"journal entry {name!r} raised when recorded, not on replay")
            call(*args, **kwargs)

    @classmethod
    def from_journal(
        cls, entries: Iterable[JournalEntry], config: GraphConfig | None = None
    ) -> FleetGraph:
        """A fresh graph with `entries` replayed: equal to the graph that recorded them."""
        graph = cls(config)
        graph.replay_journal(entries)
        return graph

    # --- rebase: the state as plain data (graph/graph_state.py) -----------------------------------

    def rebase(self) -> bool:
        """Rebuild iSAM2 fresh from this graph's plain-data state now (an outermost call); the
        journal restarts. False (and nothing changes) if a factor has no plain form."""
        if self._journal_depth:
            raise GraphError("rebase() from inside another FleetGraph call")
        self.update()
        return self._rebase()

    def _rebase(self) -> bool:
        from graph import graph_state

        try:
            state = graph_state.export_state(self)
            # builds everything first: if the fresh iSAM2 refuses (a GTSAM error), nothing of
            # this graph has changed, and a restored graph fails at the same point the same way
            graph_state.import_state(self, state, reuse=self._base_records)
        except (graph_state.GraphStateError, RuntimeError) as exc:
            self._rebase_blocked, self._rebase_at = f"{type(exc).__name__}: {exc}", None
            _log.info("fleet graph keeps its journal: %s", exc)
            return False
        self._schedule_rebase()
        return True

    def _schedule_rebase(self) -> None:
        every = self.config.rebase_every_factors
        if every is not None and self._rebase_blocked is None:
            n = len(self._records)
            self._rebase_at = n + max(every, n // 8)  # bounded amortised cost as the graph grows

    def base_state(self) -> dict[str, Any] | None:
        """The plain-data state of the last rebase (do not mutate it); `journal()` holds the
        calls since. None: no rebase yet, the journal holds every call."""
        return self._base

    def rebase_status(self) -> dict[str, Any]:
        """Whether this graph rebases (`rebases`: on in the config and not stopped), why it
        stopped (`rebase_blocked`: the factor without a plain form; None: it did not), and the
        records of its last base (`base_records`; 0: none yet)."""
        blocked = self._rebase_blocked
        on = self.config.rebase_every_factors is not None
        return {
            "rebases": on and blocked is None,
            "rebase_blocked": blocked,
            "base_records": self._base_records,
        }

    @classmethod
    def from_state(
        cls,
        state: dict[str, Any],
        entries: Iterable[JournalEntry] = (),
        config: GraphConfig | None = None,
    ) -> FleetGraph:
        """A graph rebuilt from a rebase's state, then `entries` (the journal since) replayed:
        equal, bit for bit, to the graph that recorded them."""
        from graph import graph_state

        graph = cls(config)
        graph_state.import_state(graph, state)
        graph._schedule_rebase()
        graph.replay_journal(entries)
        return graph

    # --- helpers ---------------------------------------------------------------------------------

    def _new_isam(self) -> gtsam.ISAM2:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.config.relinearize_threshold)
        params.relinearizeSkip = self.config.relinearize_skip
        return gtsam.ISAM2(params)

    def _agent(self, agent_id: str) -> _Agent:
        try:
            return self._agents[agent_id]
        except KeyError:
            raise GraphError(f"unknown agent {agent_id!r}: call add_agent first") from None

    def _current_guess(self, key: int) -> gtsam.Pose2:
        guess = self._new_guesses.get(key)
        return guess if guess is not None else self._estimate(key)

    def _estimate(self, key: int) -> gtsam.Pose2:
        """`calculateEstimatePose2(key)`, remembered until the next iSAM2 update.

        Between two updates a second read returns the same pose and changes nothing in iSAM2
        (the first read already brought its lazy delta up to date), so it is skipped: a new
        keyframe's initial guess then reuses the pose `latest_estimates` read. The memo belongs
        to one iSAM2 object and is emptied by every update of it.
        """
        if self._estimates_of is not self._isam:
            self._estimates.clear()
            self._estimates_of = self._isam
        pose = self._estimates.get(key)
        if pose is None:
            pose = self._estimates[key] = self._isam.calculateEstimatePose2(key)
        return pose

    def _insert_guess(self, key: int, guess: gtsam.Pose2) -> None:
        """Initial value of a new pose, for the next iSAM2 update."""
        # keyword arguments make pybind11 pick the Pose2 overload of Values.insert at once
        # (positional, it first tries eight others: ~40 % of the cost of the insert)
        self._new_values.insert(j=key, pose2=guess)
        self._new_guesses[key] = guess

    def _commit(
        self,
        factor: gtsam.NonlinearFactor,
        kind: str,
        *,
        gaussian: gtsam.NonlinearFactor | None = None,
        gauge_of: str | None = None,
    ) -> None:
        self._new_records.append(_Record(factor, kind, gaussian=gaussian, gauge_of=gauge_of))

    def _reject(
        self,
        kind: str,
        m: RelativePoseMeasurement,
        reason: str,
        mahalanobis_sq: float | None = None,
        threshold: float | None = None,
    ) -> str:
        rejection = Rejection(
            kind=kind,
            agent_a=m.agent_a,
            agent_b=m.agent_b,
            stamp_a_s=m.stamp_a_s,
            stamp_b_s=m.stamp_b_s,
            reason=reason,
            mahalanobis_sq=mahalanobis_sq,
            threshold=threshold,
            provenance=m.provenance,
        )
        self._rejections.append(rejection)
        self._counts[f"rejected:{reason}"] += 1
        self._counts["rejected"] += 1
        _log.debug("rejected %s: %s", kind, rejection)
        return "rejected"


JOURNALED_METHODS = frozenset(
    {
        "add_agent",
        "add_odometry",
        "add_step",
        "add_range",
        "add_relative_pose",
        "add_absolute_pose",
        "add_rssi",
        "add_rssi_scan",
        "add_landmark_range",
        "add_landmark_range_bearing",
        "add_range_bearing",
        "update",
        "latest_estimates",
        "latest_poses",
        "trajectory",
        "keyframe_covariances",
        "batch_problem",
    }
)
