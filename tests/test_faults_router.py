"""A router that dies and comes back: every kind of declaration of a client session returns.

Subscriptions, queryables, liveliness tokens and publishers are declared once, before the
router is SIGKILLed; after a new router starts on the same port, all of them work again without
being redeclared (zenoh client mode with retry, bus_schema.zconfig), and a kept publisher's
samples missed during the outage are recovered by a history subscription.
"""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import time
from collections.abc import AsyncIterator, Awaitable, Callable

import pytest
from conftest import ROOT, free_port, stop_group, wait_matching, wait_port

from bus_schema import keys
from bus_schema.bus import Bus
from bus_schema.messages import EStop, ItemLog, NavCancel, NavCancelResponse
from bus_schema.zconfig import ZenohSettings

pytestmark = pytest.mark.faults


def item_log(stamp: float) -> ItemLog:
    n = round(stamp * 10)
    return ItemLog(stamp=stamp, red_count=n, green_count=0, blue_count=0, total_count=n,
                   red_value=5 * n, green_value=0, blue_value=0, total_value=5 * n)  # fmt: skip


class Router:
    """A router process on a fixed port that the test can kill and start again."""

    def __init__(self) -> None:
        self.port = free_port()
        self.proc = self._start()

    def _start(self) -> subprocess.Popen[bytes]:
        proc = subprocess.Popen(
            [sys.executable, "-m", "deploy.router", "--port", str(self.port)],
            cwd=ROOT, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        wait_port(self.port, timeout=60)  # generous: a loaded machine starts Python slowly
        return proc

    def kill(self) -> None:
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)

    def restart(self) -> None:
        self.proc = self._start()


@pytest.fixture
async def router() -> AsyncIterator[Router]:
    r = Router()
    try:
        yield r
    finally:
        stop_group(r.proc)


async def until_delivered(
    publish: Callable[[], None], recv: Callable[[float], Awaitable[object]], timeout: float = 15.0
) -> float:
    """Publish repeatedly until one arrives; returns the wall time it took [s]."""
    start = time.monotonic()
    while time.monotonic() - start < timeout:
        publish()
        try:
            await recv(0.1)
            return time.monotonic() - start
        except TimeoutError:
            continue
    raise TimeoutError("nothing delivered after the router restart")


class TestRouterRestart:
    async def test_subscriptions_queryables_tokens_and_publishers_come_back(self, router: Router) -> None:
        """After a router restart the same declarations carry traffic again, with no redeclaring."""
        settings = ZenohSettings(connect=(f"tcp/127.0.0.1:{router.port}",), namespace="faults")
        async with Bus.open(settings) as a, Bus.open(settings) as b:
            sub = b.reliable(keys.ESTOP, EStop)
            b.serve("svc/echo", NavCancel, lambda m: NavCancelResponse(goal_id=m.goal_id, canceled=True))
            b.declare_token(keys.alive("b"))
            watch = a.alive(keys.ALL_ALIVE)
            await watch.wait_for(lambda t: keys.alive("b") in t, 10)
            await wait_matching(a, keys.ESTOP)
            a.publish(keys.ESTOP, EStop(engaged=True, source="before"))  # declares a's publisher
            assert (await sub.recv(5)).msg.source == "before"

            router.kill()
            await watch.wait_for(lambda t: keys.alive("b") not in t, 10)
            with pytest.raises(TimeoutError):
                await sub.recv(0.3)  # nothing flows without the router

            router.restart()
            await watch.wait_for(lambda t: keys.alive("b") in t, 15)
            await until_delivered(lambda: a.publish(keys.ESTOP, EStop(engaged=False, source="after")), sub.recv)
            reply = await a.query("svc/echo", NavCancel(goal_id="g1"), NavCancelResponse, timeout=5)
            assert reply.goal_id == "g1" and reply.canceled

    async def test_kept_samples_missed_during_the_outage_are_recovered(self, router: Router) -> None:
        """A history subscription gets every kept sample, including those published while the router was down."""
        settings = ZenohSettings(connect=(f"tcp/127.0.0.1:{router.port}",), namespace="faults")
        async with Bus.open(settings) as pub, Bus.open(settings) as sub_bus:
            sub = sub_bus.reliable(keys.ITEM_LOG, ItemLog, maxsize=10_000, history=10_000)
            await wait_matching(pub, keys.ITEM_LOG)
            stamps = [round(0.1 * i, 1) for i in range(120)]
            for stamp in stamps[:40]:
                pub.publish_kept(keys.ITEM_LOG, item_log(stamp), history=1000)
                await asyncio.sleep(0.005)
            router.kill()
            for stamp in stamps[40:80]:  # published into the void
                pub.publish_kept(keys.ITEM_LOG, item_log(stamp), history=1000)
                await asyncio.sleep(0.005)
            router.restart()
            for stamp in stamps[80:]:
                pub.publish_kept(keys.ITEM_LOG, item_log(stamp), history=1000)
                await asyncio.sleep(0.02)
            got: list[float] = []
            while len(set(got)) < len(stamps):
                got.append((await sub.recv(15)).msg.stamp)
            assert sorted(set(got)) == stamps

    async def test_late_history_subscriber_gets_the_whole_past(self, router: Router) -> None:
        """A history subscription declared after the fact (a restarted logger) receives every kept sample."""
        settings = ZenohSettings(connect=(f"tcp/127.0.0.1:{router.port}",), namespace="faults")
        async with Bus.open(settings) as pub:
            for i in range(50):
                pub.publish_kept(keys.ITEM_LOG, item_log(round(0.1 * i, 1)), history=1000)
            async with Bus.open(settings) as late:
                sub = late.reliable(keys.ITEM_LOG, ItemLog, maxsize=1000, history=1000)
                got = [(await sub.recv(15)).msg.stamp for _ in range(50)]
        assert got == [round(0.1 * i, 1) for i in range(50)]
