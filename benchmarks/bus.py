"""Bus benchmark across processes through a real router: pub/sub throughput (Odometry and a
360-ray LaserScan, decoded and validated by the receiver as services do) and query round trip.

Run: `.venv/bin/python -m benchmarks.bus [--odom N] [--scans N] [--queries N]`. It starts its own
router on a free loopback port and a peer process; every figure is measured in this one run.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import signal
import socket
import statistics
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass

from pydantic import BaseModel, ConfigDict

from bus_schema import keys, runtime
from bus_schema.bus import Bus, Envelope
from bus_schema.codec import encode
from bus_schema.messages import LaserScan, Message, Odometry, RandomGoalReply, RandomGoalRequest
from bus_schema.zconfig import ZenohSettings, add_zenoh_args, settings_from_args

PEER = "bench_peer"
ECHO = "bench/echo"
REPORT = "bench/report"


class CountRequest(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)
    key: str


class CountReply(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)
    received: int
    first: float  # receiver's time.monotonic() of the first message [s]
    last: float  # of the last message [s]


@dataclass
class _Count:
    received: int = 0
    first: float = 0.0
    last: float = 0.0


def odometry(i: int) -> Odometry:
    return Odometry(stamp=i * 0.01, x=1.2345, y=-0.5432, yaw=0.7071, linear_x=0.26, angular_z=-0.35)


def scan(i: int) -> LaserScan:
    ranges: list[float | None] = [round(1.0 + 0.5 * math.sin(k / 9.0 + i), 3) if k % 17 else None for k in range(360)]
    step = 2 * math.pi / 360
    return LaserScan(stamp=i * 0.2, angle_min=0.0, angle_increment=step, range_min=0.12, range_max=3.5, ranges=ranges)


# --- peer process ----------------------------------------------------------------------------


async def _peer(bus: Bus, stop: asyncio.Event) -> None:
    counts: dict[str, _Count] = {}

    def counter(key: str) -> None:
        count = counts.setdefault(key, _Count())

        def on(env: Envelope[Message]) -> None:
            now = time.monotonic()
            if count.received == 0:
                count.first = now
            count.received += 1
            count.last = now

        message_type: type[Message] = Odometry if key.endswith("odom") else LaserScan
        sub = bus.latest(key, message_type)
        sub.on_update.append(on)

    counter(keys.odom("robot1"))
    counter(keys.scan("robot1"))
    bus.serve(ECHO, RandomGoalRequest, lambda r: RandomGoalReply(x=r.x, y=r.y, yaw=r.yaw))

    def report(request: CountRequest) -> CountReply:
        c = counts.get(request.key, _Count())
        return CountReply(received=c.received, first=c.first, last=c.last)

    bus.serve(REPORT, CountRequest, report)
    await stop.wait()


# --- driver ----------------------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_port(port: int, timeout: float = 15.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise TimeoutError(f"router not listening on {port}")


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


async def _final_count(bus: Bus, key: str) -> CountReply:
    """Ask the peer until its count stops growing (the burst has drained)."""
    previous = -1
    while True:
        reply = await bus.query(REPORT, CountRequest(key=key), CountReply, timeout=10)
        if reply.received == previous:
            return reply
        previous = reply.received
        await asyncio.sleep(0.3)


async def _throughput(bus: Bus, key: str, messages: list[BaseModel], label: str) -> None:
    size = len(encode(messages[0]))
    start = time.monotonic()
    for i, msg in enumerate(messages):
        bus.publish(key, msg)
        if i % 200 == 199:
            await asyncio.sleep(0)  # let the loop breathe as a service's loop would
    sent_in = time.monotonic() - start
    reply = await _final_count(bus, key)
    window = max(reply.last - reply.first, 1e-9)
    lost = len(messages) - reply.received
    print(
        f"{label:<10} {size:>6} B  sent {len(messages):>6} at {len(messages) / sent_in:>9.0f} msg/s   "
        f"received {reply.received:>6} at {reply.received / window:>9.0f} msg/s "
        f"({reply.received * size / window / 1e6:6.1f} MB/s)   lost {lost} ({100 * lost / len(messages):.1f} %)"
    )


async def _round_trips(bus: Bus, count: int) -> None:
    request = RandomGoalRequest(x=1.0, y=2.0, yaw=0.5)
    for _ in range(20):  # warm-up
        await bus.query(ECHO, request, RandomGoalReply, timeout=5)
    samples: list[float] = []
    start = time.monotonic()
    for _ in range(count):
        t0 = time.perf_counter()
        await bus.query(ECHO, request, RandomGoalReply, timeout=5)
        samples.append(time.perf_counter() - t0)
    elapsed = time.monotonic() - start
    samples.sort()
    p50 = statistics.median(samples) * 1e3
    p99 = samples[min(len(samples) - 1, int(0.99 * len(samples)))] * 1e3
    print(
        f"query      {count} sequential round trips: p50 {p50:.3f} ms  p99 {p99:.3f} ms  "
        f"max {samples[-1] * 1e3:.3f} ms  ({count / elapsed:.0f} queries/s)"
    )


async def _drive(settings: ZenohSettings, args: argparse.Namespace) -> None:
    async with Bus.open(settings) as bus:
        alive = bus.alive(keys.ALL_ALIVE)
        await alive.wait_for(lambda t: keys.alive(PEER) in t, 30)
        await asyncio.sleep(0.5)  # the peer's subscriptions reach the router
        await bus.query(REPORT, CountRequest(key="warmup"), CountReply, timeout=10)
        print(f"bus benchmark: 2 processes through one zenoh router on loopback (pid {os.getpid()} -> peer)")
        await _throughput(bus, keys.odom("robot1"), [odometry(i) for i in range(args.odom)], "Odometry")
        await _throughput(bus, keys.scan("robot1"), [scan(i) for i in range(args.scans)], "LaserScan")
        await _round_trips(bus, args.queries)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bus", description=__doc__)
    parser.add_argument("--odom", type=int, default=20000, help="Odometry messages to send (default %(default)s)")
    parser.add_argument("--scans", type=int, default=3000, help="LaserScan messages to send (default %(default)s)")
    parser.add_argument("--queries", type=int, default=2000, help="sequential queries (default %(default)s)")
    parser.add_argument("--peer", action="store_true", help=argparse.SUPPRESS)
    add_zenoh_args(parser)
    args = parser.parse_args(argv)
    if args.peer:
        runtime.setup_logging(PEER, level="WARNING")
        return runtime.run(settings_from_args(args), PEER, _peer)

    runtime.setup_logging("bench", level="WARNING")
    port = _free_port()
    namespace = f"bench{uuid.uuid4().hex[:8]}"
    env = {**os.environ, "AURO_ZENOH_CONNECT": f"tcp/127.0.0.1:{port}", "AURO_NAMESPACE": namespace}
    quiet = subprocess.DEVNULL
    router = subprocess.Popen(
        [sys.executable, "-m", "deploy.router", "--port", str(port)], stdout=quiet, stderr=quiet, start_new_session=True
    )
    peer: subprocess.Popen[bytes] | None = None
    try:
        _wait_port(port)
        peer = subprocess.Popen([sys.executable, "-m", "benchmarks.bus", "--peer"], env=env, start_new_session=True)
        settings = ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",), namespace=namespace)
        asyncio.run(_drive(settings, args))
    finally:
        if peer is not None:
            _stop(peer)
        _stop(router)
    return 0


if __name__ == "__main__":
    sys.exit(main())
