"""Unit tests of the seed controller FSM, driven by snapshots on a fake clock."""

from __future__ import annotations

import math
from collections.abc import Sequence

import pytest

from bus_schema import world
from bus_schema.messages import (
    Colour,
    Item,
    ItemAssessmentReply,
    ItemList,
    NavFeedback,
    NavReason,
    NavState,
    RandomGoalReply,
    RobotPose,
)
from services.controller.geometry import focal_length, home_goal, item_map_position
from services.controller.seed import FALLBACK_WAYPOINTS, SeedStrategy, State
from services.controller.strategy import (
    Action,
    AssessmentResult,
    CancelGoal,
    Event,
    GoalResponse,
    Log,
    NavResult,
    QueryAssessment,
    QueryRandomGoal,
    RandomGoalResult,
    SendGoal,
    Snapshot,
    StrategyContext,
    Transition,
    available_strategies,
    load_strategy,
)

RED = Item(x=40, y=-10, diameter=40, colour=Colour.RED, value=5)
BLUE = Item(x=-20, y=-10, diameter=30, colour=Colour.BLUE, value=15)


class Harness:
    """Drives a SeedStrategy with a fake clock advancing 10 ms per step."""

    def __init__(self, return_time: float = 300.0, nav_timeout: float = 30.0) -> None:
        self.fsm = SeedStrategy(StrategyContext("robot1", nonce="t", return_time=return_time, nav_timeout=nav_timeout))
        self.now = 1.0
        self.pose: RobotPose | None = RobotPose(stamp=1.0, x=-3.5, y=0.0, yaw=0.0)
        self.items: list[Item] = []
        self.holding: bool | None = False
        self.feedback: NavFeedback | None = None

    def step(self, *events: Event, dt: float = 0.01) -> list[Action]:
        self.now += dt
        items = ItemList(stamp=self.now, items=self.items)
        snap = Snapshot(self.now, self.pose, items, self.holding, self.feedback, tuple(events))
        return self.fsm.step(snap)

    @property
    def state(self) -> str:
        return self.fsm.state


def only(actions: Sequence[Action], kind: type) -> list:  # type: ignore[type-arg]
    return [a for a in actions if isinstance(a, kind)]


def transition(actions: Sequence[Action]) -> Transition:
    found = only(actions, Transition)
    assert len(found) == 1, actions
    return found[0]


def drive_to_item_goal(h: Harness) -> SendGoal:
    h.items = [RED]
    query = only(h.step(), QueryAssessment)[0]
    reply = ItemAssessmentReply(found=True, item=RED, distance=1.2, bearing=0.0, value=5)
    send = only(h.step(AssessmentResult(query.request_id, reply=reply)), SendGoal)[0]
    assert h.state == State.NAVIGATING
    return send


class TestGeometry:
    def test_focal_length(self) -> None:
        """f = 320 / tan(FOV / 2)."""
        assert focal_length() == pytest.approx(world.FOCAL_LENGTH)

    def test_item_position_ahead_and_to_the_left(self) -> None:
        """An item in the image centre lies straight ahead; one left of centre lies to the left."""
        assert item_map_position(1.0, 2.0, math.pi / 2, 0, 1.5)[:2] == pytest.approx((1.0, 3.5))
        x, y, theta = item_map_position(0.0, 0.0, 0.0, 100, 2.0)
        assert theta == pytest.approx(math.atan2(100, world.FOCAL_LENGTH))
        assert (x, y) == pytest.approx((2.0 * math.cos(theta), 2.0 * math.sin(theta)))
        assert y > 0

    def test_item_bearing_wraps(self) -> None:
        """The map bearing wraps past pi."""
        _, _, theta = item_map_position(0.0, 0.0, math.pi - 0.05, 200, 1.0)
        assert -math.pi < theta < 0

    def test_home_goal_clamps_y(self) -> None:
        """The home goal keeps the robot's y within the zone and off the walls."""
        assert home_goal(1.2) == (-3.5, 1.2)
        x, y = home_goal(2.95)
        assert x == -3.5 and y < 2.975 - world.PLANNING_RADIUS
        assert world.in_home_zone(*home_goal(-9.0))


class TestRegistry:
    def test_seed_is_available(self) -> None:
        """The seed strategy is registered and loads."""
        assert "seed" in available_strategies()
        assert load_strategy("seed") is SeedStrategy

    def test_unknown_strategy_is_refused(self) -> None:
        """An unknown name raises KeyError naming the available ones."""
        with pytest.raises(KeyError, match="seed"):
            load_strategy("nonsense")


