"""Query round trips during a mission, as a user of a service sees them.

A thread of its own sends one ItemAssessmentRequest (a cheap, pure queryable: two items, the
report's choice rule) every `period` wall seconds on its own zenoh session and times it from
the `get` to the decoded reply: client -> router -> the service's zenoh thread, event loop and
handler -> router -> client. A thread, not the profiler's event loop, so that the figure holds
no wake-up of ours. `percentiles` turns the samples into p50 / p90 / p99 / max.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Sequence
from typing import Any

import zenoh

from bus_schema import keys
from bus_schema.codec import DecodeError, decode, encode
from bus_schema.messages import ITEM_VALUES, Colour, Item, ItemAssessmentReply, ItemAssessmentRequest

QUERY_PERIOD = 0.05  # [wall s] between two round trips
QUERY_TIMEOUT = 2.0  # [wall s] a round trip that takes longer counts as lost
REQUEST = ItemAssessmentRequest(
    items=[
        Item(colour=Colour.RED, x=20, y=-60, diameter=40, value=ITEM_VALUES[Colour.RED]),
        Item(colour=Colour.BLUE, x=-100, y=-40, diameter=25, value=ITEM_VALUES[Colour.BLUE]),
    ]
)


def percentiles(samples: Sequence[float]) -> dict[str, float | int | None]:
    """n, p50, p90, p99 and max of round trips [s] (nearest rank; None without samples)."""
    ordered = sorted(samples)
    n = len(ordered)

    def rank(p: float) -> float | None:
        return ordered[min(n - 1, max(0, math.ceil(p * n) - 1))] if n else None

    return {"n": n, "p50": rank(0.50), "p90": rank(0.90), "p99": rank(0.99), "max": ordered[-1] if n else None}


class QueryProbe:
    """Times item-assessment round trips on `session` until `stop()`: `rtts` [s] of the answered
    ones, and `lost_sent` (time.monotonic() when sent) of those that got no valid reply."""

    def __init__(self, session: zenoh.Session, namespace: str, period: float = QUERY_PERIOD) -> None:
        self._session = session
        self._key = keys.absolute(keys.SVC_ITEM_ASSESSMENT, namespace)
        self._payload = encode(REQUEST)
        self._period = period
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="query-probe", daemon=True)
        self.rtts: list[float] = []
        self.lost_sent: list[float] = []
        self.active = threading.Event()  # set by the caller while the mission ticks

    def start(self) -> None:
        self._thread.start()

    def lost_before(self, wall: float) -> int:
        """Queries lost that were sent before `wall` (time.monotonic()): at the end of a mission,
        those sent after its last clock advance went to services that were shutting down."""
        return sum(1 for sent in self.lost_sent if sent < wall)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(QUERY_TIMEOUT + 1.0)

    def _once(self) -> float | None:
        start = time.perf_counter()
        replies: Any = self._session.get(self._key, payload=self._payload, timeout=QUERY_TIMEOUT)
        for reply in replies:
            if reply.ok is None:
                return None
            try:
                decode(ItemAssessmentReply, reply.ok.payload.to_bytes())
            except DecodeError:
                return None
            return time.perf_counter() - start
        return None

    def _run(self) -> None:
        while not self._stop.wait(self._period):
            if not self.active.is_set():
                continue
            sent = time.monotonic()
            try:
                rtt = self._once()
            except zenoh.ZError:
                rtt = None
            if rtt is None:
                self.lost_sent.append(sent)
            else:
                self.rtts.append(rtt)
