"""The per-packet state of every agent of a FleetGraph in arrays, and the compiled kernels on it.

What an odometry packet or a thinned range touches lives here, not in Python objects, so that
a packet costs one compiled call, and a whole stamp of packets (`FleetGraph.add_step`) one call
for the fleet:

- `ints` (agents, 5): the last packet's stamp, the latest keyframe's stamp and index, the
  history's length, and a scratch column (`SEEN`: which step saw the agent last);
- the odometry history, per agent oldest first: `hist_i` (agents, H, 2) the stamp and the
  keyframe index, `hist_f` (agents, H, 9) the odometry from that keyframe to the stamp (a
  `graph.odometry_chain` Increment, eq. (1)/(16)). The latest entry is at the last stamp, so
  its odometry is what is pending since the latest keyframe. The history is what a late
  relative pose attaches to (`FleetGraph._attach`); entries older than `odometry_history_s` are
  refused there, and dropped when an agent's row is full (H doubles when a full row holds
  nothing that old);
- `last_range_us` (agents, agents): the stamp of each pair's latest committed range, both ways
  (`NO_STAMP`: none), and `range_interval_us` (agents, agents) each pair's thinning interval
  (`FleetGraph._set_range_intervals`: one for two agents in one frame, one across frames).

The kernels keep the semantics of the Python path they replaced exactly (the same keyframe
tests, the same floats: `odometry_chain._compose`; `gpc bench graph` checks the updates and the
final estimates bit for bit), and they check everything before they change anything, so a
refused packet or step leaves the state as it was. Agent indices are `FleetGraph`'s
(`_Agent.index`); growing the arrays is Python's job (`AgentState.add`, `grow_history`).

Every array argument of a compiled call costs about 0.2 us of numba's dispatch (measured here:
a call with 2 arrays 0.64 us, `step` with 11 arrays 4.0 us, warm), so a step's inputs come
packed (`graph.types.StepPackets`: one float and one int array) and its outputs share two
arrays.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numba import types as nb_types

from graph.odometry_chain import Increment, _compose, fill_cov

LAST_US, KF_US, KF_INDEX, HIST_LEN, SEEN = range(5)
NO_STAMP = np.iinfo(np.int64).min
# kernel status codes (0: done)
STAMP_NOT_AFTER, HISTORY_FULL, DUPLICATE_AGENT, RANGE_SELF, RANGE_NOT_REACHED = 1, 2, 3, 4, 5
UNKNOWN_AGENT = 6

_INITIAL_AGENTS, _INITIAL_HISTORY = 8, 64


class AgentState:
    """The arrays above, for up to `capacity` agents (grown by doubling, `add`)."""

    def __init__(self) -> None:
        self.count = 0
        self.serial = 0  # steps so far (the SEEN column's marks)
        # a step's events (keyframes closed, ranges kept; see `step`), grown with its ranges
        self.events = np.zeros(_INITIAL_AGENTS + 64, dtype=np.int64)
        self._alloc(_INITIAL_AGENTS, _INITIAL_HISTORY)

    def _alloc(self, agents: int, history: int) -> None:
        self.ints = np.zeros((agents, 5), dtype=np.int64)
        self.hist_i = np.zeros((agents, history, 2), dtype=np.int64)
        self.hist_f = np.zeros((agents, history, 9))
        self.last_range_us = np.full((agents, agents), NO_STAMP, dtype=np.int64)
        self.range_interval_us = np.zeros((agents, agents), dtype=np.int64)
        # the odometry of the keyframes a call closed, row by row: pose and covariance
        self.closed = np.zeros((agents, 3))
        self.closed_cov = np.zeros((agents, 3, 3))

    @property
    def capacity(self) -> int:
        return int(self.ints.shape[0])

    @property
    def history_capacity(self) -> int:
        return int(self.hist_i.shape[1])

    def _resize(self, agents: int, history: int) -> None:
        ints, hist_i, hist_f, last = self.ints, self.hist_i, self.hist_f, self.last_range_us
        intervals = self.range_interval_us
        n, h = self.count, min(history, hist_i.shape[1])
        self._alloc(agents, history)
        self.ints[:n] = ints[:n]
        self.hist_i[:n, :h] = hist_i[:n, :h]
        self.hist_f[:n, :h] = hist_f[:n, :h]
        self.last_range_us[:n, :n] = last[:n, :n]
        self.range_interval_us[:n, :n] = intervals[:n, :n]

    def add(self, stamp_us: int) -> int:
        """A new agent at `stamp_us`, its first keyframe there; returns its index."""
        if self.count == self.capacity:
            self._resize(2 * self.capacity, self.history_capacity)
        i = self.count
        self.count += 1
        self.ints[i] = (stamp_us, stamp_us, 0, 1, 0)
        self.hist_i[i, 0] = (stamp_us, 0)
        self.hist_f[i, 0] = 0.0
        return i

    def events_for(self, ranges: int) -> np.ndarray:
        """The `events` output array, with room for a step with `ranges` ranges."""
        if self.count + ranges > len(self.events):
            self.events = np.zeros(2 * (self.capacity + ranges), dtype=np.int64)
        return self.events

    def grow_history(self) -> None:
        """Double H (a row was full of entries younger than the history horizon)."""
        self._resize(self.capacity, 2 * self.history_capacity)

    def pending_of(self, i: int) -> Increment:
        """Agent i's odometry since its latest keyframe (its latest history entry's)."""
        return tuple(self.hist_f[i, self.ints[i, HIST_LEN] - 1].tolist())

    def last_us(self, i: int) -> int:
        return int(self.ints[i, LAST_US])

    def history(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(stamps_us, keyframe indices, increments (n, 9)) of agent i's history, copies."""
        n = int(self.ints[i, HIST_LEN])
        return (
            self.hist_i[i, :n, 0].copy(),
            self.hist_i[i, :n, 1].copy(),
            self.hist_f[i, :n].copy(),
        )

    def set_agent(
        self,
        i: int,
        *,
        keyframe_us: int,
        keyframe_index: int,
        hist_stamps_us: np.ndarray,
        hist_keyframes: np.ndarray,
        hist_increments: np.ndarray,
    ) -> None:
        """Agent i's row from plain data (a restored state, graph/graph_state.py); its last
        stamp and pending odometry are the history's latest entry's."""
        n = len(hist_stamps_us)
        while n > self.history_capacity:
            self.grow_history()
        self.ints[i] = (hist_stamps_us[-1], keyframe_us, keyframe_index, n, 0)
        self.hist_i[i, :n, 0] = hist_stamps_us
        self.hist_i[i, :n, 1] = hist_keyframes
        self.hist_f[i, :n] = np.asarray(hist_increments, dtype=float).reshape(n, 9)

    def history_at(self, i: int, stamp_us: int) -> tuple[int, Increment] | None:
        """(keyframe index, odometry from it to the stamp) of agent i at exactly `stamp_us`."""
        j = _find(self.hist_i, int(self.ints[i, HIST_LEN]), i, stamp_us)
        if j < 0:
            return None
        return int(self.hist_i[i, j, 1]), tuple(self.hist_f[i, j].tolist())


