"""The shared shape of every process: structured logging, signal handling and the session.

`run_service` opens one Bus, runs `main(bus, stop)` until it returns or SIGINT / SIGTERM sets
`stop`, then cancels it, closes the session and returns an exit code (0 on a clean stop, 1 when
the service failed unexpectedly, 2 when the router refuses the session: wrong credentials).

A stop is bounded: a process that has not exited STOP_DEADLINE after the signal (a shutdown
stuck in a blocking call, a thread that never ends) leaves at once with EXIT_OVERDUE. Under the
runner this never matters (it sends SIGKILL after its grace period); it is what ends a process
whose runner died (its parent-death SIGTERM) without anyone left to kill it.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import re
import signal
import socket
import sys
import threading
from collections.abc import Callable, Coroutine, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import uvloop
import zenoh

from bus_schema import keys
from bus_schema.bus import Bus
from bus_schema.zconfig import ZenohSettings, build_config

EXIT_REFUSED = 2  # the router listens but refuses the session: a wrong password or certificate
REFUSAL_GRACE = 1.0  # [s] wall a session may take to open before the probes ask why it does not
PROBE_PERIOD = 0.5  # [s] wall between two probes
REFUSALS = 3  # refused probes in a row, with a router listening, that mean the credentials are wrong
STOP_DEADLINE = 10.0  # [s] wall from a stop signal to the process's exit, at most (see the docstring)
EXIT_OVERDUE = 3  # the process did not stop within STOP_DEADLINE of its stop signal
_STREAM_ENDPOINT = re.compile(r"^(?:tcp|tls|ws)/\[?([^\]]+?)\]?:(\d+)(?:[?#].*)?$")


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


def probe_session(settings: ZenohSettings) -> str | None:
    """Try once to open the session `settings` describe, without zenoh's retries: None when it
    opens (it is closed at once), else zenoh's error."""
    config = build_config(settings)
    config.insert_json5("connect/timeout_ms", "0")
    config.insert_json5("connect/exit_on_failure", "true")
    try:
        session = zenoh.open(config)
    except zenoh.ZError as exc:
        return str(exc).split(" at /", 1)[0].strip()  # without the Rust source location
    session.close()  # type: ignore[no-untyped-call]
    return None


def listening_endpoints(settings: ZenohSettings) -> list[str]:
    """The stream endpoints (tcp, tls, ws) of `settings` where something accepts a TCP connection."""
    endpoints: list[str] = json.loads(build_config(settings).get_json("connect/endpoints") or "[]")
    found = []
    for endpoint in endpoints:
        match = _STREAM_ENDPOINT.match(endpoint)
        if match is None:
            continue
        with socket.socket(socket.AF_INET6 if ":" in match[1] else socket.AF_INET, socket.SOCK_STREAM) as s:
            s.settimeout(1.0)
            if s.connect_ex((match[1], int(match[2]))) == 0:
                found.append(endpoint)
    return found


async def refusal(settings: ZenohSettings, log: logging.Logger) -> str:
    """Returns, with the reason, once a router that listens has refused the session REFUSALS
    times in a row; never returns while the session could open or no router listens.

    zenoh.open (client mode, connect timeout -1) retries a refused login without end and says
    nothing: a wrong password and a router not up yet look the same from here. Probes tell them
    apart: zenoh's one-shot open fails on both, and a router that accepts TCP on the endpoint but
    not the session refuses the credentials (password, certificate or protocol).
    """
    await asyncio.sleep(REFUSAL_GRACE)
    refused, told_waiting = 0, False
    while True:
        try:
            error = await asyncio.to_thread(probe_session, settings)
            listening = [] if error is None else await asyncio.to_thread(listening_endpoints, settings)
        except Exception:  # a probe must never take the service down
            log.debug("session probe failed", exc_info=True)
            error, listening = None, []
        if error is not None and listening:
            refused += 1
            if refused >= REFUSALS:
                where = settings.config_file or "the zenoh config"
                return (
                    f"the router at {', '.join(listening)} refuses the session ({refused} tries): check the user and "
                    f"password (transport/auth/usrpwd) and the certificates (transport/link/tls) in {where}; "
                    f"zenoh says: {error}"
                )
        else:
            refused = 0
            if error is not None and not told_waiting:
                told_waiting = True
                log.warning("no router listens at %s yet; waiting for one", ", ".join(settings.connect) or "the endpoints")
        await asyncio.sleep(PROBE_PERIOD)


@dataclass(frozen=True)
class Part:
    """One service as its `main()` hands it to `run`: its session settings, its process name
    (its liveliness token `alive/{process}`) and its coroutine."""

    settings: ZenohSettings
    process: str
    main: Callable[[Bus, asyncio.Event], Coroutine[Any, Any, None]]


_collected: list[Part] | None = None


@contextlib.contextmanager
def collecting() -> Iterator[list[Part]]:
    """Within this block `run` does not run a service but appends its Part to the list yielded:
    how `deploy.compose` gathers several services' `main(argv)` into one process."""
    global _collected
    parts: list[Part] = []
    _collected = parts
    try:
        yield parts
    finally:
        _collected = None


async def serve_forever(
    settings: ZenohSettings,
    process: str,
    main: Callable[[Bus, asyncio.Event], Coroutine[Any, Any, None]],
) -> int:
    """Run `main` on a fresh Bus until it ends or a signal asks to stop; returns the exit code."""
    return await serve_composed(process, [Part(settings, process, main)])


