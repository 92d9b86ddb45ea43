"""The logger's ordering of item logs as a pure class: a reorder buffer by sim time, the hold of a
restarted logger until the rows it missed arrive, the gap that asks for the simulator's history,
and the screen that confirms each row before it is written. No bus, no clock: the service passes
wall time [s] in and performs the history query it is told to.

The replay of the simulator's cache may arrive after newer live messages, so rows wait REORDER [s]
of wall time for earlier ones. A restarted logger (one whose file already has rows) holds rows that
would leave a gap after its last row until the replay fills it, at most REPLAY_WAIT [s]; while it
holds, `history_gap` names the stretch to fetch from `sim/item_log_history`, at most once per
ASK_PERIOD [s]. A message that changes the totals or skips ticks waits until later ones confirm it
(`services.logger.screen`), so a forged one is refused without costing a real row.
"""

from __future__ import annotations

import bisect
import itertools
from collections.abc import Iterable
from dataclasses import dataclass
from enum import Enum
from typing import Protocol

from bus_schema.messages import ItemLog
from services.logger.csvlog import DUPLICATE
from services.logger.screen import GAP, HORIZON, Verdict, screen

REORDER = 0.5  # [s] wall a row waits for earlier rows that arrive late (history replay vs live)
REPLAY_WAIT = 15.0  # [s] wall a restarted logger holds rows that leave a gap, for the history replay
ASK_PERIOD = 1.0  # [s] wall between asks for the simulator's item log history while a gap stays
_REPLAYED_EPS = 1e-3  # [sim s] a refused row this close to the file's last one was replayed
_UNTIL_EPS = 1e-6  # [sim s] history rows this close to the first held row are that row

Pending = tuple[float, int, float, ItemLog]  # (stamp [sim s], arrival, wall [s] it arrived, message)


class Sink(Protocol):
    """Where rows go (`services.logger.csvlog.CsvLog`): its last row, and the check for repeats."""

    @property
    def counter(self) -> int: ...  # counter of the last row written

    @property
    def last_stamp(self) -> float | None: ...  # sim time [s] of the last row

    @property
    def last_values(self) -> tuple[int, ...] | None: ...  # totals of the last row

    def skip_reason(self, msg: ItemLog) -> str | None: ...

    def append(self, msg: ItemLog) -> object: ...  # writes the row


class Refusal(Enum):
    """Why a message did not become a row."""

    DUPLICATE = "duplicate"  # repeats the last row (the cache's replay of it); not logged again
    REPLAYED = "replayed"  # a replayed row the file already holds (a restarted logger)
    LATE = "late"  # older than a row written already: came too late to keep the file in order
    IMPLAUSIBLE = "implausible"  # refused by the file's check or by the screen


@dataclass(frozen=True)
class Refused:
    msg: ItemLog
    refusal: Refusal
    why: str  # the check's reason


class Sequencer:
    """Buffers item logs and writes them to `sink` in sim-time order, once each is confirmed."""

    def __init__(self, sink: Sink, now: float) -> None:
        """`now`: wall time [s] the logger starts (a restarted logger holds rows from then on)."""
        self.sink = sink
        self.pending: list[Pending] = []  # sorted by (stamp, arrival)
        self._arrivals = itertools.count()
        self.recovered = sink.last_stamp  # sim time of the last row already in the file, if any
        self.hold_until = now + REPLAY_WAIT if self.recovered is not None else 0.0
        self._start_counter = sink.counter
        self._next_ask = 0.0
        self.replayed = 0  # replayed rows skipped because the file holds them

    def add(self, msg: ItemLog, now: float) -> None:
        """Buffer `msg`, arrived at wall time `now` [s] (0.0 for a message that needs no wait)."""
        bisect.insort(self.pending, (msg.stamp, next(self._arrivals), now, msg))

    def add_history(self, items: Iterable[ItemLog], until: float, now: float) -> None:
        """Buffer the history rows stamped before `until` [sim s] (later ones come live)."""
        for msg in items:
            if msg.stamp < until - _UNTIL_EPS:
                self.add(msg, now)

    def holding(self, now: float) -> bool:
        """Whether a restarted logger still waits for the replay: only while its first new row
        would leave a gap after the rows already in the file."""
        if now >= self.hold_until or self.recovered is None or self.sink.counter > self._start_counter or not self.pending:
            return False
        return self.pending[0][0] > self.recovered + GAP  # rows further apart than one tick leave a gap

    def history_gap(self, now: float) -> tuple[float, float] | None:
        """The stretch (after, until) [sim s] to fetch from the simulator's history now, or None:
        while the logger holds, at most once per ASK_PERIOD. Call it only when no fetch is running."""
        if self.recovered is None or not self.holding(now) or now < self._next_ask:
            return None
        self._next_ask = now + ASK_PERIOD
        return self.recovered, self.pending[0][0]

    def _later_than(self, stamp: float, now: float) -> list[tuple[ItemLog, bool]]:
        """The buffered messages stamped after `stamp` (up to HORIZON), each with whether it has
        waited out the reorder window."""
        out: list[tuple[ItemLog, bool]] = []
        for i in range(bisect.bisect_right(self.pending, (stamp, float("inf"))), len(self.pending)):
            m_stamp, _, wall, msg = self.pending[i]
            if m_stamp > stamp + HORIZON:
                break
            out.append((msg, now - wall >= REORDER))
        return out

    def flush(self, now: float, everything: bool = False) -> list[Refused]:
        """Write every buffered message that is due at wall time `now` [s] (all of them when
        `everything`: the logger stops), in sim-time order; the ones refused, with why."""
        refused: list[Refused] = []
        sink = self.sink
        while self.pending and (everything or (not self.holding(now) and now - self.pending[0][2] >= REORDER)):
            stamp, msg = self.pending[0][0], self.pending[0][3]
            why = sink.skip_reason(msg)
            if why is None:
                last = None if sink.last_stamp is None or sink.last_values is None else (sink.last_stamp, sink.last_values)
                verdict, why = screen(msg, last, self._later_than(stamp, now), final=everything)
                if verdict is Verdict.WAIT:
                    break
                if verdict is Verdict.WRITE:
                    sink.append(msg)
                    del self.pending[0]
                    continue
            del self.pending[0]
            refused.append(Refused(msg, self._classify(msg, why), why))
        return refused

    def _classify(self, msg: ItemLog, why: str) -> Refusal:
        if why == DUPLICATE:
            return Refusal.DUPLICATE
        if why != "logged":
            return Refusal.IMPLAUSIBLE
        if self.recovered is not None and msg.stamp <= self.recovered + _REPLAYED_EPS:
            self.replayed += 1
            return Refusal.REPLAYED
        return Refusal.LATE
