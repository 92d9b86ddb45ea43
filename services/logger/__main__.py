"""`python -m services.logger --out DIR`: the data logger, writing DIR/log.csv."""

from __future__ import annotations

import argparse
import asyncio
import bisect
import itertools
import logging
import sys
import time
from pathlib import Path

from bus_schema import keys
from bus_schema.bus import Bus, QueryError, RateLimitedLog
from bus_schema.messages import ItemLog, ItemLogHistory, ItemLogHistoryRequest
from bus_schema.runtime import run, setup_logging
from bus_schema.world import ITEM_RULE_PERIOD
from bus_schema.zconfig import ZenohSettings, add_zenoh_args, settings_from_args
from services.logger.csvlog import DUPLICATE, CsvLog
from services.logger.screen import HORIZON, Verdict, screen

PROCESS = "logger"
log = logging.getLogger("auro.logger")
HISTORY = 100_000  # cached item logs to ask the simulator for after a (re)start (10 Hz: ~2.8 h)
REORDER = 0.5  # [s] wall a row waits for earlier rows that arrive late (history replay vs live)
REPLAY_WAIT = 15.0  # [s] wall a restarted logger holds rows that leave a gap, for the history replay
GAP = ITEM_RULE_PERIOD + 1e-3  # [sim s] rows further apart than one item-log tick leave a gap
Pending = tuple[float, int, float, ItemLog]  # (stamp [sim s], arrival, wall [s] it arrived, message)
ASK_PERIOD = 1.0  # [s] wall between asks for the simulator's item log history while a gap stays


