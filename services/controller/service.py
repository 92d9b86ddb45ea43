"""The controller's bus plumbing: inputs into snapshots, a strategy's actions onto the bus.

Each 100 Hz tick of sim time (a paced Clock participant, so the simulator waits for it) builds a
Snapshot of the newest detections, pose and item holders plus the events completed since the
last tick, steps the strategy, and carries out its actions. Queries and goal requests are
awaited within the tick: they take milliseconds, and because the controller has not yet acked the
next tick the simulator cannot run ahead meanwhile, which keeps `--speed max` equivalent to real
time. A query that fails becomes an error event for the strategy to retry or fall back on.
"""

from __future__ import annotations

import asyncio
import logging
import uuid
from dataclasses import dataclass

from pydantic import BaseModel

from bus_schema import keys
from bus_schema.bus import Bus, Latest, QueryError, QueryTimeout
from bus_schema.clock import Clock
from bus_schema.messages import (
    FsmState,
    ItemAssessmentReply,
    ItemHolders,
    ItemList,
    RandomGoalReply,
    RobotPose,
)
from services.controller.strategy import (
    Action,
    AssessmentResult,
    CancelGoal,
    CancelResult,
    Event,
    GoalResponse,
    Log,
    NavResult,
    Publish,
    QueryAssessment,
    QueryRandomGoal,
    RandomGoalResult,
    SendGoal,
    Snapshot,
    Strategy,
    StrategyContext,
    Transition,
    load_strategy,
)
from services.nav_client import TERMINAL, NavClient

log = logging.getLogger("auro.controller")


@dataclass(frozen=True)
class ControllerSettings:
    """robot / robots: id and fleet size; strategy: registered name; return_time: sim time [s]
    after which robots go home; nav_timeout: cancel a goal after [s]; period: FSM step [s];
    query_timeout / goal_timeout: wall time [s] to wait for a service / navigator answer;
    state_period: FsmState heartbeat [s]."""

    robot: str
    robots: int = 1
    strategy: str = "seed"
    return_time: float = 300.0
    nav_timeout: float = 30.0
    period: float = 0.01
    query_timeout: float = 1.0
    goal_timeout: float = 2.0
    state_period: float = 1.0

    @property
    def process(self) -> str:
        return f"controller-{self.robot}"


def holding_of(holders: ItemHolders | None, robot: str) -> bool | None:
    """Whether `robot` holds an item per item_holders; None before any message."""
    if holders is None:
        return None
    return any(h.robot_id == robot and h.holding_item for h in holders.data)


