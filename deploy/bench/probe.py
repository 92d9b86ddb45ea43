"""Bus probes that attach to a mission's router while it runs: wait for the sim clock, measure
pub/sub throughput and query round trip (against a peer process, `python -m deploy.bench.probe
--peer`, under its own namespace so the mission never sees the traffic) and the real item
assessment service's round trip; and record FSM transitions with their sim stamps for
`speed-check`. The method is benchmarks/bus.py's (same messages, receiver-side rates).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import signal
import statistics
import subprocess
import sys
import time
import uuid
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

from pydantic import BaseModel, ConfigDict

from bus_schema import keys, runtime
from bus_schema.bus import Bus, Envelope, QueryError
from bus_schema.codec import encode
from bus_schema.messages import (
    Clock,
    FsmState,
    ItemAssessmentReply,
    ItemAssessmentRequest,
    LaserScan,
    Message,
    Odometry,
    RandomGoalReply,
    RandomGoalRequest,
)
from bus_schema.zconfig import add_zenoh_args, mission_client, settings_from_args
from deploy.runner import port_listening

PEER = "bench_probe_peer"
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


def odometry(i: int) -> Odometry:
    return Odometry(stamp=i * 0.01, x=1.2345, y=-0.5432, yaw=0.7071, linear_x=0.26, angular_z=-0.35)


def scan(i: int) -> LaserScan:
    ranges: list[float | None] = [round(1.0 + 0.5 * math.sin(k / 9.0 + i), 3) if k % 17 else None for k in range(360)]
    step = 2 * math.pi / 360
    return LaserScan(stamp=i * 0.2, angle_min=0.0, angle_increment=step, range_min=0.12, range_max=3.5, ranges=ranges)


async def _peer(bus: Bus, stop: asyncio.Event) -> None:
    """Count Odometry and LaserScan arrivals (decoded and validated, as services do), echo
    queries, and report the counts on request."""
    counts: dict[str, list[float]] = {}  # key -> [received, first, last]

    def counter(key: str, message_type: type[Message]) -> None:
        count = counts.setdefault(key, [0, 0.0, 0.0])

        def on(_env: Envelope[Message]) -> None:
            now = time.monotonic()
            if count[0] == 0:
                count[1] = now
            count[0] += 1
            count[2] = now

        bus.latest(key, message_type).on_update.append(on)

    counter(keys.odom("robot1"), Odometry)
    counter(keys.scan("robot1"), LaserScan)
    bus.serve(ECHO, RandomGoalRequest, lambda r: RandomGoalReply(x=r.x, y=r.y, yaw=r.yaw))

    def report(request: CountRequest) -> CountReply:
        c = counts.get(request.key, [0, 0.0, 0.0])
        return CountReply(received=int(c[0]), first=c[1], last=c[2])

    bus.serve(REPORT, CountRequest, report)
    await stop.wait()


async def wait_listening(port: int, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not await asyncio.to_thread(port_listening, port):
        if time.monotonic() > deadline:
            raise TimeoutError(f"no router on port {port} after {timeout:g} s")
        await asyncio.sleep(0.05)


@dataclass(frozen=True)
class Throughput:
    label: str
    size: int  # [B] encoded payload
    sent: int
    received: int
    send_rate: float  # [msg/s]
    receive_rate: float  # [msg/s]

    @property
    def megabytes_per_s(self) -> float:
        return self.receive_rate * self.size / 1e6


@dataclass(frozen=True)
class RoundTrip:
    label: str
    count: int
    p50_ms: float
    p99_ms: float
    max_ms: float


@dataclass(frozen=True)
class BusFigures:
    odometry: Throughput
    scan: Throughput
    echo: RoundTrip
    item_assessment: RoundTrip | None = None  # the mission's own service (loaded runs only)

    def as_dict(self) -> dict[str, object]:
        out: dict[str, object] = {}
        for name in ("odometry", "scan", "echo", "item_assessment"):
            value = getattr(self, name)
            out[name] = (
                None
                if value is None
                else asdict(value)
                | ({"megabytes_per_s": round(value.megabytes_per_s, 3)} if isinstance(value, Throughput) else {})
            )
        return out


async def _final_count(bus: Bus, key: str) -> CountReply:
    """Ask the peer until its count stops growing (the burst has drained)."""
    previous = -1
    while True:
        reply = await bus.query(REPORT, CountRequest(key=key), CountReply, timeout=10)
        if reply.received == previous:
            return reply
        previous = reply.received
        await asyncio.sleep(0.3)


async def throughput(bus: Bus, key: str, messages: Sequence[BaseModel], label: str) -> Throughput:
    size = len(encode(messages[0]))
    start = time.monotonic()
    for i, msg in enumerate(messages):
        bus.publish(key, msg)
        if i % 200 == 199:
            await asyncio.sleep(0)
    sent_in = max(time.monotonic() - start, 1e-9)
    reply = await _final_count(bus, key)
    window = max(reply.last - reply.first, 1e-9)
    return Throughput(label, size, len(messages), reply.received, len(messages) / sent_in, reply.received / window)


async def round_trips(
    bus: Bus, rel: str, request: BaseModel, reply_type: type[BaseModel], *, count: int, label: str
) -> RoundTrip:
    for _ in range(10):  # warm-up
        await bus.query(rel, request, reply_type, timeout=5)
    samples: list[float] = []
    for _ in range(count):
        t0 = time.perf_counter()
        await bus.query(rel, request, reply_type, timeout=5)
        samples.append(time.perf_counter() - t0)
    samples.sort()
    p99 = samples[min(len(samples) - 1, int(0.99 * len(samples)))]
    return RoundTrip(label, count, statistics.median(samples) * 1e3, p99 * 1e3, samples[-1] * 1e3)


def _start_peer(port: int, namespace: str) -> subprocess.Popen[bytes]:
    env = {**os.environ, "AURO_ZENOH_CONNECT": f"tcp/127.0.0.1:{port}", "AURO_NAMESPACE": namespace}
    quiet = subprocess.DEVNULL
    return subprocess.Popen(
        [sys.executable, "-m", "deploy.bench.probe", "--peer"], env=env, stdout=quiet, stderr=quiet, start_new_session=True
    )


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


@dataclass(frozen=True)
class ProbeSizes:
    odometry: int = 5000
    scans: int = 1000
    queries: int = 500


async def measure_bus(port: int, sizes: ProbeSizes, *, mission: bool) -> BusFigures:
    """Measure on the router at `port`. With `mission`, first wait for the sim clock to tick and
    also time the mission's item assessment service (an empty request: it changes nothing)."""
    namespace = f"probe{uuid.uuid4().hex[:8]}"
    await wait_listening(port)
    if mission:
        async with Bus.open(mission_client(port)) as mbus:
            await mbus.latest(keys.CLOCK, Clock).first(120.0)
    peer = await asyncio.to_thread(_start_peer, port, namespace)
    try:
        async with Bus.open(mission_client(port, namespace)) as bus:
            await bus.alive(keys.ALL_ALIVE).wait_for(lambda t: keys.alive(PEER) in t, 30)
            await asyncio.sleep(0.5)  # the peer's subscriptions reach the router
            await bus.query(REPORT, CountRequest(key="warmup"), CountReply, timeout=10)
            odom = await throughput(bus, keys.odom("robot1"), [odometry(i) for i in range(sizes.odometry)], "Odometry")
            scans = await throughput(bus, keys.scan("robot1"), [scan(i) for i in range(sizes.scans)], "LaserScan")
            echo = await round_trips(
                bus, ECHO, RandomGoalRequest(x=1.0, y=2.0, yaw=0.5), RandomGoalReply, count=sizes.queries, label="echo"
            )
        assessment = None
        if mission:
            async with Bus.open(mission_client(port)) as mbus:
                with contextlib.suppress(QueryError, TimeoutError):
                    assessment = await round_trips(
                        mbus, keys.SVC_ITEM_ASSESSMENT, ItemAssessmentRequest(items=[]), ItemAssessmentReply,
                        count=sizes.queries, label="item_assessment",
                    )  # fmt: skip
        return BusFigures(odom, scans, echo, assessment)
    finally:
        await asyncio.to_thread(_stop, peer)


