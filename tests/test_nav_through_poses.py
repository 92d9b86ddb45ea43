"""NavigateThroughPoses in the pure navigator: waypoints driven through in order, feedback counting
the poses remaining, cancel mid-route and the abort codes of NavigateToPose, closed-loop on the
kinematic unicycle of test_nav_control (no bus); and the nav planner's latched results."""

from __future__ import annotations

import itertools
import math

from test_nav_control import KinematicSim

from bus_schema import world
from bus_schema.bus import Bus
from bus_schema.clock import Clock
from bus_schema.messages import NavReason, NavResultRequest, NavState, NavStatus
from services.nav.costmap import Costmap
from services.nav.geometry import Pose2
from services.nav.navigator import Feedback, GoalSpec, Navigator, StatusEvent, StepResult
from services.nav_planner import service as nav_service

ROUTE = ((-2.5, 1.5), (-1.8, -0.6), (0.0, -2.0))  # around nothing: the obstacles sit at (+-1, +-1)


class RecordingNavigator(Navigator):
    """A Navigator that keeps every feedback it gave and the pose of every tick."""

    def __init__(self) -> None:
        super().__init__(Costmap(world.occupancy_grid()))
        self.feedback: list[Feedback] = []
        self.poses: list[Pose2] = []

    def step(
        self, now: float, pose: Pose2 | None, pose_stamp: float, estop: bool = False, hold: str | None = None
    ) -> StepResult:
        res = super().step(now, pose, pose_stamp, estop, hold)
        if res.feedback is not None:
            self.feedback.append(res.feedback)
        if pose is not None:
            self.poses.append(pose)
        return res


def route(goal_id: str = "r", points: tuple[tuple[float, float], ...] = ROUTE, yaw: float | None = 0.0,
          **kw: float) -> GoalSpec:  # fmt: skip
    *via, (x, y) = points
    return GoalSpec(goal_id, x, y, yaw, via=tuple(via), through_poses=True, **kw)  # type: ignore[arg-type]


def sim_with_recorder() -> tuple[KinematicSim, RecordingNavigator]:
    nav = RecordingNavigator()
    return KinematicSim(nav=nav), nav


def first_within(poses: list[Pose2], point: tuple[float, float], radius: float, start: int = 0) -> int | None:
    return next((i for i in range(start, len(poses)) if math.dist(poses[i][:2], point) <= radius), None)


