"""Shared fixtures: a real zenoh router process on a free loopback port, and buses on it.

One router serves the whole test session; every test gets a fresh key namespace so tests never
see each other's traffic.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import AsyncIterator, Iterator
from pathlib import Path

import pytest
import zenoh

from bus_schema import keys
from bus_schema.bus import Bus
from bus_schema.zconfig import ZenohSettings

ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_port(port: int, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port} after {timeout} s")


def start_router(port: int) -> subprocess.Popen[bytes]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "deploy.router", "--port", str(port)],
        cwd=ROOT,
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    wait_port(port)
    return proc


def stop_group(proc: subprocess.Popen[bytes], timeout: float = 10.0) -> int:
    """SIGTERM the process group, then SIGKILL after `timeout`; returns the exit code. The ended
    process's pipes are closed (pytest turns the ResourceWarning of an unclosed one into an error)
    and what they held stays readable as `proc.stdout` / `proc.stderr`."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    for name in ("stdout", "stderr"):
        pipe = getattr(proc, name)
        if pipe is not None and not pipe.closed and not isinstance(pipe, io.BytesIO):  # BytesIO: stopped before
            os.set_blocking(pipe.fileno(), False)  # a grandchild may still hold the pipe open
            try:
                data = pipe.read() or b""
            except BlockingIOError:
                data = b""
            pipe.close()
            setattr(proc, name, io.BytesIO(data))
    return proc.returncode


@pytest.fixture(scope="session")
def router_port() -> Iterator[int]:
    port = free_port()
    proc = start_router(port)
    yield port
    stop_group(proc)


@pytest.fixture
def namespace() -> str:
    return f"t{uuid.uuid4().hex[:12]}"


@pytest.fixture
def zsettings(router_port: int, namespace: str) -> ZenohSettings:
    return ZenohSettings(connect=(f"tcp/127.0.0.1:{router_port}",), namespace=namespace)


@pytest.fixture
def proc_env(router_port: int, namespace: str) -> dict[str, str]:
    """Environment for a child process to join this test's router and namespace."""
    env = dict(os.environ)
    env["AURO_ZENOH_CONNECT"] = f"tcp/127.0.0.1:{router_port}"
    env["AURO_NAMESPACE"] = namespace
    env["PYTHONUNBUFFERED"] = "1"
    return env


@pytest.fixture
async def bus(zsettings: ZenohSettings) -> AsyncIterator[Bus]:
    async with Bus.open(zsettings) as b:
        yield b


@pytest.fixture
async def bus2(zsettings: ZenohSettings) -> AsyncIterator[Bus]:
    async with Bus.open(zsettings) as b:
        yield b


# --- waiting on bus events ----------------------------------------------------------------
#
# Declarations travel through the router; a test waits until the event it needs has happened
# (a subscription reachable, a queryable answering, a token alive), never for a fixed time. Each
# wait is bounded and fails the test saying what never happened.

WAIT = 10.0  # [s] wall time a test waits for a declaration to reach the other side


async def _matched(entity: zenoh.Publisher | zenoh.Querier, what: str, timeout: float) -> None:
    # The listener reports the current status at once when it matches, then every change; zenoh
    # calls it on its own thread, so it only wakes the loop.
    loop = asyncio.get_running_loop()
    matched = asyncio.Event()

    def on_status(status: zenoh.MatchingStatus) -> None:
        if status.matching:
            with contextlib.suppress(RuntimeError):  # the loop is closing
                loop.call_soon_threadsafe(matched.set)

    listener = entity.declare_matching_listener(zenoh.handlers.Callback(on_status, indirect=False))
    try:
        async with asyncio.timeout(timeout):
            await matched.wait()
    except TimeoutError:
        raise AssertionError(f"{what}: nothing matched after {timeout:g} s") from None
    finally:
        listener.undeclare()  # type: ignore[no-untyped-call]


async def wait_matching(bus: Bus, rel: str, timeout: float = WAIT) -> None:
    """Wait until a subscriber on another side (or this session) matches what `bus` puts on `rel`.

    Matching is a property of the session and the key, not of one publisher: a publisher declared
    here for the wait sees the subscribers that the bus's own publisher (or `put_raw`) reaches.
    """
    publisher = bus.session.declare_publisher(bus.key(rel))
    try:
        await _matched(publisher, f"a subscriber for {rel} seen from {bus.namespace}", timeout)
    finally:
        publisher.undeclare()  # type: ignore[no-untyped-call]


async def wait_queryable(bus: Bus, rel: str, timeout: float = WAIT) -> None:
    """Wait until a queryable that `bus.query(rel, ...)` would reach is declared."""
    querier = bus.session.declare_querier(bus.key(rel), target=zenoh.QueryTarget.BEST_MATCHING)
    try:
        await _matched(querier, f"a queryable for {rel} seen from {bus.namespace}", timeout)
    finally:
        querier.undeclare()  # type: ignore[no-untyped-call]


async def wait_alive(bus: Bus, *processes: str, timeout: float = WAIT) -> None:
    """Wait until every one of `processes` holds its liveliness token (`keys.alive`)."""
    watch = bus.alive(keys.ALL_ALIVE)
    wanted = {keys.alive(p) for p in processes}
    try:
        await watch.wait_for(lambda tokens: wanted <= tokens, timeout)
    except TimeoutError:
        raise AssertionError(f"not alive after {timeout:g} s: {sorted(wanted - watch.tokens)}") from None


async def wait_token(bus: Bus, rel: str, timeout: float = WAIT) -> None:
    """Wait until `bus` sees the liveliness token `rel` (e.g. `keys.alive_pace(...)`)."""
    try:
        await bus.alive(rel).wait_for(lambda tokens: rel in tokens, timeout)
    except TimeoutError:
        raise AssertionError(f"no liveliness token {rel} after {timeout:g} s") from None


async def quiet_period(seconds: float = 0.3) -> None:
    """A fixed wait for tests asserting that something does NOT arrive: no event marks an
    absence, so they give a sample that was wrongly let through this long to show up."""
    await asyncio.sleep(seconds)
