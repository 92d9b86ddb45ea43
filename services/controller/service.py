"""The controller's bus plumbing: inputs into snapshots, a strategy's actions onto the bus.

The strategy steps at 100 Hz of sim time (a tick every `period`), and each tick's Snapshot holds
the newest detections, pose, item holders and declared extras *stamped at or before that tick*,
plus the events completed since the previous tick. The loop does not wake for every tick: it is a
paced Clock participant that sleeps until the next multiple of `wake_period` (the navigation's
20 Hz), then runs every tick due up to the present sim time in order. Inputs are chosen by their
stamps, not by when they arrived, so a tick decides exactly as a loop woken at its own stamp
would, and the simulator publishes (and every process receives) one clock sample per wake-up
instead of one per tick. Queries and goal requests are awaited within their tick: they take
milliseconds, and because the controller has not yet acked its next wake-up the simulator cannot
run ahead meanwhile. A query that fails becomes an error event for the strategy to retry or fall
back on.
"""

from __future__ import annotations

import asyncio
import logging
import uuid
from dataclasses import dataclass

from pydantic import BaseModel

from bus_schema import keys
from bus_schema.bus import Bus, Inbox, QueryError, QueryTimeout
from bus_schema.clock import Clock, grid_at_or_after
from bus_schema.messages import (
    FsmState,
    ItemAssessmentReply,
    ItemHolders,
    ItemList,
    RandomGoalReply,
    RobotPose,
)
from bus_schema.stamped import STRICT, StampedHistory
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

MAX_BACKLOG = 0.5  # [sim s] a wake-up further behind than this runs one tick at the present


@dataclass(frozen=True)
class ControllerSettings:
    """robot / robots: id and fleet size; strategy: registered name; return_time: sim time [s]
    after which robots go home; nav_timeout: cancel a goal after [s]; period: FSM step [s];
    query_timeout / goal_timeout: wall time [s] to wait for a service / navigator answer;
    state_period: FsmState heartbeat [s]; wake_period: the loop wakes at multiples of this [s]
    and runs the ticks due since (one wake-up per navigation tick); tuning: the strategies'
    parameter dataclasses from the params file (`StrategyContext.tuning`; empty: their defaults)."""

    robot: str
    robots: int = 1
    strategy: str = "fleet"  # as `auro up`
    return_time: float = 300.0
    nav_timeout: float = 30.0
    period: float = 0.01
    query_timeout: float = 1.0
    goal_timeout: float = 2.0
    state_period: float = 1.0
    wake_period: float = 0.05
    tuning: tuple[object, ...] = ()

    @property
    def process(self) -> str:
        return f"controller-{self.robot}"


def build_strategy(settings: ControllerSettings, nonce: str | None = None) -> Strategy:
    """The strategy `settings` names, on a context of its robot, fleet, timing and tuning (goal
    ids carry `nonce`, by default a fresh random one)."""
    ctx = StrategyContext(
        settings.robot,
        robots=settings.robots,
        nonce=uuid.uuid4().hex[:6] if nonce is None else nonce,
        return_time=settings.return_time,
        nav_timeout=settings.nav_timeout,
        tuning=settings.tuning,
    )
    return load_strategy(settings.strategy)(ctx)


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
        # It follows: the simulator reads none of its outputs (goals go to the nav planner), and
        # each tick reads its inputs stamped at or before it (`snapshot`).
        self.clock = Clock(bus, participant=settings.process, follows=True)
        # Inputs are read only at ticks: they wait in one inbox (no wake-up per sample) that
        # each tick drains first.
        self.inbox_raw = Inbox()
        self.items = StampedHistory(bus.latest(keys.items(robot), ItemList, inbox=self.inbox_raw))
        self.pose = StampedHistory(bus.latest(keys.pose(robot), RobotPose, inbox=self.inbox_raw))
        self.holders = StampedHistory(bus.latest(keys.ITEM_HOLDERS, ItemHolders, inbox=self.inbox_raw))
        self.nav = NavClient(bus, robot, goal_timeout=settings.goal_timeout, inbox=self.inbox_raw)
        self.strategy = build_strategy(settings) if strategy is None else strategy
        self.extras: dict[str, StampedHistory[BaseModel]] = {
            name: StampedHistory(bus.latest(key, msg_type, inbox=self.inbox_raw), strict=keys.tick_output(key))
            for name, (key, msg_type) in type(self.strategy).extra_inputs.items()
        }
        self.goal_id: str | None = None  # the newest goal sent, for its feedback
        self.inbox: list[Event] = []
        self.goals_sent = 0
        self.transitions = 0
        self._next_heartbeat = 0.0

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
        """The inputs of the tick at sim time `now` [s]: the newest of each stamped at or before it."""
        self.inbox_raw.drain()
        # The navigator ticks at the same stamps: its outputs count from the tick after theirs.
        for status in self.nav.poll(until=now - STRICT):
            if status.state in TERMINAL:
                self.inbox.append(NavResult(status.goal_id, status.state, status.reason, status.detail))
        events, self.inbox = tuple(self.inbox), []
        return Snapshot(
            now=now,
            pose=self.pose.at(now),
            items=self.items.at(now),
            holding=holding_of(self.holders.at(now), self.settings.robot),
            feedback=self.nav.feedback(self.goal_id, until=now - STRICT) if self.goal_id else None,
            events=events,
            extras={name: sub.by_key_at(now) for name, sub in self.extras.items()},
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
                    # Stamped with the clock this loop woke at (its ticks may run behind it).
                    response = await self.nav.send_goal(goal.model_copy(update={"stamp": self.clock.now}))
                    self.inbox.append(GoalResponse(goal.goal_id, response.accepted, response.reason))
                except QueryTimeout as exc:
                    log.warning("navigation goal unanswered: %s", exc)
                    self.inbox.append(GoalResponse(goal.goal_id, accepted=False, reason=exc.code, timed_out=True))
                except QueryError as exc:
                    log.warning("navigation goal failed: %s", exc)
                    self.inbox.append(GoalResponse(goal.goal_id, accepted=False, reason=f"{exc.code}: {exc.detail}"[:256]))
            case CancelGoal(goal_id=goal_id):
                try:
                    answer = await self.nav.cancel(goal_id, stamp=self.clock.now)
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

    async def tick(self, now: float) -> None:
        """One step of the strategy at sim time `now` [s], its actions carried out."""
        for action in self.strategy.step(self.snapshot(now)):
            await self.execute(now, action)
        if now >= self._next_heartbeat:
            self._publish_state(now)
            self._next_heartbeat = now + self.settings.state_period

    async def run(self, stop: asyncio.Event) -> None:
        s = self.settings
        start = await self.clock.wait_started()
        log.info("%s running strategy %s from sim time %.2f s", s.process, self.strategy.name, start)
        self._publish_state(start, reason="started")
        self._next_heartbeat = start + s.state_period
        tick = start
        while not stop.is_set():
            now = self.clock.now
            if now - tick > MAX_BACKLOG:  # the clock jumped (a stall was skipped): no replay
                tick = now
            while tick <= now + 1e-9 and not stop.is_set():
                await self.tick(tick)
                tick = round(tick + s.period, 9)
            await self.clock.sleep_until(grid_at_or_after(tick, s.wake_period))


async def run(bus: Bus, settings: ControllerSettings, stop: asyncio.Event) -> None:
    """Drive `settings.robot` with its strategy until `stop` is set (every service's shape)."""
    await Controller(bus, settings).run(stop)
