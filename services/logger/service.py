"""The data logger: a row of DIR/log.csv for every item_log message.

The subscription asks for the simulator's cached item logs, so a logger restarted mid-mission (or
cut off by a router restart) writes the rows it missed; rows already in the file are skipped,
implausible messages are logged (rate-limited) and dropped. The ordering, the hold of a restarted
logger and the screening are `services.logger.sequencer.Sequencer`; this module feeds it from the
bus and runs the history queries it asks for (the cache's replay can lose the race with live
samples and never come, so while a gap stays the logger asks `sim/item_log_history` for it).
"""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass
from pathlib import Path

from bus_schema import keys
from bus_schema.bus import Bus, QueryError, RateLimitedLog
from bus_schema.messages import ItemLog, ItemLogHistory, ItemLogHistoryRequest
from services.logger.csvlog import CsvLog
from services.logger.sequencer import REORDER, Refusal, Refused, Sequencer

PROCESS = "logger"
log = logging.getLogger("auro.logger")
HISTORY = 100_000  # cached item logs to ask the simulator for after a (re)start (10 Hz: ~2.8 h)
SYNC_PERIOD = 1.0  # [s] wall between fsyncs of the file


@dataclass(frozen=True)
class LoggerSettings:
    """out: the output directory; the logger writes out/log.csv."""

    out: Path


async def run(bus: Bus, settings: LoggerSettings, stop: asyncio.Event) -> None:
    """Append a row to out/log.csv for every item_log message until `stop` is set."""
    sub = bus.reliable(keys.ITEM_LOG, ItemLog, maxsize=HISTORY, history=HISTORY)
    refused_log = RateLimitedLog(log)

    def report(refused: list[Refused]) -> None:
        for r in refused:
            if r.refusal is Refusal.DUPLICATE:
                log.debug("item log at sim %.6g s repeats the last row; not logged again", r.msg.stamp)
            elif r.refusal is Refusal.IMPLAUSIBLE:
                refused_log.warning("implausible", "dropped item log at sim %.6g s: %s", r.msg.stamp, r.why)
            elif r.refusal is Refusal.LATE:
                refused_log.warning("late", "item log at sim %.6g s arrived after newer rows; not logged", r.msg.stamp)

    with CsvLog(settings.out / "log.csv") as csv:
        log.info("logging %s to %s", keys.ITEM_LOG, csv.path)
        seq = Sequencer(csv, time.monotonic())
        last_sync = time.monotonic()
        asking: asyncio.Task[None] | None = None

        async def ask_history(after: float, until: float) -> None:
            """Fetch the simulator's item logs stamped in (after, until) [sim s], the gap before
            the first live row held, into the sequencer (later ones come live)."""
            try:
                while True:
                    reply = await bus.query(
                        keys.SIM_ITEM_LOG_HISTORY, ItemLogHistoryRequest(after=after), ItemLogHistory, timeout=2.0
                    )
                    seq.add_history(reply.items, until, time.monotonic())
                    if not reply.more or not reply.items or reply.items[-1].stamp >= until:
                        break
                    after = reply.items[-1].stamp
                log.info("item log history after sim %.3f s fetched from the simulator", after)
            except QueryError as exc:
                refused_log.warning("history", "item log history unavailable: %s", exc)

        try:
            while not stop.is_set():
                try:
                    env = await sub.recv(timeout=REORDER / 2)
                    seq.add(env.msg, time.monotonic())
                except TimeoutError:
                    pass
                now = time.monotonic()
                if (asking is None or asking.done()) and (gap := seq.history_gap(now)) is not None:
                    asking = asyncio.create_task(ask_history(*gap))
                report(seq.flush(time.monotonic()))
                if time.monotonic() - last_sync >= SYNC_PERIOD:
                    csv.sync()
                    last_sync = time.monotonic()
        finally:
            if asking is not None:
                asking.cancel()
            # On stop (the runtime cancels this task) write what already arrived, then close.
            while (queued := sub.get_nowait()) is not None:
                seq.add(queued.msg, 0.0)
            report(seq.flush(time.monotonic(), everything=True))
            if seq.replayed:
                log.info("skipped %d replayed item log(s) already in the file", seq.replayed)
