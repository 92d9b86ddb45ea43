"""The controller wakes once per navigation tick (20 Hz) and runs the 100 Hz ticks due since, each
on the inputs stamped at or before it: its decisions are those of a loop woken at every tick.

A lock-step fake world on the real test router plays the simulator and the navigator: it
publishes detections, pose and holders stamped t, then the clock at t only when the
controller's pacing ack awaits t (never past it, the simulator's rule with no lag), and ends
each goal at a stamp that does not depend on when within a wake-up the goal arrived. The same
scenario runs with `wake_period` 0.01 (a wake-up per tick, the fixed-rate loop) and 0.05; the
FSM transitions (tick stamps, states and reasons) and the goals sent must be identical.
"""

from __future__ import annotations

import asyncio
import contextlib
import math

from conftest import wait_matching, wait_queryable

from bus_schema import keys
from bus_schema.bus import Bus
from bus_schema.messages import (
    Clock,
    Colour,
    FsmState,
    Item,
    ItemAssessmentRequest,
    ItemHolder,
    ItemHolders,
    ItemList,
    NavCancel,
    NavCancelResponse,
    NavGoal,
    NavGoalResponse,
    NavState,
    NavStatus,
    PaceAck,
    RandomGoalReply,
    RandomGoalRequest,
    RobotPose,
)
from services.controller.service import Controller, ControllerSettings
from services.item_assessment.assess import assess

ROBOT = "robot1"
PARTICIPANT = f"controller-{ROBOT}"
GREEN = Item(x=60, y=-20, diameter=50, colour=Colour.GREEN, value=10)
RED = Item(x=-90, y=-25, diameter=30, colour=Colour.RED, value=5)
BLUE = Item(x=10, y=-30, diameter=40, colour=Colour.BLUE, value=15)