class TestCheckItems:
    def test_starts_in_check_items(self) -> None:
        """The FSM starts in CHECK_ITEMS."""
        assert Harness().state == State.CHECK_ITEMS

    def test_waits_for_a_pose(self) -> None:
        """Without a pose nothing is requested."""
        h = Harness()
        h.pose = None
        actions = h.step() + h.step()
        assert h.state == State.CHECK_ITEMS
        assert all(isinstance(a, Log) for a in actions)

    def test_holding_goes_home(self) -> None:
        """A robot holding an item transitions to SET_HOME."""
        h = Harness()
        h.holding = True
        t = transition(h.step())
        assert (t.previous, t.state) == ("CHECK_ITEMS", "SET_HOME")
        assert "holding" in t.reason

    def test_items_in_view_query_assessment(self) -> None:
        """Visible items are sent for assessment with previous_value, then FIND_NEAREST_ITEM."""
        h = Harness()
        h.items = [RED, BLUE]
        actions = h.step()
        query = only(actions, QueryAssessment)[0]
        assert query.request.items == [RED, BLUE]
        assert query.request.previous_value == 0
        assert h.state == State.FIND_NEAREST_ITEM

    def test_no_items_request_random_goal(self) -> None:
        """With nothing in view the robot's pose goes to the random goal service, then SET_SEARCH."""
        h = Harness()
        h.pose = RobotPose(stamp=1.0, x=-2.0, y=1.0, yaw=0.3)
        query = only(h.step(), QueryRandomGoal)[0]
        assert (query.request.x, query.request.y, query.request.yaw) == (-2.0, 1.0, 0.3)
        assert query.request.robot_id == "robot1"
        assert h.state == State.SET_SEARCH

    def test_stale_detections_are_ignored(self) -> None:
        """Detections older than a second count as nothing in view."""
        h = Harness()
        h.now = 10.0
        snap = Snapshot(10.0, h.pose, ItemList(stamp=5.0, items=[RED]), False)
        assert only(h.fsm.step(snap), QueryRandomGoal)

    def test_return_time_goes_home_then_parks(self) -> None:
        """After the return time the robot goes home, and parks once inside the home zone."""
        h = Harness(return_time=5.0)
        h.now = 6.0
        h.pose = RobotPose(stamp=6.0, x=0.0, y=0.0, yaw=0.0)
        assert transition(h.step()).state == "SET_HOME"
        h.fsm._state = State.CHECK_ITEMS
        h.pose = RobotPose(stamp=6.0, x=-3.5, y=0.0, yaw=0.0)
        h.items = [RED]
        actions = h.step() + h.step()
        assert h.state == State.CHECK_ITEMS
        assert not only(actions, QueryAssessment) and not only(actions, SendGoal)


class TestFindNearestItem:
    def test_found_item_becomes_a_tight_goal(self) -> None:
        """The assessed item's map position becomes an ITEM goal with a tight tolerance and any heading."""
        h = Harness()
        h.pose = RobotPose(stamp=1.0, x=-2.0, y=0.5, yaw=0.4)
        h.items = [RED]
        query = only(h.step(), QueryAssessment)[0]
        reply = ItemAssessmentReply(found=True, item=RED, distance=1.2, bearing=0.07, value=5)
        actions = h.step(AssessmentResult(query.request_id, reply=reply))
        goal = only(actions, SendGoal)[0].goal
        ex, ey, _ = item_map_position(-2.0, 0.5, 0.4, RED.x, 1.2)
        assert (goal.x, goal.y) == pytest.approx((ex, ey))
        assert goal.yaw is None
        assert 0.04 <= goal.xy_tolerance <= 0.08
        assert goal.behaviour == "ITEM"
        t = transition(actions)
        assert (t.previous, t.state) == ("FIND_NEAREST_ITEM", "NAVIGATING")

    def test_uses_the_pose_the_detections_were_assessed_with(self) -> None:
        """The item goal is computed from the pose at request time."""
        h = Harness()
        h.items = [RED]
        query = only(h.step(), QueryAssessment)[0]
        h.pose = RobotPose(stamp=1.0, x=0.0, y=0.0, yaw=1.0)  # moved since
        reply = ItemAssessmentReply(found=True, item=RED, distance=1.0, bearing=0.0, value=5)
        goal = only(h.step(AssessmentResult(query.request_id, reply=reply)), SendGoal)[0].goal
        assert goal.x == pytest.approx(item_map_position(-3.5, 0.0, 0.0, RED.x, 1.0)[0])

    def test_nothing_viable_searches(self) -> None:
        """found=false leads to a random goal request and SET_SEARCH."""
        h = Harness()
        h.items = [RED]
        query = only(h.step(), QueryAssessment)[0]
        actions = h.step(AssessmentResult(query.request_id, reply=ItemAssessmentReply(found=False)))
        assert only(actions, QueryRandomGoal)
        assert transition(actions).state == "SET_SEARCH"

    def test_waits_for_its_own_reply(self) -> None:
        """A reply to another request is ignored."""
        h = Harness()
        h.items = [RED]
        query = only(h.step(), QueryAssessment)[0]
        reply = ItemAssessmentReply(found=True, item=RED, distance=1.0, bearing=0.0, value=5)
        assert h.step(AssessmentResult(query.request_id + 100, reply=reply)) == []
        assert h.state == State.FIND_NEAREST_ITEM

    def test_failures_retry_with_backoff_then_search(self) -> None:
        """An unanswered assessment is retried after growing delays, then the robot searches."""
        h = Harness()
        h.items = [RED]
        query = only(h.step(), QueryAssessment)[0]
        retry_times = []
        for _ in range(2):
            h.step(AssessmentResult(query.request_id, error="NO_REPLY"))
            start = h.now
            while not (queries := only(h.step(), QueryAssessment)):
                assert h.now - start < 10
            retry_times.append(h.now - start)
            query = queries[0]
        assert retry_times[1] > retry_times[0] > 0.3
        actions = h.step(AssessmentResult(query.request_id, error="NO_REPLY"))
        assert only(actions, QueryRandomGoal)
        t = transition(actions)
        assert t.state == "SET_SEARCH" and "unavailable" in t.reason

    def test_a_lost_result_counts_as_a_failure(self) -> None:
        """No result at all within the result timeout is treated like an error."""
        h = Harness()
        h.items = [RED]
        h.step()
        h.step(dt=6.0)
        assert h.fsm.pending is not None and h.fsm.pending.retry_at is not None