# --- the kernels ---------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def _find(hist_i, n, i, stamp_us):  # numba types it from the arguments
    """Index of `stamp_us` among agent i's n history entries (their stamps increase), or -1."""
    lo, hi = 0, n
    while lo < hi:
        mid = (lo + hi) // 2
        if hist_i[i, mid, 0] < stamp_us:
            lo = mid + 1
        else:
            hi = mid
    if lo < n and hist_i[i, lo, 0] == stamp_us:
        return lo
    return -1


@njit(cache=True, nogil=True)
def _make_room(ints, hist_i, hist_f, i, horizon_us):
    """Room for one more entry in agent i's history: if its row is full, drop the entries older
    than its last stamp - horizon; False if none is (the caller grows H and calls again)."""
    n = ints[i, HIST_LEN]
    if n < hist_i.shape[1]:
        return True
    oldest = ints[i, LAST_US] - horizon_us
    drop = 0
    while drop < n and hist_i[i, drop, 0] < oldest:
        drop += 1
    if drop == 0:
        return False
    for j in range(n - drop):
        hist_i[i, j, 0] = hist_i[i, j + drop, 0]
        hist_i[i, j, 1] = hist_i[i, j + drop, 1]
        for c in range(9):
            hist_f[i, j, c] = hist_f[i, j + drop, c]
    ints[i, HIST_LEN] = n - drop
    return True


