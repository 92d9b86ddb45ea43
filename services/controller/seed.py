"""The `seed` strategy: the original report's controller FSM, reproduced faithfully.

States (report section II): CHECK_ITEMS decides between going home (holding an item, or past the
return time), assessing the items in view, or asking for a random search goal; FIND_NEAREST_ITEM
turns the assessment into a map goal by camera geometry; SET_HOME sends the home goal (x = -3.5,
the robot's own y); SET_SEARCH sends the random goal; NAVIGATING monitors the goal, logs the
navigator's estimated time remaining, cancels after the navigation timeout (30 s), and on the
final status goes to SET_HOME (succeeded while holding) or CHECK_ITEMS. A failed or cancelled
item goal keeps its value as `previous_value`, so the next assessment only accepts more valuable
items, as the original did. The FSM advances at most one state per step (the report's "in the
next iteration").

Where the report is silent the behaviour is defensive rather than inventive: a query that does
not answer is retried with exponential backoff (sim time) and then falls back to searching (a
built-in waypoint when even the random goal service is down); a rejected or unanswered goal
backs off before CHECK_ITEMS tries again; after the return time the robot parks once inside the
home zone instead of re-sending home goals forever.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from enum import StrEnum

from bus_schema import world
from bus_schema.messages import (
    Item,
    ItemAssessmentRequest,
    NavGoal,
    NavState,
    RandomGoalRequest,
    RobotPose,
)
from services.controller.geometry import home_goal, item_map_position
from services.controller.strategy import (
    Action,
    AssessmentResult,
    CancelGoal,
    CancelResult,
    GoalResponse,
    Log,
    NavResult,
    QueryAssessment,
    QueryRandomGoal,
    RandomGoalResult,
    SendGoal,
    Snapshot,
    Strategy,
    StrategyContext,
    Transition,
)


class State(StrEnum):
    CHECK_ITEMS = "CHECK_ITEMS"
    FIND_NEAREST_ITEM = "FIND_NEAREST_ITEM"
    SET_HOME = "SET_HOME"
    SET_SEARCH = "SET_SEARCH"
    NAVIGATING = "NAVIGATING"


class GoalKind(StrEnum):
    ITEM = "ITEM"
    HOME = "HOME"
    SEARCH = "SEARCH"


@dataclass(frozen=True)
class SeedParams:
    """item_tolerance: xy tolerance of item goals [m] (pickup needs the origin within 0.15 m);
    goal_tolerance: home and search goals, Nav2's default [m]; detection_max_age: detections
    older than this are not used [s]; query_retries: retries of an unanswered query before
    falling back; backoff: first retry delay [s], doubling up to backoff_max [s]; result_timeout:
    how long a query result may take before it counts as lost [s]; cancel_grace: how long to wait
    for the final status after a cancel [s]; feedback_log_period: between ETA log lines [s]."""

    item_tolerance: float = 0.06
    goal_tolerance: float = 0.25
    detection_max_age: float = 1.0
    query_retries: int = 2
    backoff: float = 0.5
    backoff_max: float = 8.0
    result_timeout: float = 5.0
    cancel_grace: float = 5.0
    feedback_log_period: float = 5.0


# Open spots of the arena used as search goals when the random goal service cannot be reached.
FALLBACK_WAYPOINTS: tuple[tuple[float, float], ...] = (
    (-2.0, 0.0), (0.0, 0.0), (0.0, 2.0), (2.0, 0.0), (0.0, -2.0), (-2.0, 2.0), (2.0, 2.0), (2.0, -2.0), (-2.0, -2.0),
)  # fmt: skip

# Goals are kept this far [m] inside the arena interior (an absurd range estimate stays a goal).
_GOAL_MARGIN = 0.1


@dataclass
class _Pending:
    """An outstanding query: which, its id, when sent [s], attempt number, and what it was based on."""

    kind: str  # "assessment" | "random_goal"
    request_id: int
    sent_at: float
    attempt: int
    pose: RobotPose
    items: tuple[Item, ...] = ()
    retry_at: float | None = None


@dataclass
class _ActiveGoal:
    goal: NavGoal
    kind: GoalKind
    sent_at: float  # sim time [s]
    value: int = 0  # item value of an ITEM goal
    accepted: bool = False
    cancel_requested_at: float | None = None


def _clamp_to_arena(x: float, y: float) -> tuple[float, float]:
    (x0, x1), (y0, y1) = world.INTERIOR_X, world.INTERIOR_Y
    return min(max(x, x0 + _GOAL_MARGIN), x1 - _GOAL_MARGIN), min(max(y, y0 + _GOAL_MARGIN), y1 - _GOAL_MARGIN)


class SeedStrategy(Strategy):
    """The report's FSM for one robot."""

    name = "seed"

    def __init__(self, ctx: StrategyContext, params: SeedParams | None = None) -> None:
        super().__init__(ctx)
        self.params = params or ctx.tuned(SeedParams)
        self._state = State.CHECK_ITEMS
        self.previous_value = 0  # value of the last failed item goal; 0 when none
        self.goal: _ActiveGoal | None = None
        self.pending: _Pending | None = None
        self.retry_at = 0.0  # CHECK_ITEMS does nothing before this sim time [s]
        self.nav_failures = 0  # consecutive goals refused or unanswered
        self.parked = False
        self._last_feedback_log = -math.inf
        self._fallback_index = 0
        self._waiting_logged = False

    @property
    def state(self) -> str:
        return self._state.value

    # --- helpers ---------------------------------------------------------------------------

    def _go(self, new: State, reason: str, actions: list[Action]) -> None:
        actions.append(Transition(self._state.value, new.value, reason))
        self._state = new

    def _backoff(self, attempt: int) -> float:
        return float(min(self.params.backoff * 2 ** max(attempt - 1, 0), self.params.backoff_max))

    def _fresh_items(self, snap: Snapshot) -> tuple[Item, ...]:
        if snap.items is None or snap.now - snap.items.stamp > self.params.detection_max_age:
            return ()
        return tuple(snap.items.items)

    def _query_assessment(self, snap: Snapshot, pose: RobotPose, items: tuple[Item, ...], attempt: int) -> Action:
        rid = self.ctx.new_request_id()
        self.pending = _Pending("assessment", rid, snap.now, attempt, pose, items)
        request = ItemAssessmentRequest(items=list(items), previous_value=self.previous_value)
        return QueryAssessment(rid, request)

    def _query_random_goal(self, snap: Snapshot, pose: RobotPose, attempt: int) -> Action:
        rid = self.ctx.new_request_id()
        self.pending = _Pending("random_goal", rid, snap.now, attempt, pose)
        return QueryRandomGoal(rid, RandomGoalRequest(robot_id=self.ctx.robot, x=pose.x, y=pose.y, yaw=pose.yaw))

    def _send(self, snap: Snapshot, kind: GoalKind, x: float, y: float, *, yaw: float | None, value: int = 0) -> Action:
        x, y = _clamp_to_arena(x, y)
        tolerance = self.params.item_tolerance if kind is GoalKind.ITEM else self.params.goal_tolerance
        goal = NavGoal(
            goal_id=self.ctx.new_goal_id(kind.value), x=x, y=y, yaw=yaw, xy_tolerance=tolerance, behaviour=kind.value
        )
        self.goal = _ActiveGoal(goal, kind, snap.now, value)
        self.pending = None
        self._last_feedback_log = snap.now
        return SendGoal(goal)

    def _result(
        self, snap: Snapshot, kind: type[AssessmentResult] | type[RandomGoalResult]
    ) -> AssessmentResult | RandomGoalResult | None:
        if self.pending is None:
            return None
        for event in snap.events:
            if isinstance(event, kind) and event.request_id == self.pending.request_id:
                return event
        if self.pending.retry_at is None and snap.now - self.pending.sent_at > self.params.result_timeout:
            return kind(self.pending.request_id, error="NO_RESULT")
        return None

    # --- the FSM ---------------------------------------------------------------------------

    def step(self, snap: Snapshot) -> list[Action]:
        actions: list[Action] = []
        match self._state:
            case State.CHECK_ITEMS:
                self._check_items(snap, actions)
            case State.FIND_NEAREST_ITEM:
                self._find_nearest_item(snap, actions)
            case State.SET_HOME:
                self._set_home(snap, actions)
            case State.SET_SEARCH:
                self._set_search(snap, actions)
            case State.NAVIGATING:
                self._navigating(snap, actions)
        return actions

    def _check_items(self, snap: Snapshot, actions: list[Action]) -> None:
        if snap.now < self.retry_at:
            return
        pose = snap.pose
        if pose is None:
            if not self._waiting_logged:
                actions.append(Log("waiting for the robot's pose"))
                self._waiting_logged = True
            return
        if snap.holding:
            self._go(State.SET_HOME, "holding an item", actions)
            return
        if snap.now >= self.ctx.return_time:
            if world.in_home_zone(pose.x, pose.y):
                if not self.parked:
                    self.parked = True
                    actions.append(Log(f"return time {self.ctx.return_time:g} s passed: parked at home"))
                return
            self._go(State.SET_HOME, f"return time {self.ctx.return_time:g} s passed", actions)
            return
        self.parked = False
        items = self._fresh_items(snap)
        if items:
            actions.append(self._query_assessment(snap, pose, items, attempt=1))
            self._go(State.FIND_NEAREST_ITEM, f"{len(items)} item(s) in view", actions)
        else:
            actions.append(self._query_random_goal(snap, pose, attempt=1))
            self._go(State.SET_SEARCH, "no items in view", actions)

    def _find_nearest_item(self, snap: Snapshot, actions: list[Action]) -> None:
        pending = self.pending
        if pending is None or pending.kind != "assessment":
            self._go(State.CHECK_ITEMS, "no assessment outstanding", actions)
            return
        if pending.retry_at is not None:
            if snap.now >= pending.retry_at:
                items = self._fresh_items(snap) or pending.items
                actions.append(self._query_assessment(snap, snap.pose or pending.pose, items, pending.attempt + 1))
            return
        result = self._result(snap, AssessmentResult)
        if result is None:
            return
        assert isinstance(result, AssessmentResult)
        if result.error is not None or result.reply is None:
            if pending.attempt <= self.params.query_retries:
                pending.retry_at = snap.now + self._backoff(pending.attempt)
                actions.append(Log(f"item assessment failed ({result.error}); retry {pending.attempt}", logging.WARNING))
                return
            actions.append(self._query_random_goal(snap, snap.pose or pending.pose, attempt=1))
            self._go(State.SET_SEARCH, f"item assessment unavailable ({result.error})", actions)
            return
        reply = result.reply
        if not reply.found or reply.item is None:
            actions.append(self._query_random_goal(snap, snap.pose or pending.pose, attempt=1))
            self._go(State.SET_SEARCH, "no viable item", actions)
            return
        pose = pending.pose
        x, y, _ = item_map_position(pose.x, pose.y, pose.yaw, reply.item.x, reply.distance, f=self.ctx.focal_length)
        actions.append(self._send(snap, GoalKind.ITEM, x, y, yaw=None, value=reply.value))
        self._go(
            State.NAVIGATING,
            f"{reply.item.colour.value} item worth {reply.value} at {reply.distance:.2f} m -> ({x:.2f}, {y:.2f})",
            actions,
        )

    def _set_home(self, snap: Snapshot, actions: list[Action]) -> None:
        if snap.pose is None:
            return
        x, y = home_goal(snap.pose.y)
        actions.append(self._send(snap, GoalKind.HOME, x, y, yaw=None))
        self._go(State.NAVIGATING, f"home goal ({x:.2f}, {y:.2f})", actions)

    def _fallback_waypoint(self, pose: RobotPose) -> tuple[float, float]:
        for _ in range(len(FALLBACK_WAYPOINTS)):
            x, y = FALLBACK_WAYPOINTS[self._fallback_index % len(FALLBACK_WAYPOINTS)]
            self._fallback_index += 1
            if math.hypot(x - pose.x, y - pose.y) > 0.5:
                return x, y
        return FALLBACK_WAYPOINTS[0]

    def _set_search(self, snap: Snapshot, actions: list[Action]) -> None:
        pending = self.pending
        if pending is None or pending.kind != "random_goal":
            self._go(State.CHECK_ITEMS, "no random goal outstanding", actions)
            return
        if pending.retry_at is not None:
            if snap.now >= pending.retry_at:
                actions.append(self._query_random_goal(snap, snap.pose or pending.pose, pending.attempt + 1))
            return
        result = self._result(snap, RandomGoalResult)
        if result is None:
            return
        assert isinstance(result, RandomGoalResult)
        if result.error is not None or result.reply is None:
            if pending.attempt <= self.params.query_retries:
                pending.retry_at = snap.now + self._backoff(pending.attempt)
                actions.append(Log(f"random goal failed ({result.error}); retry {pending.attempt}", logging.WARNING))
                return
            pose = snap.pose or pending.pose
            x, y = self._fallback_waypoint(pose)
            actions.append(self._send(snap, GoalKind.SEARCH, x, y, yaw=None))
            self._go(State.NAVIGATING, f"random goal unavailable ({result.error}): waypoint ({x:.2f}, {y:.2f})", actions)
            return
        reply = result.reply
        actions.append(self._send(snap, GoalKind.SEARCH, reply.x, reply.y, yaw=reply.yaw))
        self._go(State.NAVIGATING, f"search goal ({reply.x:.2f}, {reply.y:.2f})", actions)

    def _navigating(self, snap: Snapshot, actions: list[Action]) -> None:
        active = self.goal
        if active is None:
            self._go(State.CHECK_ITEMS, "no goal in flight", actions)
            return
        goal_id = active.goal.goal_id
        for event in snap.events:
            if isinstance(event, GoalResponse) and event.goal_id == goal_id:
                if event.accepted:
                    active.accepted = True
                    self.nav_failures = 0
                    continue
                self.nav_failures += 1
                self.retry_at = snap.now + self._backoff(self.nav_failures)
                if event.timed_out:
                    actions.append(CancelGoal(goal_id))  # it may have been accepted with the answer lost
                self._fail(active, f"goal refused: {event.reason or 'no reason'}", actions)
                return
            if isinstance(event, NavResult) and event.goal_id == goal_id:
                self._finish(snap, active, event, actions)
                return
            if isinstance(event, CancelResult) and event.goal_id == goal_id and not event.canceled:
                actions.append(Log(f"cancel of {goal_id} refused: {event.reason}", logging.WARNING))
        if active.cancel_requested_at is not None:
            if snap.now - active.cancel_requested_at > self.params.cancel_grace:
                self._fail(active, "no final status after cancel", actions)
            return
        if snap.now - active.sent_at > self.ctx.nav_timeout:
            active.cancel_requested_at = snap.now
            actions.append(CancelGoal(goal_id))
            actions.append(Log(f"{active.kind.value} goal exceeded {self.ctx.nav_timeout:g} s: cancelling"))
            return
        feedback = snap.feedback
        if (
            feedback is not None
            and feedback.goal_id == goal_id
            and snap.now - self._last_feedback_log >= self.params.feedback_log_period
        ):
            self._last_feedback_log = snap.now
            actions.append(
                Log(
                    f"{active.kind.value} goal: estimated time remaining {feedback.estimated_time_remaining:.1f} s, "
                    f"{feedback.distance_remaining:.2f} m to go",
                )
            )

    def _finish(self, snap: Snapshot, active: _ActiveGoal, result: NavResult, actions: list[Action]) -> None:
        self.goal = None
        elapsed = snap.now - active.sent_at
        if result.state is NavState.SUCCEEDED:
            self.previous_value = 0
            if snap.holding:
                self._go(State.SET_HOME, f"{active.kind.value} goal reached in {elapsed:.1f} s, holding an item", actions)
            else:
                self._go(State.CHECK_ITEMS, f"{active.kind.value} goal reached in {elapsed:.1f} s", actions)
            return
        self.goal = active
        self._fail(active, f"{result.state.value} ({result.reason.value}) after {elapsed:.1f} s", actions)

    def _fail(self, active: _ActiveGoal, why: str, actions: list[Action]) -> None:
        self.goal = None
        if active.kind is GoalKind.ITEM:
            self.previous_value = active.value
        actions.append(Log(f"{active.kind.value} goal {active.goal.goal_id}: {why}", logging.INFO))
        self._go(State.CHECK_ITEMS, f"{active.kind.value} goal {why}", actions)


STRATEGY = SeedStrategy
