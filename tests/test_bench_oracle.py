"""The oracle strategy's choice logic (value per unit time, deterministic claim-free assignment,
switching) and its FSM on hand-made ground truth, without a bus."""

from __future__ import annotations

import math

import pytest

from bus_schema import world
from bus_schema.messages import Colour, ItemTruth, MissionInfo, NavState, RobotTruth, SimTruth
from services.controller import oracle
from services.controller.oracle import Choice, OracleParams, OracleStrategy, PlannedTravel, assign, should_switch
from services.controller.strategy import GoalResponse, NavResult, SendGoal, Snapshot, StrategyContext, Transition, load_strategy

PARAMS = OracleParams()
VALUE = {Colour.RED: 5, Colour.GREEN: 10, Colour.BLUE: 15}


def robot(n: int, x: float, y: float, yaw: float = 0.0, holding: int | None = None) -> RobotTruth:
    return RobotTruth(robot_id=f"robot{n}", x=x, y=y, yaw=yaw, holding=holding)


def item(i: int, colour: Colour, x: float, y: float, held_by: str | None = None) -> ItemTruth:
    return ItemTruth(item_id=i, colour=colour, value=VALUE[colour], x=x, y=y, cluster=0, held_by=held_by)


def euclid(r: RobotTruth, goal: tuple[float, float]) -> float:
    return math.hypot(goal[0] - r.x, goal[1] - r.y) / PARAMS.cruise_speed


def home_time(i: ItemTruth) -> float:
    hx, hy = oracle.home_point(i.y, PARAMS)
    return math.hypot(hx - i.x, hy - i.y) / PARAMS.cruise_speed


class TestAssignment:
    def test_prefers_value_per_unit_time(self) -> None:
        """A far blue loses to a near green when green's value per second is higher."""
        items = [item(1, Colour.GREEN, -2.0, 0.0), item(2, Colour.BLUE, 2.5, 0.0)]
        chosen = assign([robot(1, -3.5, 0.0)], items, euclid, home_time, PARAMS)
        assert chosen["robot1"].item_id == 1
        near_blue = [item(1, Colour.GREEN, -2.0, 0.0), item(2, Colour.BLUE, -2.0, 0.5)]
        assert assign([robot(1, -3.5, 0.0)], near_blue, euclid, home_time, PARAMS)["robot1"].item_id == 2

    def test_rate_counts_the_way_home(self) -> None:
        """Of two equal items 1 m either side of the robot, the one nearer home wins."""
        items = [item(1, Colour.RED, 0.0, 1.0), item(2, Colour.RED, -2.0, 1.0)]
        r = robot(1, -1.0, 1.0)
        chosen = assign([r], items, euclid, home_time, PARAMS)["robot1"]
        assert chosen.item_id == 2
        assert chosen.time == pytest.approx(euclid(r, (-2.0, 1.0)) + home_time(items[1]) + PARAMS.pickup_overhead)

    def test_two_robots_never_share_an_item(self) -> None:
        """With one clearly best item, only one robot gets it; the other takes the next best."""
        items = [item(1, Colour.BLUE, -2.0, 0.0), item(2, Colour.RED, 0.0, 2.0), item(3, Colour.RED, 2.0, -2.0)]
        chosen = assign([robot(1, -3.5, 1.0), robot(2, -3.5, -1.0)], items, euclid, home_time, PARAMS)
        assert {c.item_id for c in chosen.values()} == {1, 2} and len(chosen) == 2

    def test_assignment_is_deterministic_whatever_the_order(self) -> None:
        """Every robot computing from the same truth gets the same answer, whatever the list order."""
        robots = [robot(1, -3.5, 2.0), robot(2, -3.5, 0.0), robot(3, -3.5, -2.0)]
        items = [item(i, c, x, y) for i, (c, x, y) in enumerate(
            [(Colour.RED, -1.5, 1.0), (Colour.GREEN, 0.0, -1.5), (Colour.BLUE, 1.5, 2.0), (Colour.RED, -2.0, -2.0)]
        )]  # fmt: skip
        a = assign(robots, items, euclid, home_time, PARAMS)
        b = assign(robots[::-1], items[::-1], euclid, home_time, PARAMS)
        assert a == b and len({c.item_id for c in a.values()}) == 3

    def test_ties_go_to_the_lower_robot_id(self) -> None:
        """Two robots equally placed for one item: robot1 gets it."""
        items = [item(7, Colour.GREEN, -2.0, 0.0)]
        chosen = assign([robot(2, -3.0, -1.0), robot(1, -3.0, 1.0)], items, euclid, home_time, PARAMS)
        assert list(chosen) == ["robot1"]

    def test_skips_held_items_holding_robots_and_exclusions(self) -> None:
        """Held items, robots already holding, and excluded items are never assigned."""
        items = [
            item(1, Colour.BLUE, -2.0, 0.0, held_by="robot2"),
            item(2, Colour.GREEN, -2.0, 1.0),
            item(3, Colour.RED, 0.0, 0.0),
        ]
        robots = [robot(1, -3.5, 0.0), robot(2, -2.0, 0.0, holding=1)]
        chosen = assign(robots, items, euclid, home_time, PARAMS, excluded={"robot1": frozenset({2})})
        assert list(chosen) == ["robot1"] and chosen["robot1"].item_id == 3

    def test_unreachable_items_are_ignored(self) -> None:
        """An item the planner cannot reach (infinite time) is never chosen."""
        items = [item(1, Colour.BLUE, -2.0, 0.0), item(2, Colour.RED, 1.0, 2.0)]

        def blocked(r: RobotTruth, goal: tuple[float, float]) -> float:
            return math.inf if goal == (-2.0, 0.0) else euclid(r, goal)

        assert assign([robot(1, -3.5, 0.0)], items, blocked, home_time, PARAMS)["robot1"].item_id == 2