@njit(cache=True, nogil=True)
def _put(T, out, out_cov):
    """An Increment (9,) as the pose (3,) and covariance (3, 3) of a keyframe's factor."""
    out[0], out[1], out[2] = T[0], T[1], T[2]
    fill_cov(T, out_cov)


@njit(cache=True, nogil=True)
def _apply(ints, hist_i, hist_f, i, stamp_us, d, q, dist_m, angle_rad, max_s, out, out_cov):
    """One packet of agent i (checked, with room): compose it onto the pending odometry, add
    its history entry, decide a keyframe.

    Returns True when the motion since the latest keyframe closes a new one at this stamp
    (moved more than d, turned more than theta, or waited `max_s`, NaN: never): then the closed
    odometry goes to `out` (3,) and `out_cov` (3, 3) and the new entry is the keyframe's
    (identity odometry).
    """
    n = ints[i, HIST_LEN]
    p = hist_f[i, n - 1]
    T = _compose((p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7], p[8]), d, q)
    ints[i, LAST_US] = stamp_us
    ints[i, HIST_LEN] = n + 1
    hist_i[i, n, 0] = stamp_us
    close = (
        math.hypot(T[0], T[1]) > dist_m
        or abs(T[2]) > angle_rad
        or (max_s == max_s and (stamp_us - ints[i, KF_US]) * 1e-6 >= max_s)
    )
    if close:
        k = ints[i, KF_INDEX] + 1
        ints[i, KF_INDEX] = k
        ints[i, KF_US] = stamp_us
        hist_i[i, n, 1] = k
        _put(T, out, out_cov)
        for c in range(9):
            hist_f[i, n, c] = 0.0
    else:
        hist_i[i, n, 1] = ints[i, KF_INDEX]
        for c in range(9):
            hist_f[i, n, c] = T[c]
    return close


@njit(cache=True, nogil=True)
def _close(ints, hist_i, hist_f, i, out, out_cov):
    """Close agent i's pending odometry into a keyframe at its last stamp (its odometry to
    `out` (3,) and `out_cov` (3, 3)); returns the new keyframe index."""
    k = ints[i, KF_INDEX] + 1
    ints[i, KF_INDEX] = k
    ints[i, KF_US] = ints[i, LAST_US]
    n = ints[i, HIST_LEN] - 1  # the latest entry is at the last stamp
    hist_i[i, n, 1] = k
    _put(hist_f[i, n], out, out_cov)
    for c in range(9):
        hist_f[i, n, c] = 0.0
    return k


