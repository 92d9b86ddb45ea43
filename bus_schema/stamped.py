"""Input histories by stamp, for paced loops that read what was true at their tick.

A loop woken at sim time t (possibly late, running several ticks in a row) reads, for each
input, the newest message stamped at or before t, whatever arrived since. Another control loop's
outputs (`keys.tick_output`: nav status and plans, fleet states, the world model's map) are read
*strictly* before t: loops woken at the same stamp run concurrently, so whether the other's output
of t arrived first is a race, and reading only the tick before keeps the lock step exact.
"""

from __future__ import annotations

from collections import deque
from typing import Generic, TypeVar

from pydantic import BaseModel

from bus_schema.bus import Latest

M = TypeVar("M", bound=BaseModel)

HISTORY = 64  # messages kept per key for ticks that run after newer ones arrived
STRICT = 1e-6  # [s] a strict history's tick at t reads samples stamped before t - STRICT


class StampedHistory(Generic[M]):
    """The recent messages of one (possibly wildcard) subscription, per key, by stamp: a tick
    at sim time t reads the newest message stamped at or before t, whatever arrived since; with
    `strict` (another control loop's outputs, `keys.tick_output`), stamped before t."""

    def __init__(self, sub: Latest[M], strict: bool = False) -> None:
        # Per key: (stamp, message), oldest first; the stamp read once, not at every lookup.
        self._by_key: dict[str, deque[tuple[float, M]]] = {}
        self._slack = -STRICT if strict else 1e-9
        for key, env in sub.by_key().items():
            self._on(key, env.msg)
        sub.on_update.append(lambda env: self._on(env.key, env.msg))

    def _on(self, key: str, msg: M) -> None:
        queue = self._by_key.get(key)
        if queue is None:
            queue = self._by_key[key] = deque(maxlen=HISTORY)
        stamp = _stamp_of(msg)
        if queue and stamp < queue[-1][0]:
            return  # an older sample after a newer one (a restarted publisher's late sample)
        queue.append((stamp, msg))

    def at(self, t: float, key: str | None = None) -> M | None:
        """The newest message stamped at or before `t` [s] (on `key`, or on any key)."""
        t += self._slack
        if key is not None:
            queue = self._by_key.get(key)
            found = _newest_until(queue, t) if queue else None
            return None if found is None else found[1]
        best: tuple[float, M] | None = None
        for queue in self._by_key.values():
            found = _newest_until(queue, t)
            if found is not None and (best is None or found[0] >= best[0]):
                best = found
        return None if best is None else best[1]

    def by_key_at(self, t: float) -> dict[str, M]:
        t += self._slack
        out: dict[str, M] = {}
        for key, queue in self._by_key.items():
            found = _newest_until(queue, t)
            if found is not None:
                out[key] = found[1]
        return out


def _stamp_of(msg: BaseModel) -> float:
    stamp = getattr(msg, "stamp", None)
    return float(stamp) if isinstance(stamp, (int, float)) else -1.0


def _newest_until(queue: deque[tuple[float, M]], t: float) -> tuple[float, M] | None:
    for entry in reversed(queue):
        if entry[0] <= t:
            return entry
    return None
