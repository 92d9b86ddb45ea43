"""The Bus across real processes through the real router: pub/sub, latest vs reliable,
query/reply with error replies, and liveliness (clean stop and SIGKILL)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import uuid
from collections.abc import AsyncIterator, Iterator
from pathlib import Path

import pytest
from conftest import ROOT, stop_group, wait_alive, wait_queryable

from bus_schema import keys
from bus_schema.bus import Bus, QueryError, QueryTimeout
from bus_schema.messages import Clock, Odometry, RandomGoalReply, RandomGoalRequest
from bus_schema.zconfig import ZenohSettings

# One peer program with three roles; each holds the liveliness token alive/{name}.
PEER = textwrap.dedent(
    """
    import argparse, asyncio, sys, time
    from bus_schema import keys, runtime
    from bus_schema.messages import Clock, Odometry, RandomGoalReply
    from bus_schema.messages import RandomGoalRequest
    from bus_schema.zconfig import add_zenoh_args, settings_from_args

    p = argparse.ArgumentParser()
    p.add_argument("role", choices=["publish", "serve", "idle"])
    p.add_argument("--name", required=True)
    p.add_argument("--count", type=int, default=200)
    add_zenoh_args(p)
    a = p.parse_args()
    runtime.setup_logging(a.name)

    def handle(req: RandomGoalRequest) -> RandomGoalReply:
        if req.x > 5:
            raise ValueError("goal outside the arena")
        return RandomGoalReply(x=req.y, y=req.x, yaw=0.5)

    async def body(bus, stop):
        if a.role == "publish":
            # The test's subscriptions are in place once they match: no sample is published before.
            probes = [bus.session.declare_publisher(bus.key(rel)) for rel in (keys.odom("robot1"), "done")]
            deadline = time.monotonic() + 10
            while not all(p.matching_status.matching for p in probes) and time.monotonic() < deadline:
                await asyncio.sleep(0.02)
            for i in range(a.count):
                bus.publish(keys.odom("robot1"), Odometry(stamp=float(i), x=0.0, y=0.0, yaw=0.0, linear_x=0.1, angular_z=0.0))
                if i % 20 == 19:
                    await asyncio.sleep(0.002)
            bus.publish("done", Clock(stamp=float(a.count)))
        elif a.role == "serve":
            bus.serve("svc/swap", RandomGoalRequest, handle)
        await stop.wait()

    sys.exit(runtime.run(settings_from_args(a), a.name, body))
    """
)


@pytest.fixture
def peers(tmp_path: Path) -> Iterator[list[subprocess.Popen[bytes]]]:
    started: list[subprocess.Popen[bytes]] = []
    yield started
    for proc in started:
        stop_group(proc)


def start_peer(
    peers: list[subprocess.Popen[bytes]], env: dict[str, str], log: Path, *args: str
) -> subprocess.Popen[bytes]:
    with log.open("wb") as out:
        proc = subprocess.Popen(
            [sys.executable, "-c", PEER, *args], cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True
        )
    peers.append(proc)
    return proc


class TestPubSub:
    async def test_messages_cross_processes_in_order(
        self, bus: Bus, proc_env: dict[str, str], peers: list[subprocess.Popen[bytes]], tmp_path: Path
    ) -> None:
        """A reliable subscription receives every message of another process, in order."""
        sub = bus.reliable(keys.odom("robot1"), Odometry, maxsize=1000)
        done = bus.latest("done", Clock)
        start_peer(peers, proc_env, tmp_path / "pub.log", "publish", "--name", "pub")
        await done.first(30)
        stamps = [env.msg.stamp for env in iter(sub.get_nowait, None)]
        assert stamps == [float(i) for i in range(200)]
        assert sub.overflowed == 0

    async def test_latest_keeps_only_the_newest(
        self, bus: Bus, proc_env: dict[str, str], peers: list[subprocess.Popen[bytes]], tmp_path: Path
    ) -> None:
        """A latest subscription not read during a burst holds only the burst's last message."""
        sub = bus.latest(keys.odom("robot1"), Odometry)
        done = bus.latest("done", Clock)
        start_peer(peers, proc_env, tmp_path / "pub.log", "publish", "--name", "pub")
        await done.first(30)
        assert sub.received == 200
        assert (await sub.first(1)).stamp == 199.0
        assert list(sub.by_key()) == [keys.odom("robot1")]
        with pytest.raises(TimeoutError):
            await sub.next(0.3)  # the 199 intermediate values are gone, nothing newer comes

    async def test_reliable_is_bounded_and_drops_the_oldest(
        self, bus: Bus, proc_env: dict[str, str], peers: list[subprocess.Popen[bytes]], tmp_path: Path
    ) -> None:
        """A full reliable queue keeps its newest `maxsize` messages in order and counts the drops."""
        sub = bus.reliable(keys.odom("robot1"), Odometry, maxsize=50)
        done = bus.latest("done", Clock)
        start_peer(peers, proc_env, tmp_path / "pub.log", "publish", "--name", "pub")
        await done.first(30)
        assert len(sub) == 50
        assert sub.overflowed == 150
        assert [env.msg.stamp for env in iter(sub.get_nowait, None)] == [float(i) for i in range(150, 200)]


