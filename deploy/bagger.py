"""`python -m deploy.bagger --out DIR`: writes every sample on `{namespace}/**` to DIR/bus.mcap
(see deploy.bag). `auro up --bag` runs it as a service, so it is subscribed before the
simulator starts and sees the first clock.

Samples are copied on zenoh's thread into a queue and written by the event loop; the file is
flushed (chunk finished) every FLUSH_PERIOD wall seconds, so a crash loses at most that much.
A restarted bagger first copies what the previous file holds (up to its last whole record)
into the new one, so a crash costs the gap while it was down, not the bag.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import logging
import sys
import time
from pathlib import Path

import zenoh
from mcap.exceptions import McapError

from bus_schema import keys
from bus_schema.bus import Bus
from bus_schema.runtime import run, setup_logging
from bus_schema.zconfig import add_zenoh_args, settings_or_refuse
from deploy import bag
from deploy.procfile import ProcSpec

PROCESS = "bagger"
FILE = "bus.mcap"
DRAIN_PERIOD = 0.05  # [s] wall between two writes of what arrived
log = logging.getLogger("auro.bagger")


def recover(path: Path, writer: bag.BagWriter) -> int:
    """Copy the samples of a previous (crashed) bag at `path` into `writer`; returns how many."""
    try:
        old = bag.read(path)
    except (OSError, McapError) as exc:
        log.warning("previous %s unreadable, not recovered: %s", path, exc)
        return 0
    for s in old.samples:
        writer.add(s.key, s.payload, s.wall_ns)
    writer.flush()
    return len(old.samples)


async def run_bagger(bus: Bus, out: Path, stop: asyncio.Event) -> None:
    path = out / FILE
    previous = out / (FILE + ".crashed")
    if path.exists():
        path.replace(previous)
    writer = bag.BagWriter(path, bus.namespace)
    if previous.exists():
        n = recover(previous, writer)
        previous.unlink()
        log.warning("restarted: copied %d samples of the previous bag into %s", n, path)
    pending: collections.deque[tuple[str, bytes, int]] = collections.deque()

    def on_sample(sample: zenoh.Sample) -> None:
        # zenoh's thread: copy and queue (deque.append is thread safe), nothing more.
        if sample.kind == zenoh.SampleKind.PUT:
            pending.append((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

    sub = bus.session.declare_subscriber(bus.key(keys.ALL), zenoh.handlers.Callback(on_sample, indirect=False))

    def drain() -> None:
        while pending:
            key, payload, wall = pending.popleft()
            writer.add(keys.relative(key, bus.namespace), payload, wall)
        writer.maybe_flush()

    log.info("bagger up: recording %s/** to %s", bus.namespace, path)
    try:
        while not stop.is_set():
            drain()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), DRAIN_PERIOD)
    finally:
        sub.undeclare()  # type: ignore[no-untyped-call]
        drain()
        writer.close()
        log.info("bagger stopped: %d samples in %s", writer.count, path)


def spec(out: Path) -> ProcSpec:
    """The runner's process for `auro up --bag`: a service, so it is up before the simulator."""
    return ProcSpec(PROCESS, (sys.executable, "-m", "deploy.bagger", "--out", str(out)))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m deploy.bagger", description=__doc__)
    parser.add_argument("--out", type=Path, required=True, help="folder to write bus.mcap into")
    add_zenoh_args(parser)
    args = parser.parse_args(argv)
    if not args.out.is_dir():
        parser.error(f"--out must be an existing folder, got {str(args.out)!r}")
    zsettings = settings_or_refuse(parser, args)
    setup_logging(PROCESS)
    out: Path = args.out
    return run(zsettings, PROCESS, lambda b, stop: run_bagger(b, out, stop))


if __name__ == "__main__":
    sys.exit(main())