@njit(
    "int64(int64[:, ::1], int64[:, :, ::1], float64[:, :, ::1], int64, int64, "
    "float64[::1], float64[:, ::1], float64, float64, float64, int64, float64[:, ::1], "
    "float64[:, :, ::1])",
    cache=True,
    nogil=True,
)
def odometry_packet(ints, hist_i, hist_f, i, stamp_us, d, q, dist_m, angle_rad, max_s, horizon_us,
                    closed, closed_cov):  # fmt: skip
    """`FleetGraph.add_odometry`'s kernel: 0 (no keyframe), -1 (a keyframe closed: its odometry
    is in `closed[0]`, `closed_cov[0]`), or a status code with nothing changed
    (STAMP_NOT_AFTER, HISTORY_FULL).
    A ValueError for a delta that is not (3,) or a covariance that is not (3, 3)."""
    if d.shape[0] != 3 or q.shape[0] != 3 or q.shape[1] != 3:
        raise ValueError("odometry needs a delta of 3 and a covariance of 3x3 values")
    if stamp_us <= ints[i, LAST_US]:
        return STAMP_NOT_AFTER
    if not _make_room(ints, hist_i, hist_f, i, horizon_us):
        return HISTORY_FULL
    if _apply(ints, hist_i, hist_f, i, stamp_us, d, q, dist_m, angle_rad, max_s, closed[0],
              closed_cov[0]):  # fmt: skip
        return -1
    return 0


@njit(
    "int64(int64[:, ::1], int64[:, :, ::1], float64[:, :, ::1], int64, float64[:, ::1], "
    "float64[:, :, ::1])",
    cache=True,
    nogil=True,
)
def close_keyframe(ints, hist_i, hist_f, i, closed, closed_cov):
    """A keyframe at agent i's last stamp (a range or relative pose needs a pose there): its
    odometry to `closed[0]`, `closed_cov[0]`; returns the new keyframe index."""
    return _close(ints, hist_i, hist_f, i, closed[0], closed_cov[0])


_I64, _F64 = nb_types.int64, nb_types.float64
_STEP_SIGNATURE = nb_types.UniTuple(_I64, 3)(
    _I64[:, ::1],  # ints
    _I64[:, :, ::1],  # hist_i
    _F64[:, :, ::1],  # hist_f
    _I64[:, ::1],  # last_range_us
    _I64,  # n_agents
    _I64,  # serial
    _I64,  # stamp_us
    nb_types.Array(_F64, 2, "C", readonly=True),  # odometry (StepPackets: read-only)
    nb_types.Array(_I64, 1, "C", readonly=True),  # agents
    _I64,  # k
    _F64,  # dist_m
    _F64,  # angle_rad
    _F64,  # max_s
    _I64,  # horizon_us
    _I64[:, ::1],  # min_range_us, per pair
    _I64[::1],  # events
    _F64[:, ::1],  # closed
    _F64[:, :, ::1],  # closed_cov
)