async def measure_idle(sizes: ProbeSizes, port: int) -> BusFigures:
    """The same figures on a bare router with nothing else running (the baseline)."""
    argv = [sys.executable, "-m", "deploy.router", "--port", str(port)]
    quiet = subprocess.DEVNULL
    router = await asyncio.to_thread(subprocess.Popen, argv, stdout=quiet, stderr=quiet, start_new_session=True)
    try:
        return await measure_bus(port, sizes, mission=False)
    finally:
        await asyncio.to_thread(_stop, router)


# --- FSM transitions ----------------------------------------------------------------------------


@dataclass(frozen=True)
class TransitionRecord:
    stamp: float  # [sim s]
    robot: str
    previous: str
    state: str
    reason: str


async def record_transitions(port: int, path: Path) -> None:
    """Append every FSM transition on the mission at `port` to `path` (JSON lines) until
    cancelled. Subscribed as soon as the router listens, before the simulator starts."""
    await wait_listening(port)
    async with Bus.open(mission_client(port)) as bus:
        sub = bus.reliable(keys.ALL_STATES, FsmState, maxsize=10000)
        with path.open("w", encoding="utf-8") as f:
            async for env in sub:
                msg = env.msg
                if msg.previous is None:
                    continue  # heartbeat
                record = TransitionRecord(msg.stamp, msg.robot_id, msg.previous, msg.state, msg.reason)
                f.write(encode_record(record) + "\n")
                f.flush()


def encode_record(record: TransitionRecord) -> str:
    return json.dumps(asdict(record))


def main(argv: list[str] | None = None) -> int:
    """`python -m deploy.bench.probe --peer`: the measuring peer (started by the probe itself)."""
    parser = argparse.ArgumentParser(prog="python -m deploy.bench.probe", description=__doc__)
    parser.add_argument("--peer", action="store_true", required=True, help="run the counting and echoing peer")
    add_zenoh_args(parser)
    args = parser.parse_args(argv)
    runtime.setup_logging(PEER, level="WARNING")
    return runtime.run(settings_from_args(args), PEER, _peer)


if __name__ == "__main__":
    sys.exit(main())