@pytest.fixture
async def server(
    bus: Bus, proc_env: dict[str, str], peers: list[subprocess.Popen[bytes]], tmp_path: Path
) -> AsyncIterator[None]:
    start_peer(peers, proc_env, tmp_path / "server.log", "serve", "--name", "server")
    await wait_alive(bus, "server", timeout=20)
    await wait_queryable(bus, "svc/swap")
    yield


class TestQuery:
    async def test_query_gets_the_reply_of_another_process(self, bus: Bus, server: None) -> None:
        """A query is answered by the queryable of another process."""
        reply = await bus.query("svc/swap", RandomGoalRequest(x=1.0, y=-2.0), RandomGoalReply, timeout=5)
        assert reply == RandomGoalReply(x=-2.0, y=1.0, yaw=0.5)

    async def test_failing_handler_returns_an_error_reply(self, bus: Bus, server: None) -> None:
        """A handler that raises yields HANDLER_FAILED with the exception, not silence."""
        with pytest.raises(QueryError) as info:
            await bus.query("svc/swap", RandomGoalRequest(x=6.0, y=0.0), RandomGoalReply, timeout=5)
        assert not isinstance(info.value, QueryTimeout)
        assert info.value.code == "HANDLER_FAILED"
        assert "ValueError: goal outside the arena" in info.value.detail
        # The queryable keeps serving after a failure.
        assert (await bus.query("svc/swap", RandomGoalRequest(x=0.0, y=1.0), RandomGoalReply, timeout=5)).x == 1.0

    async def test_invalid_request_gets_bad_request(self, bus: Bus, server: None) -> None:
        """A request of the wrong schema is refused with BAD_REQUEST naming the expected type."""
        with pytest.raises(QueryError) as info:
            await bus.query("svc/swap", Clock(stamp=1.0), RandomGoalReply, timeout=5)
        assert info.value.code == "BAD_REQUEST"
        assert "RandomGoalRequest" in info.value.detail

    async def test_query_without_queryable_times_out_clearly(self, bus: Bus) -> None:
        """With no queryable, a query raises QueryTimeout saying nobody answered."""
        with pytest.raises(QueryTimeout, match=r"no queryable answered within 0\.5 s") as info:
            await bus.query(f"svc/nobody_{uuid.uuid4().hex[:6]}", RandomGoalRequest(x=0.0, y=0.0), RandomGoalReply, timeout=0.5)
        assert info.value.code == "NO_REPLY"


class TestLiveliness:
    async def test_token_appears_and_disappears_on_a_clean_stop(
        self, bus: Bus, proc_env: dict[str, str], peers: list[subprocess.Popen[bytes]], tmp_path: Path
    ) -> None:
        """A process's alive/{name} token appears while it runs and goes when it stops on SIGTERM."""
        watch = bus.alive(keys.ALL_ALIVE)
        seen: list[tuple[str, bool]] = []
        watch.listeners.append(lambda key, alive: seen.append((key, alive)))
        proc = start_peer(peers, proc_env, tmp_path / "idle.log", "idle", "--name", "idle-a")
        await watch.wait_for(lambda t: keys.alive("idle-a") in t, 20)
        assert stop_group(proc) == 0
        await watch.wait_for(lambda t: keys.alive("idle-a") not in t, 10)
        assert seen == [(keys.alive("idle-a"), True), (keys.alive("idle-a"), False)]

    async def test_token_disappears_when_the_process_is_killed(
        self, bus: Bus, proc_env: dict[str, str], peers: list[subprocess.Popen[bytes]], tmp_path: Path
    ) -> None:
        """SIGKILL gives no chance to undeclare, yet the router drops the token."""
        watch = bus.alive(keys.ALL_ALIVE)
        proc = start_peer(peers, proc_env, tmp_path / "idle.log", "idle", "--name", "idle-k")
        await watch.wait_for(lambda t: keys.alive("idle-k") in t, 20)
        os.killpg(proc.pid, signal.SIGKILL)
        assert proc.wait(10) == -signal.SIGKILL
        await watch.wait_for(lambda t: keys.alive("idle-k") not in t, 15)

    async def test_late_watcher_sees_existing_tokens(
        self, zsettings: ZenohSettings, bus: Bus, proc_env: dict[str, str], peers: list[subprocess.Popen[bytes]], tmp_path: Path
    ) -> None:
        """A watcher declared after the process started still sees its token (history)."""
        start_peer(peers, proc_env, tmp_path / "idle.log", "idle", "--name", "idle-h")
        await wait_alive(bus, "idle-h", timeout=20)
        async with Bus.open(zsettings) as late:
            await late.alive(keys.ALL_ALIVE).wait_for(lambda t: keys.alive("idle-h") in t, 10)

