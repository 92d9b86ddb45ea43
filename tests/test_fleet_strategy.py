"""Unit tests of the fleet strategy's state machine on a fake clock: claims before chasing,
approach corrected by fresh detections, a missed pickup noticed and searched for, and keep-outs
around cheaper items while holding. The tests that apply to both beliefs run on both: the shared
map (`fleet`: the world model's map and grants) and the ground truth (`oracle`: the same state
machine on sim/truth, grants settled between the robots' FleetStates)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import pytest
from pydantic import BaseModel
from test_fleet_world_model import detect

from bus_schema import keys
from bus_schema.messages import (
    ITEM_VALUES,
    ClusterTruth,
    Colour,
    FleetState,
    ItemHolder,
    ItemHolders,
    ItemList,
    ItemTruth,
    NavPlan,
    NavState,
    RobotPose,
    RobotTruth,
    SimTruth,
    WorldItem,
    WorldItems,
)
from services.controller.fleet import FleetStrategy, State
from services.controller.fleet_plan import Explorer
from services.controller.oracle import OracleStrategy
from services.controller.strategy import Action, Event, GoalResponse, NavResult, Publish, SendGoal, Snapshot, StrategyContext
from services.mapping.fusion import Coverage


@pytest.fixture(scope="module")
def explorer() -> Explorer:
    return Explorer(*Coverage().centres())


BELIEFS = ("shared", "truth")  # the fleet's shared-map belief, the oracle's ground-truth belief


class Harness:
    """Drives a FleetStrategy 10 ms per step with a map the test controls: as the world model's
    map (belief "shared") or as the simulator's ground truth (belief "truth", the oracle)."""

    def __init__(self, explorer: Explorer, belief: str = "shared") -> None:
        ctx = StrategyContext("robot1", robots=2, nonce="t")
        self.truth = belief == "truth"
        self.fleet = OracleStrategy(ctx, explorer=explorer) if self.truth else FleetStrategy(ctx, explorer=explorer)
        self.now = 1.0
        self.pose = (-1.5, 0.0, 0.0)
        self.map: list[WorldItem] = []
        self.holding = False
        self.colour = Colour.BLUE  # of the held item
        self.seen: list[tuple[float, float, Colour]] = []  # true items the camera reports
        self.state: FleetState | None = None  # newest FleetState robot1 published
        self.last: list[Action] = []
        self.plan: NavPlan | None = None  # this robot's plan, as the planner would publish it

    def world(
        self, item_id: int, colour: Colour, x: float, y: float, claimed_by: str | None = None, *, predicted: bool = False
    ) -> None:
        value = {Colour.RED: 5, Colour.GREEN: 10, Colour.BLUE: 15}[colour]
        self.map = [i for i in self.map if i.item_id != item_id] + [
            WorldItem(item_id=item_id, colour=colour, value=value, x=x, y=y, sigma=0.3 if predicted else 0.05,
                      observations=0 if predicted else 3, last_seen=1.0, cluster_x=float(round(x)),
                      cluster_y=float(round(y)), claimed_by=claimed_by, predicted=predicted)
        ]  # fmt: skip

    def grant_wanted(self) -> None:
        """Play the world model: grant whatever robot1 wants and nobody else holds (on the truth,
        the oracle settles its own grants)."""
        if self.state is not None and not self.truth:
            for tid in self.state.want:
                old = next(i for i in self.map if i.item_id == tid)
                if old.claimed_by is None:
                    self.world(tid, old.colour, old.x, old.y, "robot1", predicted=old.predicted)

    def published(self) -> list[FleetState]:
        return [a.message for a in self.last if isinstance(a, Publish) and isinstance(a.message, FleetState)]

    def step(self, *events: Event) -> list[Action]:
        self.now = round(self.now + 0.01, 6)
        x, y, yaw = self.pose
        extras: dict[str, dict[str, BaseModel]] = {
            "world": {"world/items": WorldItems(stamp=self.now, items=self.map)},
            "holders": {"item_holders": ItemHolders(stamp=self.now, data=[
                ItemHolder(robot_id="robot1", holding_item=self.holding, item_colour=self.colour if self.holding else None,
                           item_value=ITEM_VALUES[self.colour] if self.holding else 0)])},
        }  # fmt: skip
        if self.truth:
            del extras["world"]
            extras["truth"] = {"sim/truth": self.sim_truth()}
            extras["fleet"] = {f"{i.claimed_by}/fleet/state": FleetState(
                stamp=self.now, robot_id=i.claimed_by, want=[i.item_id], claimed=[i.item_id], task="PICKUP")
                for i in self.map if i.claimed_by not in (None, "robot1")}  # fmt: skip
        if self.plan is not None:
            extras["plans"] = {keys.nav_plan("robot1"): self.plan}
        frame = ItemList(stamp=self.now, items=detect(self.pose, self.seen)) if self.seen else None
        snap = Snapshot(self.now, RobotPose(stamp=self.now, x=x, y=y, yaw=yaw), frame, self.holding, None, events, extras)
        self.last = self.fleet.step(snap)
        for a in self.published():
            self.state = a
        return self.last

    def sim_truth(self) -> SimTruth:
        """The map as ground truth: each item in a cluster of its own, centred where the map's is."""
        x, y, yaw = self.pose
        return SimTruth(
            stamp=self.now, robots=[RobotTruth(robot_id="robot1", x=x, y=y, yaw=yaw, holding=None)], score=0,
            items=[ItemTruth(item_id=i.item_id, colour=i.colour, value=i.value, x=i.x, y=i.y, cluster=i.item_id)
                   for i in self.map if not i.predicted],
            clusters=[ClusterTruth(index=i.item_id, colour=i.colour, x=i.cluster_x, y=i.cluster_y) for i in self.map],
        )  # fmt: skip

    def until_granted(self, limit: int = 50) -> list[Action]:
        """Step until robot1 approaches (the shared map's grant shows at once; the oracle settles
        its own after claim_settle); the actions of that step."""
        for _ in range(limit):
            self.grant_wanted()
            acts = self.step()
            if self.fleet.state == State.APPROACH.value:
                break
        return acts

    def run(self, steps: int, *first: Event) -> list[Action]:
        out = list(self.step(*first))
        for _ in range(steps - 1):
            self.grant_wanted()
            out += self.step()
        return out