class TestSetHomeAndSearch:
    def test_home_goal(self) -> None:
        """SET_HOME sends x = -3.5 at the robot's y with Nav2's tolerance, then NAVIGATING."""
        h = Harness()
        h.holding = True
        h.pose = RobotPose(stamp=1.0, x=1.0, y=-1.7, yaw=0.0)
        h.step()
        actions = h.step()
        goal = only(actions, SendGoal)[0].goal
        assert (goal.x, goal.y, goal.yaw, goal.xy_tolerance, goal.behaviour) == (-3.5, -1.7, None, 0.25, "HOME")
        assert transition(actions).state == "NAVIGATING"

    def test_search_goal(self) -> None:
        """SET_SEARCH turns the random goal reply into a SEARCH goal with its heading."""
        h = Harness()
        query = only(h.step(), QueryRandomGoal)[0]
        actions = h.step(RandomGoalResult(query.request_id, reply=RandomGoalReply(x=-2.2, y=0.4, yaw=0.3)))
        goal = only(actions, SendGoal)[0].goal
        assert (goal.x, goal.y, goal.yaw, goal.xy_tolerance, goal.behaviour) == (-2.2, 0.4, 0.3, 0.25, "SEARCH")
        assert transition(actions).state == "NAVIGATING"

    def test_search_falls_back_to_a_waypoint(self) -> None:
        """When the random goal service never answers, a built-in waypoint is searched."""
        h = Harness()
        query = only(h.step(), QueryRandomGoal)[0]
        for _ in range(200):
            actions = h.step(RandomGoalResult(query.request_id, error="NO_REPLY"))
            if sends := only(actions, SendGoal):
                break
            for _ in range(1000):
                if queries := only(h.step(), QueryRandomGoal):
                    query = queries[0]
                    break
        goal = sends[0].goal
        assert (goal.x, goal.y) in FALLBACK_WAYPOINTS
        assert h.state == State.NAVIGATING