class Controller:
    """One robot's controller: a strategy wired to the bus."""

    def __init__(self, bus: Bus, settings: ControllerSettings, strategy: Strategy | None = None) -> None:
        self.bus = bus
        self.settings = settings
        robot = settings.robot
        self.clock = Clock(bus, participant=settings.process)
        self.items = bus.latest(keys.items(robot), ItemList)
        self.pose = bus.latest(keys.pose(robot), RobotPose)
        self.holders = bus.latest(keys.ITEM_HOLDERS, ItemHolders)
        self.nav = NavClient(bus, robot, goal_timeout=settings.goal_timeout)
        if strategy is None:
            ctx = StrategyContext(
                robot,
                robots=settings.robots,
                nonce=uuid.uuid4().hex[:6],
                return_time=settings.return_time,
                nav_timeout=settings.nav_timeout,
            )
            strategy = load_strategy(settings.strategy)(ctx)
        self.strategy = strategy
        self.extras: dict[str, Latest[BaseModel]] = {
            name: bus.latest(key, msg_type) for name, (key, msg_type) in type(strategy).extra_inputs.items()
        }
        self.goal_id: str | None = None  # the newest goal sent, for its feedback
        self.inbox: list[Event] = []
        self.goals_sent = 0
        self.transitions = 0

    def _publish_state(self, now: float, previous: str | None = None, reason: str = "", state: str | None = None) -> None:
        self.bus.publish(
            keys.state(self.settings.robot),
            FsmState(
                stamp=now,
                robot_id=self.settings.robot,
                state=state or self.strategy.state,
                previous=previous,
                reason=reason[:256],
                strategy=self.strategy.name,
            ),
        )

    def snapshot(self, now: float) -> Snapshot:
        for status in self.nav.poll():
            if status.state in TERMINAL:
                self.inbox.append(NavResult(status.goal_id, status.state, status.reason, status.detail))
        events, self.inbox = tuple(self.inbox), []
        return Snapshot(
            now=now,
            pose=self.pose.value,
            items=self.items.value,
            holding=holding_of(self.holders.value, self.settings.robot),
            feedback=self.nav.feedback(self.goal_id) if self.goal_id else None,
            events=events,
            extras={name: {k: env.msg for k, env in sub.by_key().items()} for name, sub in self.extras.items()},
        )

    async def execute(self, now: float, action: Action) -> None:
        s = self.settings
        match action:
            case QueryAssessment(request_id=rid, request=request):
                try:
                    reply = await self.bus.query(keys.SVC_ITEM_ASSESSMENT, request, ItemAssessmentReply, s.query_timeout)
                    self.inbox.append(AssessmentResult(rid, reply=reply))
                except QueryError as exc:
                    log.warning("item assessment query failed: %s", exc)
                    self.inbox.append(AssessmentResult(rid, error=exc.code))
            case QueryRandomGoal(request_id=rid, request=request):
                try:
                    goal = await self.bus.query(keys.SVC_RANDOM_GOAL, request, RandomGoalReply, s.query_timeout)
                    self.inbox.append(RandomGoalResult(rid, reply=goal))
                except QueryError as exc:
                    log.warning("random goal query failed: %s", exc)
                    self.inbox.append(RandomGoalResult(rid, error=exc.code))
            case SendGoal(goal=goal):
                self.goal_id = goal.goal_id
                self.goals_sent += 1
                try:
                    response = await self.nav.send_goal(goal)
                    self.inbox.append(GoalResponse(goal.goal_id, response.accepted, response.reason))
                except QueryTimeout as exc:
                    log.warning("navigation goal unanswered: %s", exc)
                    self.inbox.append(GoalResponse(goal.goal_id, accepted=False, reason=exc.code, timed_out=True))
                except QueryError as exc:
                    log.warning("navigation goal failed: %s", exc)
                    self.inbox.append(GoalResponse(goal.goal_id, accepted=False, reason=f"{exc.code}: {exc.detail}"[:256]))
            case CancelGoal(goal_id=goal_id):
                try:
                    answer = await self.nav.cancel(goal_id)
                    self.inbox.append(CancelResult(goal_id, answer.canceled, answer.reason))
                except QueryError as exc:
                    log.warning("cancel of %s failed: %s", goal_id, exc)
                    self.inbox.append(CancelResult(goal_id, canceled=False, reason=exc.code))
            case Transition(previous=previous, state=state, reason=reason):
                self.transitions += 1
                log.info("%s -> %s: %s", previous, state, reason)
                self._publish_state(now, previous, reason, state)
            case Log(message=message, level=level):
                log.log(level, "%s", message)
            case Publish(key=key, message=message):
                self.bus.publish(key, message)

    async def run(self, stop: asyncio.Event) -> None:
        s = self.settings
        start = await self.clock.wait_started()
        log.info("%s running strategy %s from sim time %.2f s", s.process, self.strategy.name, start)
        self._publish_state(start, reason="started")
        next_heartbeat = start + s.state_period
        async for now in self.clock.every(s.period):
            if stop.is_set():
                break
            for action in self.strategy.step(self.snapshot(now)):
                await self.execute(now, action)
            if now >= next_heartbeat:
                self._publish_state(now)
                next_heartbeat = now + s.state_period