def goals(actions: Sequence[Action]) -> list[SendGoal]:
    return [a for a in actions if isinstance(a, SendGoal)]


@pytest.fixture(params=BELIEFS)
def belief(request: pytest.FixtureRequest) -> str:
    return str(request.param)


class TestClaims:
    def test_chases_only_after_the_grant(self, explorer: Explorer, belief: str) -> None:
        """The robot asks for the item and sends no item goal until its belief grants it."""
        h = Harness(explorer, belief)
        h.world(7, Colour.BLUE, 0.0, 0.0)
        acts = h.step() + h.step()
        assert h.fleet.state == State.CLAIM.value
        assert not [g for g in goals(acts) if g.goal.behaviour == "ITEM"]
        states = [a.message for a in acts if isinstance(a, Publish) and isinstance(a.message, FleetState)]
        assert any(s.want == [7] and s.claimed == [] for s in states)
        acts = h.until_granted()
        assert h.fleet.state == State.APPROACH.value
        (goal,) = goals(acts)
        assert (goal.goal.x, goal.goal.y) == pytest.approx((0.0, 0.0))
        assert any(s.claimed == [7] for s in h.published())

    def test_an_item_claimed_by_another_robot_is_left_alone(self, explorer: Explorer, belief: str) -> None:
        """Another robot's grant takes the item out of this robot's options (on the truth: it
        waits near home rather than explore)."""
        h = Harness(explorer, belief)
        h.world(7, Colour.BLUE, 0.0, 0.0, claimed_by="robot2")
        acts = h.run(5)
        assert h.fleet.state == State.EXPLORE.value
        assert all(g.goal.behaviour == "EXPLORE" for g in goals(acts))


class TestApproach:
    def test_fresh_detections_move_the_goal_onto_the_item(self, explorer: Explorer) -> None:
        """The map says (0, 0), the camera sees the item at (0, 0.2): the goal is re-sent there."""
        h = Harness(explorer)
        h.world(7, Colour.BLUE, 0.0, 0.0)
        h.run(5)
        assert h.fleet.state == State.APPROACH.value
        h.seen = [(0.0, 0.2, Colour.BLUE)]
        acts = h.run(60)
        last = goals(acts)[-1].goal
        assert math.hypot(last.x - 0.0, last.y - 0.2) < 0.04
        assert last.xy_tolerance < 0.15  # ends within pickup range of the origin


class TestMissedPickup:
    def test_arriving_without_the_item_searches_then_gives_up(self, explorer: Explorer, belief: str) -> None:
        """Goal reached, not holding: it sweeps the spot (a step on, then to either side), backs
        off to look again, and after its tries leaves the item."""
        h = Harness(explorer, belief)
        h.world(7, Colour.BLUE, 0.0, 0.0)
        acts = h.run(5) + h.until_granted()
        assert h.fleet.state == State.APPROACH.value
        searched: list[tuple[float, float]] = []
        for _ in range(3 + h.fleet.params.search_tries + 1):
            goal = goals(acts)[-1].goal
            acts = h.run(60, GoalResponse(goal.goal_id, True), NavResult(goal.goal_id, NavState.SUCCEEDED))
            if h.fleet.state != State.SEARCH.value:
                break
            assert goals(acts)[-1].goal.behaviour == "SEARCH"
            searched.append((goals(acts)[-1].goal.x, goals(acts)[-1].goal.y))
        step = h.fleet.params.sweep_step
        assert searched[:3] == [pytest.approx((step, 0.0)), pytest.approx((0.0, step)), pytest.approx((0.0, -step))]
        assert len(searched) == 3 + h.fleet.params.search_tries
        assert all(math.hypot(x, y) > 0.3 for x, y in searched[3:])  # backed off to look
        assert h.fleet.state in {State.EXPLORE.value, State.DECIDE.value}
        assert h.fleet.excluded.get(7, 0.0) > h.now