class TestNavigating:
    def test_success_without_item_checks_items(self) -> None:
        """A reached goal while not holding leads back to CHECK_ITEMS."""
        h = Harness()
        send = drive_to_item_goal(h)
        gid = send.goal.goal_id
        assert h.step(GoalResponse(gid, accepted=True)) == []
        t = transition(h.step(NavResult(gid, NavState.SUCCEEDED)))
        assert (t.previous, t.state) == ("NAVIGATING", "CHECK_ITEMS")

    def test_success_while_holding_goes_home(self) -> None:
        """A reached goal while holding leads to SET_HOME."""
        h = Harness()
        gid = drive_to_item_goal(h).goal.goal_id
        h.holding = True
        t = transition(h.step(GoalResponse(gid, accepted=True), NavResult(gid, NavState.SUCCEEDED)))
        assert t.state == "SET_HOME"

    def test_failed_item_raises_previous_value(self) -> None:
        """An aborted item goal keeps its value as previous_value for the next assessment."""
        h = Harness()
        gid = drive_to_item_goal(h).goal.goal_id
        t = transition(h.step(NavResult(gid, NavState.ABORTED, NavReason.NO_VALID_PATH)))
        assert t.state == "CHECK_ITEMS" and "ABORTED" in t.reason
        assert h.fsm.previous_value == 5
        query = only(h.step(), QueryAssessment)[0]
        assert query.request.previous_value == 5

    def test_success_resets_previous_value(self) -> None:
        """A reached goal clears previous_value."""
        h = Harness()
        h.fsm.previous_value = 10
        query = only(h.step(), QueryRandomGoal)[0]
        send = only(h.step(RandomGoalResult(query.request_id, reply=RandomGoalReply(x=-2.0, y=0.0, yaw=0.0))), SendGoal)[0]
        h.step(NavResult(send.goal.goal_id, NavState.SUCCEEDED))
        assert h.fsm.previous_value == 0

    def test_timeout_cancels_then_checks_items(self) -> None:
        """After the navigation timeout the goal is cancelled; CANCELED leads to CHECK_ITEMS."""
        h = Harness(nav_timeout=30.0)
        gid = drive_to_item_goal(h).goal.goal_id
        h.step(GoalResponse(gid, accepted=True))
        assert not only(h.step(dt=29.0), CancelGoal)
        cancels = only(h.step(dt=1.5), CancelGoal)
        assert cancels == [CancelGoal(gid)]
        assert h.state == State.NAVIGATING
        assert not only(h.step(), CancelGoal)  # asked once
        t = transition(h.step(NavResult(gid, NavState.CANCELED, NavReason.CANCELED)))
        assert t.state == "CHECK_ITEMS"
        assert h.fsm.previous_value == 5

    def test_cancel_without_answer_gives_up(self) -> None:
        """If no final status follows a cancel, the FSM moves on after a grace period."""
        h = Harness()
        drive_to_item_goal(h)
        h.step(dt=31.0)
        assert transition(h.step(dt=6.0)).state == "CHECK_ITEMS"

    def test_refused_goal_backs_off(self) -> None:
        """A refused goal leads to CHECK_ITEMS, which waits before trying again."""
        h = Harness()
        gid = drive_to_item_goal(h).goal.goal_id
        t = transition(h.step(GoalResponse(gid, accepted=False, reason="GOAL_OCCUPIED")))
        assert t.state == "CHECK_ITEMS"
        assert h.step() == []
        h.step(dt=1.0)
        assert h.state != State.CHECK_ITEMS

    def test_unanswered_goal_is_cancelled(self) -> None:
        """A goal whose answer never came is cancelled in case it was accepted."""
        h = Harness()
        gid = drive_to_item_goal(h).goal.goal_id
        actions = h.step(GoalResponse(gid, accepted=False, reason="NO_REPLY", timed_out=True))
        assert CancelGoal(gid) in actions
        assert transition(actions).state == "CHECK_ITEMS"

    def test_other_goals_results_are_ignored(self) -> None:
        """A final status of another goal does not end the current one."""
        h = Harness()
        drive_to_item_goal(h)
        assert h.step(NavResult("robot1-old-1", NavState.SUCCEEDED)) == []
        assert h.state == State.NAVIGATING

    def test_feedback_eta_is_logged(self) -> None:
        """The navigator's estimated time remaining is logged while navigating."""
        h = Harness()
        gid = drive_to_item_goal(h).goal.goal_id
        h.feedback = NavFeedback(
            stamp=h.now, goal_id=gid, distance_remaining=1.1, estimated_time_remaining=4.2,
            navigation_time=1.0, number_of_recoveries=0, x=-3.4, y=0.0, yaw=0.0,
        )  # fmt: skip
        logs = only(h.step(dt=6.0), Log)
        assert any("4.2" in log.message for log in logs)


class TestWholeCycle:
    def test_item_pickup_and_delivery(self) -> None:
        """See an item, fetch it, pick it up, go home, deliver, and check items again."""
        h = Harness()
        gid = drive_to_item_goal(h).goal.goal_id
        h.holding = True
        h.step(NavResult(gid, NavState.SUCCEEDED))
        home = only(h.step(), SendGoal)[0].goal
        assert home.behaviour == "HOME"
        h.holding = False
        states = [t.state for t in only(h.step(NavResult(home.goal_id, NavState.SUCCEEDED)), Transition)]
        assert states == ["CHECK_ITEMS"]
