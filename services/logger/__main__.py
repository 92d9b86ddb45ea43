"""`python -m services.logger --out DIR`: the data logger, writing DIR/log.csv."""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys
from pathlib import Path

from bus_schema import keys
from bus_schema.bus import Bus, RateLimitedLog
from bus_schema.messages import ItemLog
from bus_schema.runtime import run, setup_logging
from bus_schema.zconfig import ZenohSettings, add_zenoh_args, settings_from_args
from services.logger.csvlog import CsvLog

PROCESS = "logger"
log = logging.getLogger("auro.logger")
HISTORY = 100_000  # cached item logs to ask the simulator for after a (re)start (10 Hz: ~2.8 h)


async def record(bus: Bus, out: Path, stop: asyncio.Event) -> None:
    """Append a row to out/log.csv for every item_log message until `stop` is set.

    The subscription asks for the simulator's cached item logs, so a logger restarted mid-mission
    (or cut off by a router restart) writes the rows it missed; rows already in the file are
    skipped, implausible messages are logged (rate-limited) and dropped.
    """
    sub = bus.reliable(keys.ITEM_LOG, ItemLog, maxsize=HISTORY, history=HISTORY)
    refused = RateLimitedLog(log)
    with CsvLog(out / "log.csv") as csv:
        log.info("logging %s to %s", keys.ITEM_LOG, csv.path)

        def write(msg: ItemLog) -> None:
            why = csv.skip_reason(msg)
            if why is None:
                csv.append(msg)
            elif why != "logged":
                refused.warning("implausible", "dropped item log at sim %.3f s: %s", msg.stamp, why)

        try:
            while not stop.is_set():
                try:
                    env = await sub.recv(timeout=1.0)
                except TimeoutError:
                    csv.sync()
                    continue
                write(env.msg)
        finally:
            # On stop (the runtime cancels this task) write what already arrived, then close.
            while (queued := sub.get_nowait()) is not None:
                write(queued.msg)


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