class TestPredictedRespawn:
    def test_a_respawn_not_in_view_is_looked_for_from_a_second_side_then_left(self, explorer: Explorer) -> None:
        """A predicted respawn is looked for from 1.25 m off its cluster centre, facing it; not seen
        there (two items in line may merge into one dropped blob), from further round the
        cluster; not seen there either, it is left alone for a while."""
        h = Harness(explorer)
        h.pose = (-3.2, -0.9, 0.0)
        h.world(9, Colour.BLUE, -2.0, -1.0, predicted=True)
        acts = h.run(5)
        first = goals(acts)[-1].goal
        assert math.hypot(first.x + 2.0, first.y + 1.0) == pytest.approx(1.25, abs=0.01)
        assert first.yaw == pytest.approx(math.atan2(-1.0 - first.y, -2.0 - first.x), abs=0.01)
        acts = h.run(80, GoalResponse(first.goal_id, True), NavResult(first.goal_id, NavState.SUCCEEDED))
        second = goals(acts)[-1].goal
        assert math.hypot(second.x + 2.0, second.y + 1.0) == pytest.approx(1.25, abs=0.01)
        assert math.hypot(second.x - first.x, second.y - first.y) > 0.6
        acts = h.run(80, GoalResponse(second.goal_id, True), NavResult(second.goal_id, NavState.SUCCEEDED))
        assert h.fleet.excluded.get(9, 0.0) > h.now
        assert h.fleet.state != State.APPROACH.value


class TestProspect:
    def test_with_no_blue_known_it_carries_a_red_into_the_blue_zone_and_swaps_there(self, explorer: Explorer) -> None:
        """Only a red known: robot1 picks it up, explores where blue clusters can lie (x >= 0.4)
        with it, and once a blue shows up in the map goes to swap the red for it."""
        h = Harness(explorer)
        h.pose = (-3.2, 0.0, 0.0)
        h.world(1, Colour.RED, -2.2, 0.3)
        h.run(5)
        assert h.state is not None and h.state.task == "PROSPECT" and h.state.want == [1]
        h.map = []  # picked up: the red is off the map and in the gripper
        h.holding, h.colour = True, Colour.RED
        acts = h.run(30)
        explore = [g.goal for g in goals(acts) if g.goal.behaviour == "EXPLORE"]
        assert explore and all(g.x >= -0.6 for g in explore)
        assert h.fleet.state == State.EXPLORE.value
        h.pose = (0.3, 0.2, 0.0)  # out in the blue zone when a blue shows up
        h.world(7, Colour.BLUE, 1.5, 1.0)
        acts = h.run(150)
        assert h.fleet.state in {State.CLAIM.value, State.APPROACH.value}
        assert h.fleet.want == [7] or (h.fleet.target is not None and h.fleet.target.item_id == 7)


class TestKeepOut:
    def test_a_holding_robot_keeps_out_of_cheaper_items_and_of_newly_seen_ones(self, explorer: Explorer, belief: str) -> None:
        """Holding BLUE, the home goal keeps out of the known RED and GREEN (the arena would swap
        them in) but not of another BLUE; a RED that shows up next to the plan later re-sends the
        goal with it added."""
        h = Harness(explorer, belief)
        h.holding = True
        h.world(1, Colour.RED, -2.5, 0.0)
        h.world(2, Colour.GREEN, -2.0, 0.6)
        h.world(3, Colour.BLUE, -2.2, -0.6)
        acts = h.run(20)  # the pickup seen, it waits (0.1 s) for a map that shows it
        assert h.fleet.state == State.HOME.value
        (home,) = goals(acts)
        assert sorted((k.x, k.y) for k in home.goal.keep_out) == [(-2.5, 0.0), (-2.0, 0.6)]
        assert all(k.radius >= 0.2 for k in home.goal.keep_out)
        h.plan = NavPlan(stamp=h.now, goal_id=home.goal.goal_id, points=[(-1.5 - 0.1 * k, 0.3) for k in range(18)])
        assert not goals(h.run(150))  # the plan passes nothing new
        h.world(4, Colour.RED, -2.9, 0.35)
        (again,) = goals(h.run(150))
        assert (again.goal.x, again.goal.y) == (home.goal.x, home.goal.y)
        assert (-2.9, 0.35) in [(k.x, k.y) for k in again.goal.keep_out]
