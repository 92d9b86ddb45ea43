"""Sim time over the real router: sleep and every follow published stamps, and a paced
participant holds its pacing token and acks the time it waits for."""

from __future__ import annotations

import asyncio
from collections.abc import Callable

import pytest
from conftest import quiet_period, wait_matching

from bus_schema import keys
from bus_schema.bus import Bus
from bus_schema.clock import MAX_CLOCK_RATE, MAX_CLOCK_STEP, Clock, implausible_jump
from bus_schema.messages import Clock as ClockMsg
from bus_schema.messages import MissionInfo, PaceAck


async def until(predicate: Callable[[], bool], timeout: float = 10.0) -> None:
    """Poll a condition that has no event of its own (e.g. a Clock's `now`)."""
    async with asyncio.timeout(timeout):
        while not predicate():  # noqa: ASYNC110 - `now` has no event to wait on
            await asyncio.sleep(0.01)


async def tick(sim: Bus, clock: Clock, stamp: float) -> None:
    """Publish `stamp` and wait until `clock` has seen it."""
    sim.publish(keys.CLOCK, ClockMsg(stamp=stamp))
    await until(lambda: clock.started.is_set() and clock.now >= stamp)


class TestSleep:
    async def test_now_is_zero_before_the_first_tick(self, bus: Bus) -> None:
        """Before any clock message, now is 0 and wait_started times out."""
        clock = Clock(bus)
        assert clock.now == 0.0
        with pytest.raises(TimeoutError):
            await clock.wait_started(0.2)

    async def test_sleep_returns_when_sim_time_reaches_the_deadline(self, bus: Bus, bus2: Bus) -> None:
        """sleep(1.0) at t=0 is still pending at t=0.9 and returns at t=1.0, whatever the wall time."""
        clock = Clock(bus)
        await wait_matching(bus2, keys.CLOCK)
        await tick(bus2, clock, 0.0)
        sleeper = asyncio.create_task(clock.sleep(1.0))
        for stamp in (0.3, 0.6, 0.9):
            await tick(bus2, clock, stamp)
            assert not sleeper.done()
        await tick(bus2, clock, 1.0)
        await asyncio.wait_for(sleeper, 5)

    async def test_stale_stamps_do_not_move_time_back(self, bus: Bus, bus2: Bus) -> None:
        """A stamp older than now (e.g. a restarted publisher's late sample) is ignored."""
        clock = Clock(bus)
        await wait_matching(bus2, keys.CLOCK)
        await tick(bus2, clock, 5.0)
        bus2.publish(keys.CLOCK, ClockMsg(stamp=2.0))
        await tick(bus2, clock, 5.5)
        assert clock.now == 5.5

    async def test_sleep_until_the_past_returns_at_once(self, bus: Bus, bus2: Bus) -> None:
        """sleep_until a time already reached does not wait for another tick."""
        clock = Clock(bus)
        await wait_matching(bus2, keys.CLOCK)
        await tick(bus2, clock, 3.0)
        await asyncio.wait_for(clock.sleep_until(2.0), 1)