class TestSwitching:
    def choice(self, item_id: int, rate: float, robot_id: str = "robot1") -> Choice:
        return Choice(robot_id, item_id, 0.0, 0.0, 10, 10 / rate)

    def test_keeps_its_item_against_a_slightly_better_one(self) -> None:
        """Hysteresis: a fresh choice less than switch_ratio better does not make it switch."""
        target, fresh = self.choice(1, 1.0), self.choice(2, 1.1)
        assert not should_switch("robot1", target, fresh, {"robot1": fresh}, gone=False, ratio=1.15)
        assert should_switch("robot1", target, self.choice(2, 1.2), {"robot1": fresh}, gone=False, ratio=1.15)

    def test_switches_when_gone_or_given_to_another(self) -> None:
        """A target that was picked up, or that the shared assignment gives to another robot, is left."""
        target, fresh = self.choice(1, 1.0), self.choice(2, 0.5)
        assert should_switch("robot1", target, fresh, {"robot1": fresh}, gone=True, ratio=1.15)
        other = {"robot1": fresh, "robot2": self.choice(1, 2.0, "robot2")}
        assert should_switch("robot1", target, fresh, other, gone=False, ratio=1.15)


class TestPlannedTravel:
    def test_path_around_an_obstacle_takes_longer_than_straight(self) -> None:
        """The planner's time behind the (1, -1) cube exceeds the straight-line bound, and is finite."""
        travel = PlannedTravel(obstacles=True, params=PARAMS)
        r = robot(1, 0.3, -1.0)
        planned = travel.to_item(r, (1.7, -1.0))
        straight = oracle.straight_time((r.x, r.y, r.yaw), (1.7, -1.0), PARAMS)
        assert math.isfinite(planned) and planned > straight * 1.1

    def test_home_time_is_cached_per_item_position(self) -> None:
        """Home times are computed once per item position and recomputed when it respawns."""
        travel = PlannedTravel(obstacles=True, params=PARAMS)
        a = travel.to_home(item(1, Colour.RED, -2.0, 0.0))
        assert travel.to_home(item(1, Colour.RED, -2.0, 0.0)) == a
        assert travel.to_home(item(1, Colour.RED, 2.0, 0.0)) > a

    def test_home_point_is_inside_the_zone(self) -> None:
        """Home goals lie strictly inside the home zone, off the side walls."""
        for y in (-5.0, 0.0, 5.0):
            x, hy = oracle.home_point(y, PARAMS)
            assert world.in_home_zone(x, hy) and abs(hy) < world.INTERIOR_Y[1] - world.PLANNING_RADIUS


def truth(robots: list[RobotTruth], items: list[ItemTruth], stamp: float = 1.0) -> SimTruth:
    return SimTruth(stamp=stamp, robots=robots, items=items, score=0)


MISSION = MissionInfo(stamp=0.0, robots=1, seed=0, duration=300.0, obstacles=True, camera="fast")


def snap(now: float, t: SimTruth, events: tuple[object, ...] = ()) -> Snapshot:
    return Snapshot(now=now, events=events, extras={"truth": {"sim/truth": t}, "mission": {"sim/mission": MISSION}})  # type: ignore[arg-type]


