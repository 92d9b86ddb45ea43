"""Sim time from `auro/clock`, like ROS `use_sim_time`, with optional pacing.

A paced participant (a loop that drives robots: controller, nav planner) holds a liveliness
token `alive/pace/{name}` and publishes `pace/{name}` with the sim time it waits for each time
it sleeps. The simulator never publishes a time more than its lag bound past the slowest live
participant's `awaiting`, so the world cannot outrun the services at `--speed max`. An
input-driven participant (the pose service) acks each input it has handled instead
(`handled`), and the simulator publishes no clock stamp past its newest: a loop woken at t
finds the poses of every odometry stamped up to t.

A sample that jumps further ahead than the simulator could have advanced since the last one
(`implausible_jump`) is refused and logged: one forged far-future stamp would otherwise freeze
every service, which ignores all later (older) real samples.
"""

from __future__ import annotations

import asyncio
import heapq
import itertools
import logging
import math
from collections.abc import AsyncIterator

from bus_schema import keys
from bus_schema.bus import Bus, Envelope, RateLimitedLog
from bus_schema.messages import Clock as ClockMsg
from bus_schema.messages import MissionInfo, PaceAck

INPUT_EPSILON = 1e-6  # [s] an INPUT ack's `awaiting` lies this far past the newest handled stamp
# How far sim time may plausibly run between two clock samples. The simulator publishes at least
# every 0.1 sim s while it steps, and `--speed max` has run at a few to tens of sim s per wall s
# here; a paced participant's lag (at most 10 sim s) does not widen this, since it only holds
# the clock back. Both bounds are far above those figures, so only a broken or forged sender
# trips them; a receiver that was blocked for a while gets a bound grown by the wall time.
MAX_CLOCK_STEP = 1.0  # [sim s] a sample may lie this far past the last one, however soon it comes
MAX_CLOCK_RATE = 1000.0  # [sim s per wall s] and further by this much per wall second since then
MAX_MISSION = 86400.0  # [sim s] no mission is longer (the simulator refuses a longer --duration)

log = logging.getLogger("auro.clock")


def implausible_jump(now: float, stamp: float, wall_gap: float | None) -> str | None:
    """Why a clock sample stamped `stamp` [s] cannot follow the last accepted one at `now` [s],
    `wall_gap` wall seconds after it (None: it is the first sample); None when it can."""
    if not math.isfinite(stamp) or stamp > MAX_MISSION:
        return f"stamp {stamp:.6g} s is past the longest mission ({MAX_MISSION:g} s)"
    if wall_gap is None or stamp <= now:
        return None
    bound = MAX_CLOCK_STEP + MAX_CLOCK_RATE * max(0.0, wall_gap)
    if stamp - now > bound:
        return f"jumps {stamp - now:.6g} s ahead of {now:.3f} s, {wall_gap:.3f} s wall after it (at most {bound:.3g} s)"
    return None


