"""Shared fixtures: a real zenoh router process on a free loopback port, and buses on it.

One router serves the whole test session; every test gets a fresh key namespace so tests never
see each other's traffic.
"""

from __future__ import annotations

import asyncio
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


async def settle() -> None:
    """Give zenoh a moment to propagate new declarations through the router."""
    await asyncio.sleep(0.2)
