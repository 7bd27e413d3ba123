"""Pair messages of several topics by their header stamps (message_filters is not in the
wheels; this is the small part of it the node and the bag replay need).

``StampMatcher(keys, slop_ns)``: ``push(key, stamp_ns, msg)`` queues a message and returns the
sets that became complete, each a ``{key: msg}`` dict. With ``slop_ns == 0`` stamps must be
equal (exact time policy); otherwise the newest message is the pivot and every other key's
queued message nearest to it must lie within ``slop_ns`` of it (approximate policy). A match
consumes the matched messages and drops everything older in each queue, so sets come out in
stamp order; each queue keeps at most ``queue_size`` messages (the oldest go first).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import Any

__all__ = ["StampMatcher"]


class StampMatcher:
    """Exact (``slop_ns == 0``) or approximate stamp matching across ``keys`` (module notes)."""

    def __init__(self, keys: Sequence[str], slop_ns: int = 0, queue_size: int = 10) -> None:
        if not keys:
            raise ValueError("StampMatcher needs at least one key")
        if len(set(keys)) != len(keys):
            raise ValueError(f"StampMatcher keys must be distinct, got {list(keys)}")
        if slop_ns < 0:
            raise ValueError(f"slop must be >= 0 ns, got {slop_ns}")
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        self.keys = tuple(keys)
        self.slop_ns = int(slop_ns)
        self.queues: dict[str, deque[tuple[int, Any]]] = {
            k: deque(maxlen=queue_size) for k in self.keys
        }
        self.matched = 0

    def pending(self) -> dict[str, int]:
        """Queued messages per key (for diagnostics)."""
        return {k: len(q) for k, q in self.queues.items()}

    def push(self, key: str, stamp_ns: int, msg: Any) -> list[dict[str, Any]]:
        """Queue ``msg`` under ``key``; return the sets it completed (0 or 1 here)."""
        if key not in self.queues:
            raise KeyError(f"unknown key {key!r} (keys: {', '.join(self.keys)})")
        stamp_ns = int(stamp_ns)
        self.queues[key].append((stamp_ns, msg))
        if len(self.keys) == 1:
            self.queues[key].clear()
            self.matched += 1
            return [{key: msg}]
        chosen: dict[str, tuple[int, Any]] = {key: (stamp_ns, msg)}
        for other in self.keys:
            if other == key:
                continue
            best = min(self.queues[other], key=lambda e: abs(e[0] - stamp_ns), default=None)
            if best is None or abs(best[0] - stamp_ns) > self.slop_ns:
                return []
            chosen[other] = best
        for k, (stamp, _) in chosen.items():
            q = self.queues[k]
            kept = [e for e in q if e[0] > stamp]  # arrival order need not be stamp order
            q.clear()
            q.extend(kept)
        self.matched += 1
        return [{k: m for k, (_, m) in chosen.items()}]
