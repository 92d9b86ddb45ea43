"""Which buffered item logs become rows of log.csv, so that a forged message costs no real row.

The simulator publishes an item log every ITEM_RULE_PERIOD of sim time and its totals never go
down, so one forged row written to the file would make every later real row look stale (stamped
before it) or like a regression (totals going down), and the logger would drop them all. A
message that repeats the last row's totals one tick later is written at once; one that changes
them or skips ticks is written only once a message stamped within one tick after it repeats or
raises its totals, and refused once messages further on have settled without one (or, when the
logger stops, if it does not follow the last row within one tick).
"""

from __future__ import annotations

from collections.abc import Sequence
from enum import Enum

from bus_schema.messages import ItemLog
from bus_schema.world import ITEM_RULE_PERIOD

GAP = ITEM_RULE_PERIOD + 1e-3  # [sim s] the next item log follows within this
HORIZON = 1.0  # [sim s] later messages looked at to confirm or refuse one


class Verdict(Enum):
    WRITE = "write"
    WAIT = "wait"  # nothing after it yet says whether it is real
    REFUSE = "refuse"


def totals(msg: ItemLog) -> tuple[int, ...]:
    return (msg.red_count, msg.green_count, msg.blue_count, msg.total_count,
            msg.red_value, msg.green_value, msg.blue_value, msg.total_value)  # fmt: skip


def _covers(later: tuple[int, ...], earlier: tuple[int, ...]) -> bool:
    return all(a >= b for a, b in zip(later, earlier, strict=True))


def screen(
    msg: ItemLog,
    last: tuple[float, tuple[int, ...]] | None,
    later: Sequence[tuple[ItemLog, bool]],
    final: bool = False,
) -> tuple[Verdict, str]:
    """Whether `msg` becomes the next row after `last` (stamp [s] and totals of the last row,
    None for an empty file). `later`: the buffered messages stamped after it (up to HORIZON),
    each with whether it has settled (waited out the reorder window); `final`: the logger stops,
    nothing more will come. The reason is empty unless the verdict is REFUSE."""
    if last is None:
        return Verdict.WRITE, ""
    last_stamp, last_totals = last
    mine = totals(msg)
    if mine == last_totals and msg.stamp <= last_stamp + GAP:
        return Verdict.WRITE, ""
    if any(msg.stamp < m.stamp <= msg.stamp + GAP and _covers(totals(m), mine) for m, _ in later):
        return Verdict.WRITE, ""
    beyond = [settled for m, settled in later if msg.stamp + GAP < m.stamp <= msg.stamp + HORIZON]
    if any(beyond) or (final and beyond):
        return Verdict.REFUSE, "no item log within one tick after it repeats its totals, though later ones came"
    if not final:
        return Verdict.WAIT, ""
    if msg.stamp <= last_stamp + GAP:
        return Verdict.WRITE, ""
    return Verdict.REFUSE, (
        f"{msg.stamp - last_stamp:.6g} s after the last row (sim {last_stamp:.3f} s) and nothing after it confirms it"
    )