def scene(now: float) -> list[Item]:
    """What the camera sees: phases of items and of nothing, so the FSM assesses and searches."""
    phase = int(now // 1.5) % 4
    return [[GREEN], [], [RED, BLUE], [BLUE]][phase]


class LockStepWorld:
    """Fake simulator + navigator, lock-stepped on the controller's pacing acks."""

    def __init__(self, bus: Bus) -> None:
        self.bus = bus
        self.now = 0.0
        self.goals: list[tuple[float, float, str]] = []
        self.endings: list[tuple[float, str]] = []  # (stamp, goal id) of SUCCEEDED statuses to come
        self.awaiting: float | None = None
        self.acks = bus.reliable(keys.pace(PARTICIPANT), PaceAck)
        self.queryables = [
            bus.serve(keys.nav_goal(ROBOT), NavGoal, self.on_goal),
            bus.serve(keys.nav_cancel(ROBOT), NavCancel, lambda c: NavCancelResponse(goal_id=c.goal_id, canceled=True)),
            bus.serve(keys.SVC_ITEM_ASSESSMENT, ItemAssessmentRequest, assess),
            bus.serve(keys.SVC_RANDOM_GOAL, RandomGoalRequest, lambda r: RandomGoalReply(x=r.x + 0.5, y=r.y, yaw=0.0)),
        ]

    def close(self) -> None:
        for queryable in self.queryables:
            queryable.undeclare()
        self.acks.close()

    def on_goal(self, goal: NavGoal) -> NavGoalResponse:
        self.goals.append((round(goal.x, 6), round(goal.y, 6), goal.behaviour))
        self.bus.publish(keys.nav_status(ROBOT), NavStatus(stamp=self.now, goal_id=goal.goal_id, state=NavState.ACTIVE))
        # The end must not depend on where within a wake-up the goal came: the next multiple of
        # the wake period after the arrival, plus a fixed time.
        end = round(math.ceil(self.now / 0.05 - 1e-6) * 0.05 + 0.8, 6)
        self.endings.append((end, goal.goal_id))
        return NavGoalResponse(goal_id=goal.goal_id, accepted=True)

    async def _await_ack(self, stamp: float) -> None:
        while self.awaiting is None or stamp > self.awaiting + 1e-9:
            self.awaiting = (await self.acks.recv(10)).msg.awaiting

    async def run(self, until: float) -> None:
        self.bus.publish(keys.CLOCK, Clock(stamp=0.0))
        while self.now < until:
            target = round(self.now + 0.01, 6)
            await self._await_ack(target)
            self.now = target
            for end, goal_id in [e for e in self.endings if e[0] <= self.now + 1e-9]:
                self.endings.remove((end, goal_id))
                self.bus.publish(keys.nav_status(ROBOT), NavStatus(stamp=end, goal_id=goal_id, state=NavState.SUCCEEDED))
            step = round(self.now * 100)
            if step % 2 == 0:
                self.bus.publish(keys.pose(ROBOT), RobotPose(stamp=self.now, x=-3.0 + 0.01 * self.now, y=0.5, yaw=0.2))
            if step % 10 == 0:
                self.bus.publish(keys.items(ROBOT), ItemList(stamp=self.now, items=scene(self.now)))
                self.bus.publish(
                    keys.ITEM_HOLDERS, ItemHolders(stamp=self.now, data=[ItemHolder(robot_id=ROBOT, holding_item=False)])
                )
            if self.awaiting is not None and self.now + 1e-9 >= self.awaiting:
                self.bus.publish(keys.CLOCK, Clock(stamp=self.now))


Transitions = list[tuple[float, str, str, str]]
Goals = list[tuple[float, float, str]]


async def connected(bus: Bus, world_bus: Bus) -> None:
    """Wait until the lock-step world reaches the controller's inputs, the controller the world's
    queryables and the world the controller's acks and transitions."""
    for rel in (keys.CLOCK, keys.items(ROBOT), keys.pose(ROBOT), keys.ITEM_HOLDERS, keys.nav_status(ROBOT)):
        await wait_matching(world_bus, rel)
    for rel in (keys.nav_goal(ROBOT), keys.nav_cancel(ROBOT), keys.SVC_ITEM_ASSESSMENT, keys.SVC_RANDOM_GOAL):
        await wait_queryable(bus, rel)
    for rel in (keys.pace(PARTICIPANT), keys.state(ROBOT)):
        await wait_matching(bus, rel)


async def run_scenario(bus: Bus, world_bus: Bus, wake_period: float, sim_seconds: float) -> tuple[Transitions, Goals]:
    world_ = LockStepWorld(world_bus)
    states: list[FsmState] = []
    sub = world_bus.latest(keys.state(ROBOT), FsmState)
    sub.on_update.append(lambda env: states.append(env.msg))
    settings = ControllerSettings(robot=ROBOT, strategy="seed", query_timeout=2.0, goal_timeout=2.0, wake_period=wake_period)
    controller = Controller(bus, settings)
    await connected(bus, world_bus)
    stop = asyncio.Event()
    task = asyncio.create_task(controller.run(stop))
    try:
        await asyncio.wait_for(world_.run(sim_seconds), 120)
        await world_._await_ack(round(world_.now + 0.01, 6))  # the last wake-up's ticks are done
        await asyncio.sleep(0.3)
    finally:
        stop.set()
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        sub.close()
        world_.close()
    transitions = [(round(s.stamp, 6), s.previous or "", s.state, s.reason) for s in states if s.previous is not None]
    return transitions, world_.goals


class TestWakeUps:
    async def test_decisions_equal_those_of_a_wake_up_per_tick(self, bus: Bus, bus2: Bus) -> None:
        """Waking at 20 Hz and running the ticks due gives the same transitions, at the same tick
        stamps, and the same goals as waking at every 100 Hz tick."""
        every_tick, goals_every = await run_scenario(bus, bus2, 0.01, 9.0)
        batched, goals_batched = await run_scenario(bus, bus2, 0.05, 9.0)
        assert len(every_tick) >= 8, every_tick  # the scenario exercises assessing, fetching and searching
        assert {state for _, _, state, _ in every_tick} >= {"FIND_NEAREST_ITEM", "NAVIGATING", "SET_SEARCH"}
        assert batched == every_tick
        assert goals_batched == goals_every
