"""The `oracle` strategy: an upper bound on what the fleet can score. IT READS GROUND TRUTH.

!!! BENCHMARKS ONLY !!! This strategy subscribes to `sim/truth` (every item's true position and
every robot's true pose), which DESIGN section 4 forbids to robot logic. It exists so that
`auro bench mission --strategy seed,oracle` can express a strategy's score as a fraction of what
a robot with perfect knowledge achieves on the same seeds; it is never a product strategy, and
the controller logs a WARNING when it is loaded.

Choice: for each free robot (not holding), the item maximising value / (time to the item + time
from the item to the home zone), times estimated on the nav planner's own costmap and Dijkstra
planner (path length / cruise speed + turn in place). Coordination needs no claims on the bus:
every oracle robot runs the same deterministic greedy assignment over the same shared truth
(best (robot, item) pair first, ties by robot id then item id), and takes the item assigned to
itself, so two robots never chase the same item. Item goals use a tight tolerance so the pickup
happens; once holding, the robot heads to the nearest point just inside the home zone; once the
item is delivered (holding clears) it chooses again at once, without finishing the home goal.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import ClassVar

from pydantic import BaseModel

from bus_schema import keys, world
from bus_schema.messages import ItemTruth, MissionInfo, NavGoal, NavState, RobotTruth, SimTruth
from services.controller.geometry import normalise_angle
from services.controller.strategy import (
    Action,
    GoalResponse,
    Log,
    NavResult,
    SendGoal,
    Snapshot,
    Strategy,
    StrategyContext,
    Transition,
)
from services.nav.costmap import Costmap
from services.nav.planner import Planner

log = logging.getLogger("auro.controller.oracle")

GROUND_TRUTH_WARNING = (
    "strategy 'oracle' READS GROUND TRUTH (sim/truth): it is an upper bound for benchmarks only, never robot logic"
)


@dataclass(frozen=True)
class OracleParams:
    """cruise_speed: mean speed along a path [m/s] (the navigator's own ETA uses 0.85 * max);
    turn_rate: rotation in place [rad/s]; pickup_overhead: slowing down at an item [s];
    item_tolerance: xy tolerance of item goals [m] (pickup needs 0.15 m); home_x: x of home goals
    [m] (the zone is x < -3.0); home_margin: home goals stay this far off the side walls [m];
    home_tolerance [m]; reassess_period: how often a robot on its way re-runs the assignment [s];
    switch_ratio: a robot leaves an item nobody else is assigned only for a rate this much better;
    candidates: per robot, how many items (by straight-line rate bound) get a planned time;
    blacklist_time: an item whose goal failed is skipped this long [s]; moved: an item further
    than this from where it was chosen has respawned [m]; goal_timeout: a goal taking longer
    than this many times its estimate (and at least nav_timeout) is given up [s]."""

    cruise_speed: float = 0.85 * world.MAX_LINEAR
    turn_rate: float = 1.8
    pickup_overhead: float = 1.0
    item_tolerance: float = 0.05
    home_x: float = -3.3
    home_margin: float = world.PLANNING_RADIUS + 0.15
    home_tolerance: float = 0.1
    reassess_period: float = 1.0
    switch_ratio: float = 1.15
    candidates: int = 8
    blacklist_time: float = 10.0
    moved: float = 0.05
    goal_timeout_factor: float = 2.0


class State(StrEnum):
    WAITING = "WAITING"  # for the first truth and mission info
    CHOOSING = "CHOOSING"
    TO_ITEM = "TO_ITEM"
    TO_HOME = "TO_HOME"
    PARKED = "PARKED"


# --- pure choice logic -------------------------------------------------------------------------


@dataclass(frozen=True)
class Choice:
    robot_id: str
    item_id: int
    x: float  # item position [m]
    y: float
    value: int
    time: float  # estimated time to the item and from it to home [s]

    @property
    def rate(self) -> float:
        """Value per second of sim time [1/s]."""
        return self.value / max(self.time, 1e-6)


TravelTime = Callable[[RobotTruth, tuple[float, float]], float]
"""(robot, goal (x, y) [m]) -> estimated travel time [s] from the robot's pose, inf when unreachable."""


def home_point(y: float, params: OracleParams) -> tuple[float, float]:
    """The home goal nearest an item at height `y` [m]: just inside the zone, off the side walls."""
    low = max(world.HOME_Y[0], world.INTERIOR_Y[0]) + params.home_margin
    high = min(world.HOME_Y[1], world.INTERIOR_Y[1]) - params.home_margin
    return params.home_x, min(max(y, low), high)


def straight_time(start: tuple[float, float, float], goal: tuple[float, float], params: OracleParams) -> float:
    """A lower bound on travel time [s]: straight line at cruise speed plus the initial turn."""
    dx, dy = goal[0] - start[0], goal[1] - start[1]
    turn = abs(normalise_angle(math.atan2(dy, dx) - start[2])) if math.hypot(dx, dy) > 1e-6 else 0.0
    return math.hypot(dx, dy) / params.cruise_speed + turn / params.turn_rate


def assign(
    robots: Sequence[RobotTruth],
    items: Iterable[ItemTruth],
    to_item: TravelTime,
    to_home: Callable[[ItemTruth], float],
    params: OracleParams,
    *,
    excluded: Mapping[str, frozenset[int]] | None = None,
) -> dict[str, Choice]:
    """Greedy best-rate assignment of free items to the free robots of `robots`.

    Deterministic for the same inputs: the pair of highest value / (time to item + time home)
    goes first (ties: lower robot id, then lower item id), both leave the pool, and so on. Only
    each robot's `params.candidates` best items by a straight-line bound are planned exactly.
    `excluded` maps a robot to items it must not take (e.g. after a failed goal).
    """
    free_items = sorted((i for i in items if i.held_by is None), key=lambda i: i.item_id)
    free_robots = sorted((r for r in robots if r.holding is None), key=lambda r: r.robot_id)
    excluded = excluded or {}
    pairs: list[Choice] = []
    for robot in free_robots:
        start = (robot.x, robot.y, robot.yaw)
        skip = excluded.get(robot.robot_id, frozenset())
        pool = [i for i in free_items if i.item_id not in skip]
        home = {i.item_id: to_home(i) for i in pool}

        def bound(item: ItemTruth, start: tuple[float, float, float] = start, home: dict[int, float] = home) -> float:
            t = straight_time(start, (item.x, item.y), params) + home[item.item_id] + params.pickup_overhead
            return item.value / max(t, 1e-6)

        for item in sorted(pool, key=lambda i: (-bound(i), i.item_id))[: params.candidates]:
            t = to_item(robot, (item.x, item.y)) + home[item.item_id] + params.pickup_overhead
            if math.isfinite(t):
                pairs.append(Choice(robot.robot_id, item.item_id, item.x, item.y, item.value, t))
    pairs.sort(key=lambda c: (-c.rate, c.robot_id, c.item_id))
    chosen: dict[str, Choice] = {}
    taken: set[int] = set()
    for choice in pairs:
        if choice.robot_id in chosen or choice.item_id in taken:
            continue
        chosen[choice.robot_id] = choice
        taken.add(choice.item_id)
    return chosen


def should_switch(robot: str, target: Choice, fresh: Choice, chosen: Mapping[str, Choice], *, gone: bool, ratio: float) -> bool:
    """Whether `robot`, on its way to `target`, takes its fresh assignment `fresh` instead: when
    the target is gone (picked up or respawned), when the shared assignment gives the target to
    another robot (that robot computes the same and goes for it), or when `fresh` is clearly
    better (rate above `ratio` times the target's; hysteresis against flip-flopping)."""
    if gone:
        return True
    if any(c.item_id == target.item_id and r != robot for r, c in chosen.items()):
        return True
    return fresh.rate > ratio * target.rate


class PlannedTravel:
    """Travel times on the navigation stack's own costmap and planner (static map).

    `to_item` roots one Dijkstra tree at the robot (plans item -> robot, the graph is undirected),
    so every candidate item of one robot costs a path read-out, not a search; home times are
    cached per item position, since an item only moves when it respawns.
    """

    def __init__(self, obstacles: bool, params: OracleParams) -> None:
        costmap = Costmap(world.occupancy_grid(with_obstacles=obstacles))
        self.params = params
        self._planners: dict[str, Planner] = {}
        self._costmap = costmap
        self._home: dict[tuple[int, float, float], float] = {}

    def warm(self, robots: Iterable[str]) -> PlannedTravel:
        """Build every planner's search graph now (the first plan of each would otherwise)."""
        for name in [*robots, "_home"]:
            self._planner(name).plan((-3.5, 0.0), (-2.0, 0.0), tolerance=0.3)
        return self

    def _planner(self, robot: str) -> Planner:
        if robot not in self._planners:
            self._planners[robot] = Planner(self._costmap)
        return self._planners[robot]

    def to_item(self, robot: RobotTruth, goal: tuple[float, float]) -> float:
        plan = self._planner(robot.robot_id).plan(goal, (robot.x, robot.y), tolerance=0.4)
        if not plan.ok:
            return math.inf
        pts = plan.points[::-1]  # robot first
        k = min(3, len(pts) - 1)
        heading = math.atan2(pts[k, 1] - pts[0, 1], pts[k, 0] - pts[0, 0]) if k > 0 else robot.yaw
        turn = abs(normalise_angle(heading - robot.yaw))
        return plan.length / self.params.cruise_speed + turn / self.params.turn_rate

    def to_home(self, item: ItemTruth) -> float:
        key = (item.item_id, round(item.x, 3), round(item.y, 3))
        if key not in self._home:
            plan = self._planner("_home").plan((item.x, item.y), home_point(item.y, self.params), tolerance=0.3)
            self._home[key] = plan.length / self.params.cruise_speed if plan.ok else math.inf
            if len(self._home) > 4096:  # respawned positions accumulate; start over
                self._home = {key: self._home[key]}
        return self._home[key]


# --- the strategy ----------------------------------------------------------------------------------


class OracleStrategy(Strategy):
    """Ground-truth greedy collector (benchmarks only; see the module docstring)."""

    name = "oracle"
    extra_inputs: ClassVar[Mapping[str, tuple[str, type[BaseModel]]]] = {
        "truth": (keys.SIM_TRUTH, SimTruth),
        "mission": (keys.SIM_MISSION, MissionInfo),
    }

    def __init__(self, ctx: StrategyContext, params: OracleParams | None = None, travel: PlannedTravel | None = None) -> None:
        super().__init__(ctx)
        self.params = params or OracleParams()
        # Built and warmed here, before the clock starts: a first step spent building graphs
        # would hold the paced clock long enough (under load) for the simulator to skip us.
        self.travel = travel or PlannedTravel(True, self.params).warm([f"robot{i + 1}" for i in range(ctx.robots)])
        self._travel_obstacles = True if travel is None else None
        self._state = State.WAITING
        self.target: Choice | None = None
        self.goal: NavGoal | None = None
        self.goal_sent_at = 0.0
        self.goal_budget = math.inf  # [s] a goal taking longer is given up
        self.next_reassess = 0.0
        self.blacklist: dict[int, float] = {}  # item id -> sim time it may be chosen again
        self.deliveries = 0
        self._warned = False
        log.warning(GROUND_TRUTH_WARNING)

    @property
    def state(self) -> str:
        return self._state.value

    # --- helpers -----------------------------------------------------------------------------

    def _go(self, new: State, reason: str, actions: list[Action]) -> None:
        if new is not self._state:
            actions.append(Transition(self._state.value, new.value, reason))
            self._state = new

    def _send(self, now: float, xy: tuple[float, float], *, tolerance: float, tag: str, estimate: float) -> SendGoal:
        x = min(max(xy[0], world.INTERIOR_X[0] + 0.1), world.INTERIOR_X[1] - 0.1)
        y = min(max(xy[1], world.INTERIOR_Y[0] + 0.1), world.INTERIOR_Y[1] - 0.1)
        self.goal = NavGoal(goal_id=self.ctx.new_goal_id(tag), x=x, y=y, xy_tolerance=tolerance, behaviour=tag)
        self.goal_sent_at = now
        self.goal_budget = max(self.ctx.nav_timeout, self.params.goal_timeout_factor * estimate)
        return SendGoal(self.goal)

    @staticmethod
    def _latest(snap: Snapshot, name: str) -> object | None:
        msgs = snap.extras.get(name, {})
        return next(iter(msgs.values()), None) if msgs else None

    def _me(self, truth: SimTruth) -> RobotTruth | None:
        return next((r for r in truth.robots if r.robot_id == self.ctx.robot), None)

    def _excluded(self, now: float) -> dict[str, frozenset[int]]:
        self.blacklist = {i: t for i, t in self.blacklist.items() if t > now}
        return {self.ctx.robot: frozenset(self.blacklist)}

    def _assignment(self, snap: Snapshot, truth: SimTruth) -> dict[str, Choice]:
        """The fleet's assignment; only this robot's blacklist is known, so only it is applied
        (other robots' entries may differ slightly from what they compute themselves)."""
        return assign(
            truth.robots, truth.items, self.travel.to_item, self.travel.to_home, self.params, excluded=self._excluded(snap.now)
        )

    def _go_home(self, snap: Snapshot, me: RobotTruth, reason: str, actions: list[Action]) -> None:
        x, y = home_point(me.y, self.params)
        estimate = straight_time((me.x, me.y, me.yaw), (x, y), self.params)
        actions.append(self._send(snap.now, (x, y), tolerance=self.params.home_tolerance, tag="HOME", estimate=estimate))
        self.target = None
        self._go(State.TO_HOME, reason, actions)

    def _choose(self, snap: Snapshot, truth: SimTruth, me: RobotTruth, actions: list[Action]) -> None:
        choice = self._assignment(snap, truth).get(self.ctx.robot)
        self.next_reassess = snap.now + self.params.reassess_period
        if choice is None:
            self.target = None
            self._go(State.CHOOSING, "no item assigned to this robot", actions)
            return
        self.target = choice
        actions.append(
            self._send(snap.now, (choice.x, choice.y), tolerance=self.params.item_tolerance, tag="ITEM", estimate=choice.time)
        )
        self._go(
            State.TO_ITEM,
            f"item {choice.item_id} worth {choice.value} at ({choice.x:.2f}, {choice.y:.2f}): "
            f"{choice.time:.1f} s there and home, {choice.rate:.2f}/s",
            actions,
        )

    def _goal_events(self, snap: Snapshot) -> tuple[bool, str]:
        """(failed, why) for the current goal from this step's events."""
        if self.goal is None:
            return False, ""
        for event in snap.events:
            if isinstance(event, GoalResponse) and event.goal_id == self.goal.goal_id and not event.accepted:
                return True, f"goal refused: {event.reason or 'no reason'}"
            if isinstance(event, NavResult) and event.goal_id == self.goal.goal_id:
                if event.state is NavState.SUCCEEDED:
                    self.goal = None
                    return False, "reached"
                return True, f"{event.state.value} ({event.reason.value})"
        if snap.now - self.goal_sent_at > self.goal_budget:
            return True, f"no arrival after {snap.now - self.goal_sent_at:.1f} s"
        return False, ""

    # --- the FSM -------------------------------------------------------------------------------

    def step(self, snap: Snapshot) -> list[Action]:
        actions: list[Action] = []
        if not self._warned:
            self._warned = True
            actions.append(Log(GROUND_TRUTH_WARNING, logging.WARNING))
        truth = self._latest(snap, "truth")
        mission = self._latest(snap, "mission")
        if not isinstance(truth, SimTruth) or not isinstance(mission, MissionInfo):
            return actions
        if self._travel_obstacles is not None and self._travel_obstacles != mission.obstacles:
            self.travel = PlannedTravel(mission.obstacles, self.params)
            self._travel_obstacles = mission.obstacles
        me = self._me(truth)
        if me is None:
            return actions
        holding = me.holding is not None
        failed, why = self._goal_events(snap)

        if snap.now >= self.ctx.return_time and self._state is not State.PARKED:
            if holding and self._state is not State.TO_HOME:
                self._go_home(snap, me, "return time: last delivery", actions)
            elif not holding:
                self.goal = None
                self._go(State.PARKED, "return time reached", actions)
            return actions

        match self._state:
            case State.WAITING | State.CHOOSING:
                if holding:
                    self._go_home(snap, me, "holding an item", actions)
                elif snap.now >= self.next_reassess or self._state is State.WAITING:
                    self._choose(snap, truth, me, actions)
            case State.TO_ITEM:
                self._to_item(snap, truth, me, failed, actions)
            case State.TO_HOME:
                if not holding:
                    self.deliveries += 1
                    self._choose(snap, truth, me, actions)
                elif failed or self.goal is None:
                    self._go_home(snap, me, f"home goal {why}; again", actions)
            case State.PARKED:
                pass
        return actions

    def _to_item(self, snap: Snapshot, truth: SimTruth, me: RobotTruth, failed: bool, actions: list[Action]) -> None:
        holding = me.holding is not None
        target = self.target
        if holding:
            self._go_home(snap, me, f"picked up item {me.holding}", actions)
            return
        if target is None:
            self._choose(snap, truth, me, actions)
            return
        if failed or self.goal is None:
            if failed:
                self.blacklist[target.item_id] = snap.now + self.params.blacklist_time
            self._choose(snap, truth, me, actions)
            return
        if snap.now < self.next_reassess:
            return
        item = next((i for i in truth.items if i.item_id == target.item_id), None)
        gone = item is None or item.held_by is not None or math.hypot(item.x - target.x, item.y - target.y) > self.params.moved
        chosen = self._assignment(snap, truth)
        self.next_reassess = snap.now + self.params.reassess_period
        fresh = chosen.get(self.ctx.robot)
        if fresh is None or fresh.item_id == target.item_id:
            return
        if should_switch(self.ctx.robot, target, fresh, chosen, gone=gone, ratio=self.params.switch_ratio):
            self._choose(snap, truth, me, actions)


STRATEGY = OracleStrategy