class TestThroughPoses:
    def test_reaches_each_waypoint_in_order_and_the_last_with_its_heading(self) -> None:
        """The robot passes within tolerance of each waypoint in turn and ends at the last one, facing its yaw."""
        sim, nav = sim_with_recorder()
        assert sim.goal(route(yaw=math.pi / 2))
        final = sim.run(120.0)
        assert final is not None and final.state is NavState.SUCCEEDED, sim.notes
        at = 0
        for point in ROUTE:
            reached = first_within(nav.poses, point, 0.25 + 1e-6, at)
            assert reached is not None, point
            at = reached
        assert math.dist(sim.pose[:2], ROUTE[-1]) < 0.25
        assert abs(sim.pose[2] - math.pi / 2) < 0.25
        assert [n for n in sim.notes if "passed" in n] == ["waypoint 1 of 3 passed", "waypoint 2 of 3 passed"]
        assert sim.min_clearance > 0.05

    def test_feedback_counts_the_poses_remaining_down_and_the_route_distance(self) -> None:
        """Feedback's poses remaining goes 3, 2, 1 and never back up; its distance covers the legs still ahead."""
        sim, nav = sim_with_recorder()
        assert sim.goal(route())
        final = sim.run(120.0)
        assert final is not None and final.state is NavState.SUCCEEDED
        counts = [f.poses_remaining for f in nav.feedback]
        assert sorted(set(counts)) == [1, 2, 3] and counts == sorted(counts, reverse=True)
        # Every feedback covers the rest of the route: at least the straight line through the waypoints left.
        for f in nav.feedback:
            rest = (f.pose[:2], *ROUTE[len(ROUTE) - f.poses_remaining :])
            straight = sum(math.dist(a, b) for a, b in itertools.pairwise(rest))
            assert f.distance_remaining >= straight - 0.3, f
        assert nav.feedback[0].distance_remaining >= 6.0 and nav.feedback[-1].distance_remaining < 0.5

    def test_a_navigate_to_pose_goal_reports_no_poses_remaining(self) -> None:
        """A NavigateToPose goal's feedback keeps poses remaining at 0; a one-pose route counts 1."""
        sim, nav = sim_with_recorder()
        assert sim.goal(GoalSpec("p", -2.5, 0.0, None))
        assert sim.run(60.0) is not None
        assert nav.feedback and {f.poses_remaining for f in nav.feedback} == {0}
        nav.feedback.clear()
        assert sim.goal(route("one", ((-3.0, 1.0),), yaw=None))
        final = sim.run(60.0)
        assert final is not None and final.state is NavState.SUCCEEDED
        assert {f.poses_remaining for f in nav.feedback} == {1}

    def test_cancel_mid_route_stops_the_robot(self) -> None:
        """Canceled after the first waypoint, the route ends CANCELED and the robot stops."""
        sim, nav = sim_with_recorder()
        assert sim.goal(route())
        while not nav.feedback or nav.feedback[-1].poses_remaining > 2:
            assert sim.tick() is None
            assert sim.t < 60.0
        ok, _, events = sim.nav.cancel("r")
        assert ok and [(e.state, e.reason) for e in events] == [(NavState.CANCELED, NavReason.CANCELED)]
        before = sim.pose
        for _ in range(5):
            sim.tick()
        assert sim.pose == before and sim.nav.active is None

    def test_time_limit_aborts_timed_out(self) -> None:
        """A route that cannot be driven within its time limit aborts TIMED_OUT, as NavigateToPose does."""
        sim = KinematicSim()
        assert sim.goal(route(time_limit=4.0))
        final = sim.run(10.0)
        assert final is not None and (final.state, final.reason) == (NavState.ABORTED, NavReason.TIMED_OUT)

    def test_an_unfit_intermediate_waypoint_aborts_goal_occupied(self) -> None:
        """A waypoint just off the cylinder with a tiny tolerance (free, but the robot does not fit)
        aborts the route GOAL_OCCUPIED when its leg is planned."""
        sim = KinematicSim()
        assert sim.goal(route("x", ((1.0, 1.3), (-2.0, 0.0)), xy_tolerance=0.05))
        final = sim.run(1.0)
        assert final is not None and (final.state, final.reason) == (NavState.ABORTED, NavReason.GOAL_OCCUPIED)

    def test_missing_pose_aborts_no_pose(self) -> None:
        """Without a pose the robot stands still and the route aborts NO_POSE after 5 s."""
        sim = KinematicSim(pose_ok=False)
        assert sim.goal(route())
        final = sim.run(10.0)
        assert final is not None and final.reason is NavReason.NO_POSE
        assert sim.pose == (-3.5, 0.0, 0.0)

    def test_a_waypoint_in_an_obstacle_or_off_the_map_is_refused_with_its_number(self) -> None:
        """Each waypoint gets the NavigateToPose refusal checks; the reason names the waypoint."""
        nav = Navigator(Costmap(world.occupancy_grid()))
        inside = nav.refusal(route("a", ((-2.0, 0.0), (1.0, 1.0), (0.0, -2.0)), xy_tolerance=0.05))
        assert inside is not None and inside.startswith("waypoint 2 of 3:") and "obstacle" in inside
        off = nav.refusal(route("b", ((9.0, 0.0), (0.0, -2.0))))
        assert off is not None and off.startswith("waypoint 1 of 2:") and "outside the map" in off
        assert nav.refusal(route("c")) is None
        ok, reason, events = nav.accept(route("d", ((-2.0, 0.0), (1.0, 1.0)), xy_tolerance=0.05), 0.0)
        assert not ok and reason.startswith("waypoint 2 of 2:") and not events


class TestResults:
    async def test_the_last_status_of_each_goal_is_latched_and_the_oldest_forgotten(self, bus: Bus) -> None:
        """nav/result answers a goal's last status, the newest goal's for a null id, and forgets goals past 32."""
        service = nav_service.NavPlannerService(bus, nav_service.NavSettings("robot1", 1, True), Clock(bus))
        assert service.on_result(NavResultRequest()) == nav_service.NavResultReply(goal_id=None, found=False)
        service._publish_statuses([StatusEvent("a", NavState.ACTIVE)])
        service._publish_statuses([StatusEvent("a", NavState.CANCELED, NavReason.PREEMPTED), StatusEvent("b", NavState.ACTIVE)])
        reply = service.on_result(NavResultRequest(goal_id="a"))
        assert reply.found and reply.status is not None and reply.status.reason is NavReason.PREEMPTED
        newest = service.on_result(NavResultRequest())
        assert newest.goal_id == "b" and newest.status is not None and newest.status.state is NavState.ACTIVE
        service._publish_statuses([StatusEvent("b", NavState.SUCCEEDED)])
        reply = service.on_result(NavResultRequest(goal_id=None))
        assert reply.goal_id == "b" and reply.status is not None and reply.status.state is NavState.SUCCEEDED
        assert not service.on_result(NavResultRequest(goal_id="nope")).found
        for i in range(nav_service.RESULTS_KEPT):
            service._publish_statuses([StatusEvent(f"g{i}", NavState.ABORTED, NavReason.NO_POSE)])
        assert not service.on_result(NavResultRequest(goal_id="a")).found
        assert len(service.results) == nav_service.RESULTS_KEPT
        last = service.on_result(NavResultRequest()).status
        assert isinstance(last, NavStatus) and last.goal_id == f"g{nav_service.RESULTS_KEPT - 1}"