class Clock:
    """Sim time as the simulator publishes it. `now` is 0.0 before the first tick."""

    def __init__(self, bus: Bus, participant: str | None = None, input_driven: bool = False, follows: bool = False) -> None:
        self._bus = bus
        self.participant = participant
        # Said with every ack (`PaceAck.follows`): only for a loop none of whose outputs the
        # simulator reads and which reads its inputs by stamp.
        self.follows = follows
        self.now = 0.0
        self.started = asyncio.Event()
        self._waiters: list[tuple[float, int, asyncio.Future[None]]] = []
        self._seq = itertools.count()
        # An input-driven participant only acks, and only while the simulator's clock waits for
        # those acks (the exact lock step; `MissionInfo.input_acks`, assumed until it says
        # otherwise): it never waits for the clock itself.
        self.input_acks = True
        if input_driven:
            bus.latest(keys.SIM_MISSION, MissionInfo).on_update.append(self._on_mission)
        else:
            self._sub = bus.latest(keys.CLOCK, ClockMsg)
            self._sub.on_update.append(self._on_clock)
        self._pace_key = keys.pace(participant) if participant else None
        if participant:
            if input_driven:  # first: the simulator must not take it for a control loop
                bus.declare_token(keys.alive_pace_input(participant))
            bus.declare_token(keys.alive_pace(participant))
        self._last_ack = -1.0
        self._accepted_at: float | None = None  # wall time [s] the last accepted sample arrived
        self._refused = RateLimitedLog(log)

    def _on_clock(self, env: Envelope[ClockMsg]) -> None:
        stamp = env.msg.stamp
        if stamp <= self.now and self.started.is_set():
            return
        gap = None if self._accepted_at is None else env.received - self._accepted_at
        why = implausible_jump(self.now, stamp, gap)
        if why is not None:
            self._refused.warning("clock", "refused clock sample on %s: %s", env.key, why)
            return
        self._accepted_at = env.received
        self._advance(stamp)

    def _on_mission(self, env: Envelope[MissionInfo]) -> None:
        self.input_acks = env.msg.input_acks

    def _advance(self, stamp: float) -> None:
        self.now = stamp
        self.started.set()
        while self._waiters and self._waiters[0][0] <= stamp + 1e-9:
            _, _, fut = heapq.heappop(self._waiters)
            if not fut.done():
                fut.set_result(None)

    def _ack(self, awaiting: float) -> None:
        if self._pace_key is not None and awaiting != self._last_ack:
            self._last_ack = awaiting
            ack = PaceAck(participant=self.participant or "", awaiting=awaiting, follows=self.follows)
            self._bus.publish(self._pace_key, ack)

    def handled(self, stamp: float) -> None:
        """An input-driven participant has handled every input stamped up to `stamp` [s]: the
        simulator may now publish clock stamps up to it."""
        if self._pace_key is None:
            return
        awaiting = round(stamp + INPUT_EPSILON, 9)
        if awaiting > self._last_ack:
            self._last_ack = awaiting
            if self.input_acks:
                self._bus.publish(self._pace_key, PaceAck(participant=self.participant or "", awaiting=awaiting))

    async def wait_started(self, timeout: float | None = None) -> float:
        """Wait for the first clock tick; returns the sim time."""
        await asyncio.wait_for(self.started.wait(), timeout)
        return self.now

    async def sleep_until(self, stamp: float) -> None:
        """Return once sim time reaches `stamp` [s]."""
        if not self.started.is_set():
            await self.started.wait()
        if self.now + 1e-9 >= stamp:
            return
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        heapq.heappush(self._waiters, (stamp, next(self._seq), fut))
        self._ack(stamp)
        await fut

    async def sleep(self, dt: float) -> None:
        """Sleep `dt` [s] of sim time."""
        if not self.started.is_set():
            await self.started.wait()
        await self.sleep_until(self.now + dt)

    async def every(self, period: float) -> AsyncIterator[float]:
        """Yield the sim time at a fixed rate without drift; skips ticks that are already past.

        Ticks after the first lie on the grid of multiples of `period`, so loops of one rate
        (and of rates that divide each other) wake at the same stamps, and the simulator
        publishes one clock sample for all of them (a restarted loop rejoins the grid).
        """
        if not self.started.is_set():
            await self.started.wait()
        tick = grid_after(self.now, period)
        while True:
            yield self.now
            if tick < self.now - period:  # fell behind by more than a period: re-anchor
                tick = grid_after(self.now, period)
            await self.sleep_until(tick)
            tick = grid_after(tick, period)


def grid_at_or_after(stamp: float, period: float) -> float:
    """The first multiple of `period` [s] at or after `stamp` [s] (rounded to the nanosecond)."""
    return round(math.ceil(stamp / period - 1e-6) * period, 9)


def grid_after(stamp: float, period: float) -> float:
    """The first multiple of `period` [s] after `stamp` [s] (rounded to the nanosecond)."""
    return round((math.floor(stamp / period + 1e-6) + 1) * period, 9)