@njit(_STEP_SIGNATURE, cache=True, nogil=True)
def step(ints, hist_i, hist_f, last_range_us, n_agents, serial, stamp_us, odometry, agents, k,
         dist_m, angle_rad, max_s, horizon_us, min_range_us, events, closed,
         closed_cov):  # fmt: skip
    """`FleetGraph.add_step`'s kernel: one stamp's odometry of k agents, then its ranges.

    `odometry` (k, 12): each row's delta (3,) and covariance (3, 3) row by row; `agents`: the
    k rows' agents, then each range's two agents (k + 2 r). It does what `add_odometry` for
    each row and then `add_range` for each range do, in that order:
    - everything is checked first (each agent once, its stamp after its last one, room in its
      history; each range between two agents that reach the stamp: in the step, or their last
      packet at it);
    - the odometry is applied in row order, closing keyframes as `odometry_packet` does;
    - the ranges are thinned in order: one younger than its pair's `min_range_us` after its latest
      is thinned; one that is not becomes its pair's latest and needs a keyframe on both agents
      at the stamp: one is closed for each that has none yet (`FleetGraph._key_at`).

    Returns (status, index of the offending row or range, events): status 0 when done, and
    then `events[:n]` lists what the caller builds in GTSAM, in order: an agent index a >= 0
    for a keyframe closed (its odometry in `closed` and `closed_cov`, one row per keyframe, in
    order), -1 - r for range r kept (after its keyframes). Otherwise a status code, and
    nothing changed that anything reads (a full history row may have dropped entries older
    than the horizon, which `FleetGraph._attach` refuses anyway).
    """
    if odometry.shape[0] != k or odometry.shape[1] != 12 or (agents.shape[0] - k) % 2:
        raise ValueError("a step needs k odometry rows of 12 and k + 2 r agents")
    n_ranges = (agents.shape[0] - k) // 2
    for r in range(agents.shape[0]):
        if agents[r] < 0 or agents[r] >= n_agents:
            return UNKNOWN_AGENT, r, 0
    for r in range(k):
        i = agents[r]
        if ints[i, SEEN] == serial:
            return DUPLICATE_AGENT, r, 0
        ints[i, SEEN] = serial
        if stamp_us <= ints[i, LAST_US]:
            return STAMP_NOT_AFTER, r, 0
        if not _make_room(ints, hist_i, hist_f, i, horizon_us):
            return HISTORY_FULL, r, 0
    for r in range(n_ranges):
        a, b = agents[k + 2 * r], agents[k + 2 * r + 1]
        if a == b:
            return RANGE_SELF, r, 0
        if (ints[a, SEEN] != serial and ints[a, LAST_US] != stamp_us) or (
            ints[b, SEEN] != serial and ints[b, LAST_US] != stamp_us
        ):
            return RANGE_NOT_REACHED, r, 0
    n = m = 0  # events, keyframes
    for r in range(k):
        i = agents[r]
        row = odometry[r]
        if _apply(ints, hist_i, hist_f, i, stamp_us, row[:3], row[3:].reshape((3, 3)), dist_m,
                  angle_rad, max_s, closed[m], closed_cov[m]):  # fmt: skip
            events[n] = i
            n += 1
            m += 1
    for r in range(n_ranges):
        a, b = agents[k + 2 * r], agents[k + 2 * r + 1]
        last = last_range_us[a, b]
        if last != NO_STAMP and stamp_us - last < min_range_us[a, b]:
            continue
        last_range_us[a, b] = last_range_us[b, a] = stamp_us
        for j in (a, b):
            if ints[j, KF_US] != stamp_us:
                _close(ints, hist_i, hist_f, j, closed[m], closed_cov[m])
                events[n] = j
                n += 1
                m += 1
        events[n] = -1 - r
        n += 1
    return 0, 0, n


# `step` without numba's dispatch (it matches the argument types against the signature: about
# 0.2 us per array, 1.4 us of a 4.4 us call with 11 arrays, warm): the compiled function's own
# entry point, which unboxes the arguments as the signature says without checking their types.
# So only `FleetGraph.add_step` calls it, with its own state arrays and a StepPackets' arrays,
# which StepPackets made C-ordered, typed and read-only; `step` checks every index it reads.
step_unchecked = step.overloads[step.signatures[0]].entry_point  # type: ignore[attr-defined]


# compile (or load from numba's cache) at import, not on the first packet
def _warm_up() -> None:
    s = AgentState()
    i, j = s.add(0), s.add(0)
    odometry_packet(
        s.ints, s.hist_i, s.hist_f, i, 1, np.zeros(3), np.zeros((3, 3)), 1.0, 1.0, math.nan, 10,
        s.closed, s.closed_cov,
    )  # fmt: skip
    close_keyframe(s.ints, s.hist_i, s.hist_f, i, s.closed, s.closed_cov)
    s.serial += 1
    odometry, agents = np.zeros((2, 12)), np.array([i, j, i, j])
    odometry.flags.writeable = agents.flags.writeable = False
    step(
        s.ints, s.hist_i, s.hist_f, s.last_range_us, s.count, s.serial, 2, odometry, agents, 2,
        1.0, 1.0, math.nan, 10, s.range_interval_us, s.events, s.closed, s.closed_cov,
    )  # fmt: skip
    _find(s.hist_i, 1, i, 1)


_warm_up()
