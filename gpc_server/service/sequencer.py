"""Per-agent sequence numbers: idempotent repeats, a small out-of-order window, in-order output.

For each agent, `next_seq` is the next sequence number to apply (0 first, as in the run log).
A packet with
- a seq already accepted is a duplicate: acknowledged, never applied twice;
- seq == next_seq is released at once, with every buffered packet that now follows in order;
- next_seq < seq: buffered until the gap fills, or until the newest buffered packet is
  `window` ahead of next_seq: then the gap is given up and the buffer released in order;
- seq < next_seq that was never accepted (a given-up gap): too old, refused.

The output order is a pure function of the arrival order, so replaying the store's events
through a fresh sequencer releases the same packets in the same order.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Generic, Literal, TypeVar

T = TypeVar("T")
Verdict = Literal["new", "duplicate", "too_old"]


@dataclass
class _AgentSeq(Generic[T]):
    next_seq: int = 0
    pending: dict[int, T | None] = field(default_factory=dict)
    skipped: set[int] = field(default_factory=set)

    def verdict(self, seq: int) -> Verdict:
        if seq in self.pending or (seq < self.next_seq and seq not in self.skipped):
            return "duplicate"
        return "too_old" if seq < self.next_seq else "new"

    def offer(self, seq: int, item: T | None, window: int) -> list[T | None]:
        self.pending[seq] = item
        out: list[T | None] = []
        while self.pending:
            if self.next_seq in self.pending:
                out.append(self.pending.pop(self.next_seq))
                self.next_seq += 1
            elif max(self.pending) - self.next_seq >= window:
                first = min(self.pending)
                self.skipped.update(range(self.next_seq, first))
                self.next_seq = first
            else:
                break
        return out

    def copy(self) -> _AgentSeq[T]:
        return _AgentSeq(self.next_seq, dict(self.pending), set(self.skipped))


class Sequencer(Generic[T]):
    """Orders the packets of every agent; not thread-safe (the fleet's accept lock guards it)."""

    def __init__(self, window: int) -> None:
        self.window = window
        self._agents: dict[str, _AgentSeq[T]] = {}

    def plan(self, keys: list[tuple[str, int]]) -> list[Verdict]:
        """The verdict of each (agent_id, seq) of a batch, as if offered in order; no change."""
        trial: dict[str, _AgentSeq[T]] = {}
        verdicts: list[Verdict] = []
        for agent_id, seq in keys:
            if agent_id not in trial:
                trial[agent_id] = self._agents.get(agent_id, _AgentSeq()).copy()
            v = trial[agent_id].verdict(seq)
            if v == "new":
                trial[agent_id].offer(seq, None, self.window)
            verdicts.append(v)
        return verdicts

    def offer(self, agent_id: str, seq: int, item: T) -> list[T]:
        """Accept a new (agent_id, seq); return the items released, in apply order."""
        state = self._agents.setdefault(agent_id, _AgentSeq())
        return [i for i in state.offer(seq, item, self.window) if i is not None]

    def next_seq(self, agent_id: str) -> int:
        state = self._agents.get(agent_id)
        return 0 if state is None else state.next_seq

    def buffered(self) -> int:
        return sum(len(s.pending) for s in self._agents.values())