class TestOracleStrategy:
    def test_is_registered_and_warns(self, caplog: pytest.LogCaptureFixture) -> None:
        """`oracle` loads from the registry, declares ground truth as an input and warns loudly."""
        cls = load_strategy("oracle")
        assert cls is OracleStrategy and "truth" in cls.extra_inputs
        with caplog.at_level("WARNING"):
            s = cls(StrategyContext("robot1"))
        assert "GROUND TRUTH" in caplog.text
        assert any("GROUND TRUTH" in getattr(a, "message", "") for a in s.step(Snapshot(now=0.0)))

    def test_waits_for_truth(self) -> None:
        """Without ground truth it does nothing but warn."""
        s = OracleStrategy(StrategyContext("robot1"))
        s.step(Snapshot(now=0.0))
        assert s.step(Snapshot(now=0.1)) == [] and s.state == "WAITING"

    def test_item_then_home_then_next_item(self) -> None:
        """It sends a tight item goal, turns home on pickup, and chooses again as soon as it delivers."""
        s = OracleStrategy(StrategyContext("robot1"))
        items = [item(1, Colour.GREEN, -2.0, 0.5), item(2, Colour.RED, -2.0, -1.0)]
        actions = s.step(snap(0.0, truth([robot(1, -3.5, 0.0)], items)))
        goal = next(a for a in actions if isinstance(a, SendGoal)).goal
        assert (goal.x, goal.y, goal.behaviour) == (-2.0, 0.5, "ITEM") and goal.xy_tolerance <= 0.06
        assert s.state == "TO_ITEM" and any(isinstance(a, Transition) for a in actions)

        held = [item(1, Colour.GREEN, -2.0, 0.5, held_by="robot1"), items[1]]
        actions = s.step(snap(5.0, truth([robot(1, -2.0, 0.5, holding=1)], held), (GoalResponse(goal.goal_id, True),)))
        home = next(a for a in actions if isinstance(a, SendGoal)).goal
        assert s.state == "TO_HOME" and home.behaviour == "HOME" and world.in_home_zone(home.x, home.y)

        actions = s.step(snap(12.0, truth([robot(1, -3.1, 0.4)], [item(1, Colour.GREEN, -1.5, 1.0), items[1]])))
        nxt = next(a for a in actions if isinstance(a, SendGoal)).goal
        assert s.state == "TO_ITEM" and nxt.behaviour == "ITEM" and s.deliveries == 1

    def test_failed_item_goal_blacklists_it(self) -> None:
        """An aborted item goal makes it choose another item and skip the failed one for a while."""
        s = OracleStrategy(StrategyContext("robot1"))
        items = [item(1, Colour.BLUE, -2.0, 0.0), item(2, Colour.RED, -1.0, 2.0)]
        first = next(a for a in s.step(snap(0.0, truth([robot(1, -3.5, 0.0)], items))) if isinstance(a, SendGoal)).goal
        assert (first.x, first.y) == (-2.0, 0.0)
        actions = s.step(snap(3.0, truth([robot(1, -3.0, 0.0)], items), (NavResult(first.goal_id, NavState.ABORTED),)))
        second = next(a for a in actions if isinstance(a, SendGoal)).goal
        assert (second.x, second.y) == (-1.0, 2.0) and 1 in s.blacklist

    def test_leaves_its_item_when_another_robot_picks_it_up(self) -> None:
        """At the next reassessment, an item now held by someone else is abandoned for another."""
        s = OracleStrategy(StrategyContext("robot1", robots=2))
        items = [item(1, Colour.BLUE, -2.0, 0.0), item(2, Colour.RED, -1.0, 2.0)]
        robots = [robot(1, -3.5, 0.0), robot(2, -3.5, 2.5)]
        s.step(snap(0.0, truth(robots, items)))
        assert s.target is not None and s.target.item_id == 1
        taken = [item(1, Colour.BLUE, -2.0, 0.0, held_by="robot2"), items[1]]
        actions = s.step(snap(2.0, truth([robot(1, -3.0, 0.0), robot(2, -2.0, 0.0, holding=1)], taken)))
        assert any(isinstance(a, SendGoal) for a in actions) and s.target is not None and s.target.item_id == 2

    def test_parks_after_the_return_time(self) -> None:
        """Past the return time a robot that holds nothing parks."""
        s = OracleStrategy(StrategyContext("robot1", return_time=10.0))
        s.step(snap(0.0, truth([robot(1, -3.5, 0.0)], [item(1, Colour.RED, -2.0, 0.0)])))
        s.step(snap(11.0, truth([robot(1, -3.0, 0.0)], [item(1, Colour.RED, -2.0, 0.0)])))
        assert s.state == "PARKED"