class TestPacing:
    async def test_paced_clock_holds_a_pace_token(self, bus: Bus, bus2: Bus) -> None:
        """A participant's clock declares alive/pace/{name}, seen by the simulator side."""
        watch = bus2.alive(keys.ALL_PACE_ALIVE)
        Clock(bus, participant="ctrl")
        await watch.wait_for(lambda t: keys.alive_pace("ctrl") in t, 10)

    async def test_paced_sleep_acks_the_awaited_time(self, bus: Bus, bus2: Bus) -> None:
        """Each sleep publishes PaceAck(awaiting=deadline) once; an unpaced clock publishes none."""
        acks = bus2.reliable(keys.ALL_PACE, PaceAck)
        paced = Clock(bus, participant="nav")
        plain = Clock(bus)
        await wait_matching(bus2, keys.CLOCK)
        await wait_matching(bus, keys.pace("nav"))
        await tick(bus2, paced, 1.0)
        await until(lambda: plain.now == 1.0)
        task = asyncio.create_task(paced.sleep(0.5))
        plain_task = asyncio.create_task(plain.sleep(0.5))
        ack = await acks.recv(10)
        assert ack.key == keys.pace("nav")
        assert ack.msg == PaceAck(participant="nav", awaiting=1.5)
        await tick(bus2, paced, 1.5)
        await asyncio.wait_for(asyncio.gather(task, plain_task), 5)
        await tick(bus2, paced, 1.6)
        assert len(acks) == 0  # nothing from the unpaced clock, no repeat ack

    async def test_every_runs_lock_step_with_a_pacing_simulator(self, bus: Bus, bus2: Bus) -> None:
        """every(0.25) over 0.1 s ticks yields the first stamp at or after each period, without
        drift, against a simulator that never publishes past the last ack plus its lag."""
        lag = 0.05
        acks = bus2.reliable(keys.pace("loop"), PaceAck)
        clock = Clock(bus, participant="loop")
        await wait_matching(bus2, keys.CLOCK)
        await wait_matching(bus, keys.pace("loop"))
        seen: list[float] = []

        async def consumer() -> None:
            async for t in clock.every(0.25):
                seen.append(t)
                if len(seen) == 5:
                    return

        task = asyncio.create_task(consumer())
        awaiting = -1.0
        for i in range(11):
            stamp = round(i * 0.1, 3)
            while i > 0 and stamp > awaiting + lag + 1e-9:  # the simulator's pacing rule
                awaiting = (await acks.recv(10)).msg.awaiting
            await tick(bus2, clock, stamp)
        await asyncio.wait_for(task, 5)
        assert seen == [0.0, 0.3, 0.5, 0.8, 1.0]


    async def test_an_input_driven_clock_acks_only_while_the_simulator_waits_for_it(self, bus: Bus, bus2: Bus) -> None:
        """The pose service's acks: one per newer handled input until the simulator says its clock
        does not wait for them (the default lag), none then, and again once it does (lock step)."""
        acks = bus2.reliable(keys.ALL_PACE, PaceAck)
        pose = Clock(bus, participant="pose-robot1", input_driven=True)
        await wait_matching(bus, keys.pace("pose-robot1"))
        await wait_matching(bus2, keys.SIM_MISSION)

        def mission(input_acks: bool) -> MissionInfo:
            return MissionInfo(stamp=0.0, robots=1, seed=0, duration=10.0, obstacles=True, camera="fast", input_acks=input_acks)

        pose.handled(0.02)
        assert (await acks.recv(10)).msg.awaiting == pytest.approx(0.02, abs=1e-5)
        bus2.publish(keys.SIM_MISSION, mission(False))
        await until(lambda: not pose.input_acks)
        pose.handled(0.04)
        pose.handled(0.06)
        bus2.publish(keys.SIM_MISSION, mission(True))
        await until(lambda: pose.input_acks)
        pose.handled(0.08)
        assert (await acks.recv(10)).msg.awaiting == pytest.approx(0.08, abs=1e-5)
        await quiet_period()  # no event marks an ack not sent (0.04, 0.06, or a repeat of 0.08)
        assert len(acks) == 0  # nothing for 0.04 and 0.06


class TestForgedSamples:
    def test_a_far_future_sample_is_implausible(self) -> None:
        """A stamp past the longest mission, or further ahead than the simulator could run in the
        wall time since the last sample, is refused with a reason; an ordinary step is not."""
        assert implausible_jump(10.0, 10.1, 0.001) is None
        assert implausible_jump(10.0, 5.0, 0.001) is None  # stale: ignored elsewhere, not refused
        assert "ahead" in (implausible_jump(10.0, 3000.0, 0.001) or "")
        assert "longest mission" in (implausible_jump(10.0, 1.7976931348623157e308, 100.0) or "")
        assert "longest mission" in (implausible_jump(0.0, 1e9, None) or "")

    def test_the_bound_grows_with_the_wall_time_since_the_last_sample(self) -> None:
        """A receiver that saw no sample for a while accepts the ground the simulator covered."""
        jump = MAX_CLOCK_STEP + MAX_CLOCK_RATE * 2.0
        assert implausible_jump(10.0, 10.0 + jump * 0.99, 2.0) is None
        assert implausible_jump(10.0, 10.0 + jump * 1.01, 2.0) is not None

    def test_the_first_sample_may_be_any_plausible_mission_time(self) -> None:
        """A restarted service joins at whatever time the mission has reached."""
        assert implausible_jump(0.0, 5000.0, None) is None

    async def test_a_forged_future_stamp_does_not_freeze_the_clock(
        self, bus: Bus, bus2: Bus, caplog: pytest.LogCaptureFixture
    ) -> None:
        """After a forged sample stamped far ahead, later real samples still move time and wake
        sleepers; the refusal is logged."""
        clock = Clock(bus)
        await wait_matching(bus2, keys.CLOCK)
        await tick(bus2, clock, 1.0)
        sleeper = asyncio.create_task(clock.sleep_until(1.5))
        bus2.publish(keys.CLOCK, ClockMsg(stamp=1.0e6))
        for stamp in (1.1, 1.2, 1.5):
            await tick(bus2, clock, stamp)
        await asyncio.wait_for(sleeper, 5)
        assert clock.now == 1.5
        assert any("refused clock sample" in r.getMessage() for r in caplog.records)