def _stop_within(stop: asyncio.Event, process: str, deadline: float) -> None:
    """Set `stop` and, on the first signal, arm the exit deadline: a daemon timer thread, so that
    it fires whatever the loop and the other threads are doing."""
    if stop.is_set():
        return
    stop.set()
    timer = threading.Timer(deadline, _overdue, (process, deadline))
    timer.daemon = True
    timer.name = "stop-deadline"
    timer.start()


def _overdue(process: str, deadline: float) -> None:
    """The process did not exit within `deadline` [s] of its stop signal: leave now."""
    with contextlib.suppress(Exception):
        sys.stderr.write(f"{process} did not stop within {deadline:g} s of its stop signal; exiting ({EXIT_OVERDUE})\n")
        sys.stderr.flush()
    os._exit(EXIT_OVERDUE)


async def serve_composed(process: str, parts: Sequence[Part]) -> int:
    """Run every part in this one process, on one zenoh session (the first part's settings),
    each with its own Bus over it and its own liveliness token, until all end or a signal asks
    to stop. A part that fails ends them all (exit 1): the runner restarts the process as one.
    With more than one part the process also holds the token `alive/{process}`, declared once
    every part has started."""
    log = logging.getLogger(f"auro.{process}")
    settings = parts[0].settings
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, _stop_within, stop, process, STOP_DEADLINE)
    async with contextlib.AsyncExitStack() as stack:
        # zenoh.open waits for the router without end (connect timeout -1). Should the router
        # never come (the runner and its router died), a stop signal must still end the
        # process: the opening thread cannot be cancelled and asyncio.run would wait for it at
        # exit, so leave at once instead.
        # A router that refuses the session (a wrong password or certificate) ends it instead.
        opening = asyncio.ensure_future(stack.enter_async_context(Bus.open(settings)))
        waiting = asyncio.ensure_future(stop.wait())
        refused = asyncio.ensure_future(refusal(settings, log)) if settings.mode == "client" else None
        await asyncio.wait({opening, waiting} | ({refused} if refused else set()), return_when=asyncio.FIRST_COMPLETED)
        waiting.cancel()
        if refused is not None:
            refused.cancel()
        if not opening.done() and refused is not None and refused.done() and not refused.cancelled():
            log.error("%s cannot open a session: %s", process, refused.result())
            logging.shutdown()
            os._exit(EXIT_REFUSED)
        if not opening.done():
            log.warning("%s stopped before it reached a router; exiting", process)
            logging.shutdown()
            os._exit(0)
        bus = opening.result()
        buses = [bus] + [Bus(bus.session, part.settings.namespace, owns_session=False) for part in parts[1:]]
        for extra in reversed(buses[1:]):
            stack.push_async_callback(extra.close)  # before the session's own bus closes it
        tasks = [asyncio.create_task(part.main(b, stop), name=part.process) for part, b in zip(parts, buses, strict=True)]
        # Each main runs to its first wait (where services declare their queryables and
        # subscriptions) before its token says it is alive.
        await asyncio.sleep(0)
        for part, part_bus in zip(parts, buses, strict=True):
            part_bus.declare_token(keys.alive(part.process))
        if len(parts) > 1:
            bus.declare_token(keys.alive(process))
        stopper = asyncio.create_task(stop.wait())
        pending: set[asyncio.Task[None]] = set(tasks)
        failed = False
        while pending and not failed:
            done, _ = await asyncio.wait(pending | {stopper}, return_when=asyncio.FIRST_COMPLETED)
            if stopper in done:
                break
            for task in done:
                pending.discard(task)
                if not task.cancelled() and task.exception() is not None:
                    failed = True
        stopper.cancel()
        for task in tasks:
            if not task.done():
                task.cancel()
        code = 0
        for task in tasks:
            try:
                await task
            except asyncio.CancelledError:
                if not stop.is_set() and not failed:
                    raise
            except Exception:
                log.exception("%s failed", task.get_name())
                code = 1
        if code:
            return code
    log.info("%s stopped", process)
    return 0


EVENT_LOOP_ENV = "AURO_EVENT_LOOP"  # "uvloop" (the default) or "asyncio" (the standard library's)


def event_loop_factory() -> Callable[[], asyncio.AbstractEventLoop] | None:
    """The event loop every process runs on: uvloop's (libuv), unless $AURO_EVENT_LOOP says
    `asyncio`. Every sample a service receives costs a loop wake-up from zenoh's thread, and
    uvloop's (an eventfd) and its scheduling cost less than the standard selector loop's
    self-pipe; the order of callbacks, timers and tasks is the same. None: the standard loop."""
    choice = os.environ.get(EVENT_LOOP_ENV, "uvloop")
    if choice == "asyncio":
        return None
    if choice != "uvloop":
        raise ValueError(f"${EVENT_LOOP_ENV} must be uvloop or asyncio, got {choice!r}")
    return uvloop.new_event_loop


def run_loop(main: Coroutine[Any, Any, int]) -> int:
    """`asyncio.run(main)` on the loop of `event_loop_factory`."""
    with asyncio.Runner(loop_factory=event_loop_factory()) as runner:
        return runner.run(main)


def run(settings: ZenohSettings, process: str, main: Callable[[Bus, asyncio.Event], Coroutine[Any, Any, None]]) -> int:
    """Entry point helper for `main()` functions: runs the loop, returns the exit code (or,
    inside `collecting()`, only records the service and returns 0)."""
    if _collected is not None:
        _collected.append(Part(settings, process, main))
        return 0
    with contextlib.suppress(KeyboardInterrupt):
        return run_loop(serve_forever(settings, process, main))
    return 130