async def record(bus: Bus, out: Path, stop: asyncio.Event) -> None:
    """Append a row to out/log.csv for every item_log message until `stop` is set.

    The subscription asks for the simulator's cached item logs, so a logger restarted mid-mission
    (or cut off by a router restart) writes the rows it missed; rows already in the file are
    skipped, implausible messages are logged (rate-limited) and dropped. The replay may arrive
    after newer live messages, so rows pass through a short reorder buffer (by sim time), and a
    restarted logger holds them until the replay shows up (bounded by REPLAY_WAIT). The cache's
    replay can lose the race with live samples and never come, so while a gap stays the logger
    also asks the simulator's `sim/item_log_history` queryable for what follows its last row.
    A message that changes the totals or skips ticks waits until later ones confirm it
    (`services.logger.screen`), so a forged one is refused without costing a real row.
    """
    sub = bus.reliable(keys.ITEM_LOG, ItemLog, maxsize=HISTORY, history=HISTORY)
    refused = RateLimitedLog(log)
    with CsvLog(out / "log.csv") as csv:
        log.info("logging %s to %s", keys.ITEM_LOG, csv.path)
        pending: list[Pending] = []  # sorted by (stamp, arrival)
        arrivals = itertools.count()
        recovered = csv.last_stamp  # sim time of the last row already in the file, if any
        hold_until = time.monotonic() + REPLAY_WAIT if recovered is not None else 0.0
        last_sync = time.monotonic()
        replayed = 0

        def refuse(msg: ItemLog, why: str) -> None:
            nonlocal replayed
            if why == DUPLICATE:
                log.debug("item log at sim %.6g s repeats the last row; not logged again", msg.stamp)
            elif why != "logged":
                refused.warning("implausible", "dropped item log at sim %.6g s: %s", msg.stamp, why)
            elif recovered is not None and msg.stamp <= recovered + 1e-3:
                replayed += 1
            else:  # older than a row written already: it came too late to keep the file in order
                refused.warning("late", "item log at sim %.6g s arrived after newer rows; not logged", msg.stamp)

        start_counter = csv.counter

        def holding(now: float) -> bool:
            # A restarted logger waits for the replay only while its first new row would leave a
            # gap after the rows already in the file.
            if now >= hold_until or recovered is None or csv.counter > start_counter or not pending:
                return False
            return pending[0][0] > recovered + GAP

        next_ask = 0.0
        asking: asyncio.Task[None] | None = None

        async def ask_history(after: float, until: float) -> None:
            """Fetch the simulator's item logs stamped in (after, until) [sim s], the gap before
            the first live row held, into the reorder buffer (later ones come live)."""
            try:
                while True:
                    reply = await bus.query(
                        keys.SIM_ITEM_LOG_HISTORY, ItemLogHistoryRequest(after=after), ItemLogHistory, timeout=2.0
                    )
                    for msg in reply.items:
                        if msg.stamp < until - 1e-6:
                            bisect.insort(pending, (msg.stamp, next(arrivals), time.monotonic(), msg))
                    if not reply.more or not reply.items or reply.items[-1].stamp >= until:
                        break
                    after = reply.items[-1].stamp
                log.info("item log history after sim %.3f s fetched from the simulator", after)
            except QueryError as exc:
                refused.warning("history", "item log history unavailable: %s", exc)

        def later_than(stamp: float, now: float) -> list[tuple[ItemLog, bool]]:
            """The buffered messages stamped after `stamp` (up to HORIZON), each with whether it
            has waited out the reorder window."""
            out: list[tuple[ItemLog, bool]] = []
            for i in range(bisect.bisect_right(pending, (stamp, float("inf"))), len(pending)):
                m_stamp, _, wall, msg = pending[i]
                if m_stamp > stamp + HORIZON:
                    break
                out.append((msg, now - wall >= REORDER))
            return out

        def flush(everything: bool = False) -> None:
            now = time.monotonic()
            while pending and (everything or (not holding(now) and now - pending[0][2] >= REORDER)):
                stamp, msg = pending[0][0], pending[0][3]
                why = csv.skip_reason(msg)
                if why is None:
                    last = None if csv.last_stamp is None or csv.last_values is None else (csv.last_stamp, csv.last_values)
                    verdict, why = screen(msg, last, later_than(stamp, now), final=everything)
                    if verdict is Verdict.WAIT:
                        return
                    if verdict is Verdict.WRITE:
                        csv.append(msg)
                        del pending[0]
                        continue
                del pending[0]
                refuse(msg, why)

        try:
            while not stop.is_set():
                try:
                    env = await sub.recv(timeout=REORDER / 2)
                    bisect.insort(pending, (env.msg.stamp, next(arrivals), time.monotonic(), env.msg))
                except TimeoutError:
                    pass
                now = time.monotonic()
                if recovered is not None and holding(now) and now >= next_ask and (asking is None or asking.done()):
                    next_ask = now + ASK_PERIOD
                    asking = asyncio.create_task(ask_history(recovered, pending[0][0]))
                flush()
                if time.monotonic() - last_sync >= 1.0:
                    csv.sync()
                    last_sync = time.monotonic()
        finally:
            if asking is not None:
                asking.cancel()
            # On stop (the runtime cancels this task) write what already arrived, then close.
            while (queued := sub.get_nowait()) is not None:
                bisect.insort(pending, (queued.msg.stamp, next(arrivals), 0.0, queued.msg))
            flush(everything=True)
            if replayed:
                log.info("skipped %d replayed item log(s) already in the file", replayed)


def parse_args(argv: list[str] | None) -> tuple[Path, ZenohSettings]:
    parser = argparse.ArgumentParser(prog="python -m services.logger", description=__doc__)
    parser.add_argument("--out", type=Path, required=True, help="output directory for log.csv")
    add_zenoh_args(parser)
    args = parser.parse_args(argv)
    if args.out.exists() and not args.out.is_dir():
        parser.error(f"--out {args.out} exists and is not a directory")
    try:
        settings = settings_from_args(args)
    except ValueError as exc:
        parser.error(str(exc))
    return args.out, settings


def main(argv: list[str] | None = None) -> int:
    out, settings = parse_args(argv)
    setup_logging(PROCESS)

    return run(settings, PROCESS, lambda bus, stop: record(bus, out, stop))


if __name__ == "__main__":
    sys.exit(main())
