"""The controller service's plumbing on the real test router, with a fake clock, fake sensors and
a fake navigator: transitions are published, goals carry the camera geometry, queries that fail
fall back to searching, and the heartbeat runs."""

from __future__ import annotations

import asyncio
import contextlib

import pytest
from conftest import wait_matching, wait_queryable

from bus_schema import keys, world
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
    RandomGoalReply,
    RandomGoalRequest,
    RobotPose,
)
from services.controller.geometry import item_map_position
from services.controller.service import Controller, ControllerSettings
from services.item_assessment.assess import assess

ROBOT = "robot1"
GREEN = Item(x=60, y=-20, diameter=50, colour=Colour.GREEN, value=10)
POSE_FROM = 0.5  # sim time [s] of the first pose, after five rounds of detections and holders


class World:
    """Fake simulator + navigator: publishes clock, pose, items and holders; every goal succeeds."""

    def __init__(self, bus: Bus, items: list[Item]) -> None:
        self.bus = bus
        self.items = items
        self.goals: list[NavGoal] = []
        self.now = 0.0
        bus.serve(keys.nav_goal(ROBOT), NavGoal, self.on_goal)
        bus.serve(keys.nav_cancel(ROBOT), NavCancel, lambda c: NavCancelResponse(goal_id=c.goal_id, canceled=True))

    def on_goal(self, goal: NavGoal) -> NavGoalResponse:
        self.goals.append(goal)
        self.bus.publish(keys.nav_status(ROBOT), NavStatus(stamp=self.now, goal_id=goal.goal_id, state=NavState.ACTIVE))
        self.bus.publish(keys.nav_status(ROBOT), NavStatus(stamp=self.now, goal_id=goal.goal_id, state=NavState.SUCCEEDED))
        return NavGoalResponse(goal_id=goal.goal_id, accepted=True)

    async def run(self, until: float) -> None:
        while self.now < until:
            self.now = round(self.now + 0.01, 6)
            self.bus.publish(keys.CLOCK, Clock(stamp=self.now))
            if round(self.now * 100) % 10 == 0:
                self.bus.publish(keys.items(ROBOT), ItemList(stamp=self.now, items=self.items))
                holders = ItemHolders(stamp=self.now, data=[ItemHolder(robot_id=ROBOT, holding_item=False)])
                self.bus.publish(keys.ITEM_HOLDERS, holders)
                # The pose starts last: the FSM acts once it has a pose, and zenoh delivers each
                # subscription on its own thread, so a pose sent with the first detections can
                # overtake them and send the robot searching before it has seen the item.
                if self.now >= POSE_FROM:
                    self.bus.publish(keys.pose(ROBOT), RobotPose(stamp=self.now, x=-3.0, y=0.5, yaw=0.2))
            await asyncio.sleep(0.002)


async def connected(bus: Bus, world_bus: Bus, service: str) -> None:
    """Wait until the fake world reaches the controller's inputs, the controller the world's
    queryables and the test's `service`, and the test the controller's transitions."""
    for rel in (keys.CLOCK, keys.items(ROBOT), keys.pose(ROBOT), keys.ITEM_HOLDERS, keys.nav_status(ROBOT)):
        await wait_matching(world_bus, rel)
    for rel in (keys.nav_goal(ROBOT), keys.nav_cancel(ROBOT), service):
        await wait_queryable(bus, rel)
    await wait_matching(bus, keys.state(ROBOT))


async def run_controller(bus: Bus, world_: World, sim_seconds: float, service: str) -> list[FsmState]:
    """Run the controller against `world_` for `sim_seconds`; `service`: the one the test serves."""
    states: list[FsmState] = []
    bus_sub = world_.bus.latest(keys.state(ROBOT), FsmState)
    bus_sub.on_update.append(lambda env: states.append(env.msg))
    controller = Controller(bus, ControllerSettings(robot=ROBOT, strategy="seed", query_timeout=0.3, goal_timeout=1.0))
    await connected(bus, world_.bus, service)
    stop = asyncio.Event()
    task = asyncio.create_task(controller.run(stop))
    try:
        await asyncio.wait_for(world_.run(sim_seconds), 60)
        await asyncio.sleep(0.3)
    finally:
        stop.set()
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
    return states


class TestControllerService:
    async def test_fetches_the_assessed_item(self, bus: Bus, bus2: Bus) -> None:
        """Seen items are assessed, the goal lands at the geometric item position, and transitions are published."""
        fake = World(bus2, [GREEN])
        bus2.serve(keys.SVC_ITEM_ASSESSMENT, ItemAssessmentRequest, assess)
        states = await run_controller(bus, fake, 1.5, keys.SVC_ITEM_ASSESSMENT)
        assert fake.goals, "no goal reached the navigator"
        goal = fake.goals[0]
        distance = world.FOCAL_LENGTH * world.ITEM_DIAMETER / GREEN.diameter
        ex, ey, _ = item_map_position(-3.0, 0.5, 0.2, GREEN.x, distance)
        assert (goal.x, goal.y) == pytest.approx((ex, ey))
        assert goal.behaviour == "ITEM" and goal.yaw is None and goal.xy_tolerance < 0.1
        moves = [(s.previous, s.state) for s in states if s.previous is not None]
        assert moves[:3] == [
            ("CHECK_ITEMS", "FIND_NEAREST_ITEM"),
            ("FIND_NEAREST_ITEM", "NAVIGATING"),
            ("NAVIGATING", "CHECK_ITEMS"),
        ]
        assert any(s.previous is None and s.stamp >= 1.0 for s in states), "no 1 Hz heartbeat"
        assert all(s.strategy == "seed" and s.robot_id == ROBOT for s in states)

    async def test_unanswered_assessment_falls_back_to_search(self, bus: Bus, bus2: Bus) -> None:
        """With no item assessment service the controller retries, then searches via the random goal service."""
        fake = World(bus2, [GREEN])
        bus2.serve(keys.SVC_RANDOM_GOAL, RandomGoalRequest, lambda r: RandomGoalReply(x=r.x + 1.0, y=r.y, yaw=0.0))
        states = await run_controller(bus, fake, 4.0, keys.SVC_RANDOM_GOAL)
        assert fake.goals, [(s.previous, s.state, s.reason) for s in states]
        assert fake.goals[0].behaviour == "SEARCH"
        assert (fake.goals[0].x, fake.goals[0].y) == (-2.0, 0.5)
        assert any("unavailable" in s.reason for s in states)
