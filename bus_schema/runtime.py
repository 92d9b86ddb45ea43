"""The shared shape of every process: structured logging, signal handling and the session.

`run_service` opens one Bus, runs `main(bus, stop)` until it returns or SIGINT / SIGTERM sets
`stop`, then cancels it, closes the session and returns an exit code (0 on a clean stop, 1 when
the service failed unexpectedly).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
import sys
from collections.abc import Callable, Coroutine
from typing import Any

from bus_schema import keys
from bus_schema.bus import Bus
from bus_schema.zconfig import ZenohSettings


class _Formatter(logging.Formatter):
    def __init__(self, service: str, robot: str | None) -> None:
        super().__init__()
        self.bound = f"service={service}" + (f" robot={robot}" if robot else "")

    def format(self, record: logging.LogRecord) -> str:
        ts = self.formatTime(record, "%H:%M:%S") + f".{int(record.msecs):03d}"
        line = f"{ts} {record.levelname:<7} {self.bound} logger={record.name} | {record.getMessage()}"
        if record.exc_info:
            line += "\n" + self.formatException(record.exc_info)
        return line


def setup_logging(service: str, robot: str | None = None, level: str | None = None) -> logging.Logger:
    """Log to stderr with the service and robot bound on every line."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_Formatter(service, robot))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level or os.environ.get("AURO_LOG_LEVEL", "INFO"))
    return logging.getLogger(f"auro.{service}")


async def serve_forever(
    settings: ZenohSettings,
    process: str,
    main: Callable[[Bus, asyncio.Event], Coroutine[Any, Any, None]],
) -> int:
    """Run `main` on a fresh Bus until it ends or a signal asks to stop; returns the exit code."""
    log = logging.getLogger(f"auro.{process}")
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    async with contextlib.AsyncExitStack() as stack:
        # zenoh.open waits for the router without end (connect timeout -1). Should the router
        # never come (the runner and its router died), a stop signal must still end the
        # process: the opening thread cannot be cancelled and asyncio.run would wait for it at
        # exit, so leave at once instead.
        opening = asyncio.ensure_future(stack.enter_async_context(Bus.open(settings)))
        waiting = asyncio.ensure_future(stop.wait())
        await asyncio.wait({opening, waiting}, return_when=asyncio.FIRST_COMPLETED)
        waiting.cancel()
        if not opening.done():
            log.warning("%s stopped before it reached a router; exiting", process)
            logging.shutdown()
            os._exit(0)
        bus = opening.result()
        bus.declare_token(keys.alive(process))
        task: asyncio.Task[None] = asyncio.create_task(main(bus, stop), name=process)
        stopper = asyncio.create_task(stop.wait())
        await asyncio.wait({task, stopper}, return_when=asyncio.FIRST_COMPLETED)
        stopper.cancel()
        if not task.done():
            task.cancel()
        try:
            await task
        except asyncio.CancelledError:
            if not stop.is_set():
                raise
        except Exception:
            log.exception("%s failed", process)
            return 1
    log.info("%s stopped", process)
    return 0


def run(settings: ZenohSettings, process: str, main: Callable[[Bus, asyncio.Event], Coroutine[Any, Any, None]]) -> int:
    """Entry point helper for `main()` functions: runs the loop, returns the exit code."""
    with contextlib.suppress(KeyboardInterrupt):
        return asyncio.run(serve_forever(settings, process, main))
    return 130
