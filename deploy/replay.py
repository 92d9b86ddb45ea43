"""`auro replay FILE --keys K1,K2`: plays the chosen keys of a bus bag back onto a mission's router
and owns the clock as the simulator does.

The bag's samples are replayed in their recorded order, clock samples included. As in the
simulator (simulator.pacing), a sample stamped s goes out only once every live paced loop allows
sim time to reach s (its `awaiting` plus the lag), and in the lock step (`--lockstep`, lag 0) a
clock stamp goes out only once every input-driven participant (the pose services) has handled
the newest odometry replayed. A loop that awaits a stamp the bag has no clock sample for gets
one. `ReplayCursor` holds these rules without a bus; `replay` drives it over zenoh.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import sys
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import zenoh
from mcap.exceptions import McapError

from bus_schema import keys
from bus_schema.bus import Bus, Envelope
from bus_schema.messages import Clock, PaceAck
from bus_schema.zconfig import DEFAULT_PORT, ZenohSettings, mission_client, port
from deploy import bag
from deploy.argtypes import count, positive_wall_seconds
from deploy.argtypes import speed as speed_type
from simulator.pacing import ClockSchedule, PaceGate, WallPacer, participant_name

EXIT_FAILED = 1
EXIT_USAGE = 2
CONNECT_TIMEOUT = 5.0  # [s] wall to reach the router
SNAPSHOT_TIMEOUT = 5.0  # [s] wall for the liveliness snapshot of the paced participants
WAIT_POLL = 0.02  # [s] wall between re-checks while the clock is held
DEFAULT_LAG = 0.05  # [sim s] as the simulator's
INPUT_KEYS = "*/odom"  # the inputs the input-driven participants ack (the simulator waits on odometry too)
_EPS = 1e-9


class Refused(Exception):
    """Bad input; the command exits EXIT_USAGE with the message."""


def choose(samples: Sequence[bag.Sample], patterns: Sequence[str], namespace: str) -> list[bag.Sample]:
    """The recorded samples to replay: those on keys the patterns name, and every clock sample,
    in recorded order. The clock is the replayer's own, pace acks come from the live loops and
    `sim/mission` told the recorded run's participants how its simulator paced (whether to ack
    their inputs), not how this replay does: patterns never add those. Refuses a pattern that is
    no key expression or names no key."""
    present = sorted({s.key for s in samples})
    chosen: set[str] = set()
    for pattern in patterns:
        try:
            expr = zenoh.KeyExpr(keys.absolute(pattern, namespace))
        except (zenoh.ZError, ValueError):
            raise Refused(f"--keys: {pattern!r} is not a relative key expression such as robot1/odom or */scan") from None
        hits = {k for k in present if expr.includes(zenoh.KeyExpr(keys.absolute(k, namespace)))}
        hits = {k for k in hits if k not in (keys.CLOCK, keys.SIM_MISSION) and not k.startswith("pace/")}
        if not hits:
            raise Refused(f"--keys: {pattern!r} names no key of the bag besides the clock, sim/mission and pace acks; "
                          f"its keys: {', '.join(present)}")  # fmt: skip
        chosen |= hits
    return [s for s in samples if s.key in chosen or s.key == keys.CLOCK]


@dataclass(frozen=True)
class Publish:
    """Put `payload` on `key`; a clock sample when `key` is the clock."""

    key: str
    stamp: float  # [sim s]
    payload: bytes


@dataclass
class ReplayCursor:
    """The replay's next step, given the live paced participants and their acks (no bus, no clock).

    lag: how far sim time may run past a paced loop's `awaiting` [sim s]; 0 is the lock step
    stall_timeout: how long one participant may hold the replay before it is passed over [wall s]
    """

    samples: Sequence[bag.Sample]
    lag: float = DEFAULT_LAG
    stall_timeout: float = 2.0
    index: int = 0
    last_clock: float = -math.inf  # the newest clock stamp published [s]
    inputs_through: float = -math.inf  # the newest input stamp published [s]
    gate: PaceGate = field(init=False)
    schedule: ClockSchedule = field(init=False)
    _input_expr: zenoh.KeyExpr = field(init=False)

    def __post_init__(self) -> None:
        self.gate = PaceGate(lag=self.lag, stall_timeout=self.stall_timeout)
        # heartbeat 0: every recorded clock stamp is wanted; the schedule only holds it for inputs.
        self.schedule = ClockSchedule(heartbeat=0.0, stall_timeout=self.stall_timeout)
        self._input_expr = zenoh.KeyExpr(keys.absolute(INPUT_KEYS))

    @property
    def done(self) -> bool:
        return self.index >= len(self.samples)

    def _is_input(self, key: str) -> bool:
        return self._input_expr.includes(zenoh.KeyExpr(keys.absolute(key)))

    def _clock_ready(self, stamp: float, ticking: list[str], inputs: list[str], acks: Mapping[str, float],
                     wall: float) -> bool:  # fmt: skip
        if not self.gate.decide(stamp, ticking, acks, wall).allowed:
            return False
        # As the simulator: only the lock step waits for the inputs, and only once some were sent.
        waited_for = inputs if self.lag == 0.0 and self.inputs_through > -math.inf else []
        due, _ = self.schedule.due(stamp, [], acks, waited_for, wall=wall, inputs_through=self.inputs_through)
        return due

    def _clock(self, stamp: float, payload: bytes) -> Publish:
        self.last_clock = stamp
        self.schedule.published(stamp)
        return Publish(keys.CLOCK, stamp, payload)

    def step(self, live: Iterable[str], inputs: Iterable[str], acks: Mapping[str, float], wall: float) -> Publish | None:
        """The next sample to publish now, or None while the participants hold the replay (or it is done)."""
        input_set = set(inputs)
        live_list = sorted(live)
        ticking = [n for n in live_list if n not in input_set]
        inputs_live = [n for n in live_list if n in input_set]
        while not self.done:
            sample = self.samples[self.index]
            if sample.key == keys.CLOCK:
                if sample.stamp <= self.last_clock + _EPS:
                    self.index += 1  # already out (a stamp a loop awaited before the bag's own)
                    continue
                if not self._clock_ready(sample.stamp, ticking, inputs_live, acks, wall):
                    return None
                self.index += 1
                return self._clock(sample.stamp, sample.payload)
            decision = self.gate.decide(sample.stamp, ticking, acks, wall)
            if not decision.allowed:
                # A loop sleeps until a stamp the bag has no clock sample for: give it one, as
                # the simulator publishes the first step at or after any awaited stamp.
                awaited = [acks[n] for n in decision.blockers if n in acks and acks[n] > self.last_clock + _EPS]
                stamp = min(awaited, default=math.inf)
                if stamp < sample.stamp and self._clock_ready(stamp, ticking, inputs_live, acks, wall):
                    return self._clock(stamp, Clock(stamp=stamp, speed=0.0).model_dump_json().encode())
                return None
            self.index += 1
            if self._is_input(sample.key):
                self.inputs_through = max(self.inputs_through, sample.stamp)
            return Publish(sample.key, sample.stamp, sample.payload)
        return None


@dataclass(frozen=True)
class ReplaySettings:
    samples: Sequence[bag.Sample]
    lag: float = DEFAULT_LAG
    speed: float | None = None  # target real-time factor; None: as fast as the participants allow
    await_participants: int = 0
    await_timeout: float = 30.0  # [s] wall
    stall_timeout: float = 2.0  # [s] wall


@dataclass
class ReplayResult:
    published: int = 0
    clocks: int = 0
    first_clock: float = math.nan
    last_clock: float = math.nan
    wall: float = 0.0


def _snapshot(bus: Bus, pattern: str) -> set[str]:
    replies = bus.session.liveliness().get(bus.key(pattern), timeout=SNAPSHOT_TIMEOUT)
    return {keys.relative(str(r.ok.key_expr), bus.namespace) for r in replies if r.ok is not None}


async def replay(bus: Bus, settings: ReplaySettings) -> ReplayResult:
    """Play `settings.samples` onto `bus`, pacing on the live participants; returns the counts."""
    acks: dict[str, float] = {}
    wake = asyncio.Event()

    def on_ack(env: Envelope[PaceAck]) -> None:
        acks[participant_name(env.key)] = env.msg.awaiting
        wake.set()

    bus.latest(keys.ALL_PACE, PaceAck).on_update.append(on_ack)
    pace_alive = bus.alive(keys.ALL_PACE_ALIVE)
    input_alive = bus.alive(keys.ALL_PACE_INPUT_ALIVE)
    for watch in (pace_alive, input_alive):
        watch.listeners.append(lambda _key, _alive: wake.set())
    await asyncio.sleep(0.3)  # let the participants' subscriptions reach this session first
    # As the simulator does: the liveliness history arrives asynchronously, so make sure every
    # paced participant already up is known before the first stamp.
    for watch, pattern in ((input_alive, keys.ALL_PACE_INPUT_ALIVE), (pace_alive, keys.ALL_PACE_ALIVE)):
        present = await asyncio.to_thread(_snapshot, bus, pattern)
        with contextlib.suppress(TimeoutError):
            await watch.wait_for(lambda tokens, present=present: present <= tokens, SNAPSHOT_TIMEOUT)  # type: ignore[misc]
    if settings.await_participants:
        try:
            await pace_alive.wait_for(lambda t: len(t) >= settings.await_participants, settings.await_timeout)
        except TimeoutError:
            sys.stderr.write(f"auro replay: only {len(pace_alive.tokens)} of {settings.await_participants} paced "
                             f"participants after {settings.await_timeout:g} s; starting anyway\n")  # fmt: skip
    cursor = ReplayCursor(settings.samples, lag=settings.lag, stall_timeout=settings.stall_timeout)
    pacer = WallPacer(settings.speed)
    result = ReplayResult()
    started = time.monotonic()
    while not cursor.done:
        live = [participant_name(k) for k in pace_alive.tokens]
        inputs = [participant_name(k) for k in input_alive.tokens]
        burst = 0
        while (action := cursor.step(live, inputs, acks, time.monotonic())) is not None:
            if action.key == keys.CLOCK:
                delay = pacer.delay(action.stamp, time.monotonic())
                if delay > 0:
                    await asyncio.sleep(delay)
                result.clocks += 1
                result.last_clock = action.stamp
                if math.isnan(result.first_clock):
                    result.first_clock = action.stamp
            bus.put_raw(action.key, action.payload)
            result.published += 1
            burst += 1
            if action.key == keys.CLOCK or burst >= 64:
                break  # hand the loop to incoming acks and tokens
        if action is None and not cursor.done:
            wake.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(wake.wait(), WAIT_POLL)
        else:
            await asyncio.sleep(0)
    result.wall = time.monotonic() - started
    await asyncio.sleep(0.3)  # let the last samples leave before the session closes
    return result


# --- auro replay -------------------------------------------------------------------------------


def _key_list(text: str) -> list[str]:
    parts = [p.strip() for p in text.split(",")]
    if not text.strip() or any(not p for p in parts):
        raise argparse.ArgumentTypeError(f"must be a comma-separated list of relative keys such as robot1/odom,*/scan, "
                                         f"got {text!r}")  # fmt: skip
    return parts


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("replay", help="play keys of a bus bag onto a router, owning the clock as the simulator does")
    p.add_argument("file", type=Path, metavar="FILE", help="a bag written by `auro up --bag` (OUT/bus.mcap)")
    p.add_argument("--keys", type=_key_list, required=True,
                   help="comma-separated relative keys or patterns to replay, e.g. robot1/odom,*/scan")  # fmt: skip
    p.add_argument("--lockstep", action="store_true", help="exact lock step (lag 0): wait for every input-driven participant")
    p.add_argument("--speed", type=speed_type, default="max", help="target real-time factor, or max (default %(default)s)")
    p.add_argument("--await-participants", type=count(0, 1000), default=0,
                   help="hold the first stamp until this many paced participants are live (default %(default)s)")  # fmt: skip
    p.add_argument("--await-timeout", type=positive_wall_seconds, default=30.0,
                   help="wall seconds to wait for them (default %(default)g)")  # fmt: skip
    p.add_argument("--port", type=port, default=DEFAULT_PORT, help="router port on 127.0.0.1 (default %(default)s)")
    p.set_defaults(func=cmd_replay, subparser=p)


def cmd_replay(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    path: Path = args.file
    if not path.is_file():
        parser.error(f"FILE {str(path)!r} is not a file")
    try:
        recorded = bag.read(path)
    except (OSError, McapError) as exc:
        parser.error(f"FILE {str(path)!r}: {exc}")
    try:
        samples = choose(recorded.samples, args.keys, recorded.namespace)
    except Refused as exc:
        parser.error(str(exc))
    speed = None if args.speed == "max" else float(args.speed)
    settings = ReplaySettings(samples, lag=0.0 if args.lockstep else DEFAULT_LAG, speed=speed,
                              await_participants=args.await_participants, await_timeout=args.await_timeout)  # fmt: skip
    zsettings: ZenohSettings = mission_client(args.port, connect_timeout=CONNECT_TIMEOUT)

    async def _main() -> ReplayResult:
        async with Bus.open(zsettings) as bus:
            return await replay(bus, settings)

    try:
        result = asyncio.run(_main())
    except zenoh.ZError as exc:
        sys.stderr.write(f"auro replay: no router on 127.0.0.1:{args.port}: {str(exc).split(' at /')[0]}\n")
        return EXIT_FAILED
    except KeyboardInterrupt:
        return 130
    chosen = sorted({s.key for s in samples} - {keys.CLOCK})
    sys.stdout.write(f"replayed {result.published} samples ({result.clocks} clock stamps, sim {result.first_clock:.3f} .. "
                     f"{result.last_clock:.3f} s) of {', '.join(chosen)} in {result.wall:.1f} s wall\n")  # fmt: skip
    return 0
