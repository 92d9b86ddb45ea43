"""Path follower, collision checker, goal checking and the navigator's state machine, closed-loop
on a kinematic unicycle with lidar scans raycast on the arena grid (no bus)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pytest

from bus_schema import world
from bus_schema.messages import NavReason, NavState
from services.nav.controller import CollisionChecker, ControllerParams, PathFollower, arc, footprint_points, rotate_command
from services.nav.costmap import Costmap
from services.nav.geometry import Pose2, compose, wrap
from services.nav.navigator import GoalSpec, Navigator, NavigatorParams, StatusEvent
from services.nav.raycast import raycast, scan_angles

DT = 0.05
BODY = footprint_points(0.0, 0.02)


def body_clearance(pose: Pose2, shapes: list[world.Shape]) -> float:
    """True distance [m] from the robot's body rectangle to `shapes`."""
    pts = BODY
    c, s = math.cos(pose[2]), math.sin(pose[2])
    wx = pose[0] + c * pts[:, 0] - s * pts[:, 1]
    wy = pose[1] + s * pts[:, 0] + c * pts[:, 1]
    return min(float(np.min(sh.sdf(wx, wy))) for sh in shapes)




@dataclass
class KinematicSim:
    """A unicycle driven by a Navigator at 20 Hz, scanned at 5 Hz; `extra` shapes are obstacles the
    map does not have but the lidar sees."""

    pose: Pose2 = (-3.5, 0.0, 0.0)
    t: float = 0.0
    nav: Navigator = field(default_factory=lambda: Navigator(Costmap(world.occupancy_grid())))
    extra: list[world.Shape] = field(default_factory=list)
    pose_ok: bool = True
    estop: bool = False
    events: list[StatusEvent] = field(default_factory=list)
    min_clearance: float = math.inf
    max_linear: float = 0.0
    recoveries: int = 0
    notes: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.grid = world.occupancy_grid()
        self.angles = scan_angles()
        self.shapes = world.static_shapes(True) + self.extra
        self.blocked = np.asarray(self.grid.data != 0)
        if self.extra:
            gx, gy = world.cell_centres()
            sdf = np.min(np.stack([s.sdf(gx, gy) for s in self.extra]), axis=0)
            self.blocked = self.blocked | (sdf < world.MAP_RESOLUTION / 2)

    def goal(self, spec: GoalSpec) -> bool:
        ok, _, events = self.nav.accept(spec, self.t)
        self.events += events
        return ok

    def tick(self) -> StatusEvent | None:
        k = round(self.t / DT)
        if k % 4 == 0:
            lidar = compose(self.pose, (world.LIDAR_POSITION[0], 0.0, 0.0))
            ranges = raycast(self.grid, lidar, self.angles, step=0.025, blocked=self.blocked)
            self.nav.on_scan(lidar, self.angles, ranges, 0.12, 3.5)
        res = self.nav.step(self.t, self.pose if self.pose_ok else None, self.t if self.pose_ok else -1.0, self.estop)
        self.notes += res.notes
        if res.feedback is not None:
            self.recoveries = res.feedback.number_of_recoveries
        v = max(-world.MAX_LINEAR, min(world.MAX_LINEAR, res.linear))
        w = max(-world.MAX_ANGULAR, min(world.MAX_ANGULAR, res.angular))
        self.max_linear = max(self.max_linear, abs(v))
        x, y, th = arc(self.pose, v, w, np.array([DT]))[0]
        self.pose = (float(x), float(y), wrap(float(th)))
        self.t = round(self.t + DT, 6)
        self.min_clearance = min(self.min_clearance, body_clearance(self.pose, self.shapes))
        final = None
        for e in res.statuses:
            self.events.append(e)
            if e.state is not NavState.ACTIVE:
                final = e
        return final

    def run(self, limit: float = 120.0) -> StatusEvent | None:
        end = self.t + limit
        while self.t < end:
            final = self.tick()
            if final is not None:
                return final
        return None


@pytest.fixture(scope="module")
def open_costmap() -> Costmap:
    return Costmap(world.occupancy_grid())


class TestCollisionChecker:
    def test_open_space_is_free_and_a_wall_is_not(self, open_costmap: Costmap) -> None:
        """The body fits in the open; pushed into the home wall it collides."""
        checker = CollisionChecker(open_costmap)
        assert checker.pose_free((0.0, 0.0, 0.3))
        assert not checker.pose_free((-3.975 + 0.15, 0.0, 0.0))  # the rear is 0.197 m behind the origin

    def test_a_scan_point_inside_the_body_collides(self, open_costmap: Costmap) -> None:
        """A live return inside the body rectangle marks the pose as colliding."""
        checker = CollisionChecker(open_costmap)
        checker.set_scan_points(np.array([[0.05, 0.0]]))
        assert not checker.pose_free((0.0, 0.0, 0.0))
        assert checker.pose_free((-0.3, 0.0, 0.0))

    def test_rotation_in_place_checks_the_swept_rear(self, open_costmap: Costmap) -> None:
        """Facing a wall 0.1 m ahead the robot may stand but not turn (its rear corners swing wide)."""
        checker = CollisionChecker(open_costmap)
        pose = (2.975 - 0.0685 - 0.03, 0.0, 0.0)
        assert checker.pose_free(pose)
        assert not checker.rotation_free((2.975 - 0.20, 0.0, 0.0), math.pi)
        assert checker.rotation_free((0.0, 0.0, 0.0), math.pi)


class TestPathFollower:
    def _follower(self, costmap: Costmap, path: np.ndarray) -> PathFollower:
        follower = PathFollower(CollisionChecker(costmap), ControllerParams())
        follower.set_path(path)
        return follower

    def test_straight_path_runs_at_full_speed(self, open_costmap: Costmap) -> None:
        """On a straight open path the command is the speed limit with no turn."""
        path = np.stack([np.linspace(-2.0, 0.0, 41), np.full(41, 0.0)], -1)
        cmd = self._follower(open_costmap, path).compute((-2.0, 0.0, 0.0), 0.26, 2.0)
        assert cmd.linear == pytest.approx(world.MAX_LINEAR)
        assert abs(cmd.angular) < 1e-6 and not cmd.blocked

    def test_path_behind_rotates_in_place(self, open_costmap: Costmap) -> None:
        """A path starting behind the robot makes it turn on the spot, the short way round."""
        path = np.stack([np.linspace(-2.0, -3.0, 21), np.full(21, 0.1)], -1)
        cmd = self._follower(open_costmap, path).compute((-2.0, 0.0, 0.0), 0.0, 1.0)
        assert cmd.rotating and cmd.linear == 0.0 and cmd.angular > 1.0

    def test_curvature_and_the_goal_slow_the_robot(self, open_costmap: Costmap) -> None:
        """A tight arc and a near goal both regulate the linear speed down."""
        t = np.linspace(0, math.pi / 2, 40)
        bend = np.stack([-1.5 + 0.3 * np.sin(t), 0.3 - 0.3 * np.cos(t)], -1)
        cmd = self._follower(open_costmap, bend).compute((-1.5, 0.0, 0.0), 0.2, 1.0)
        assert 0.0 < cmd.linear < 0.2 and cmd.angular > 0
        short = np.stack([np.linspace(-2.0, -1.9, 3), np.zeros(3)], -1)
        near = self._follower(open_costmap, short).compute((-2.0, 0.0, 0.0), 0.26, 0.1)
        assert near.linear <= 0.13

    def test_an_obstacle_ahead_stops_the_robot(self, open_costmap: Costmap) -> None:
        """A live return 0.25 m ahead on the path makes the command zero and flags it blocked."""
        checker = CollisionChecker(open_costmap)
        checker.set_scan_points(np.array([[-1.75, 0.0], [-1.75, 0.05], [-1.75, -0.05]]))
        follower = PathFollower(checker)
        follower.set_path(np.stack([np.linspace(-2.0, 0.0, 41), np.zeros(41)], -1))
        cmd = follower.compute((-2.0, 0.0, 0.0), 0.26, 2.0)
        assert cmd.blocked and cmd.linear == 0.0 and cmd.angular == 0.0

    def test_rotate_command_turns_towards_the_goal_heading(self, open_costmap: Costmap) -> None:
        """Rotating to a heading picks the short direction and stays within the simulator's limit."""
        checker = CollisionChecker(open_costmap)
        cmd = rotate_command((0.0, 0.0, 3.0), -3.0, ControllerParams(), checker)
        assert 0 < cmd.angular <= world.MAX_ANGULAR


class TestNavigator:
    def test_drives_home_to_far_corner_and_back_with_tight_tolerance(self) -> None:
        """Home -> (2, 2) -> home with yaw: both succeed, within 5 cm, the body never touching anything."""
        sim = KinematicSim()
        assert sim.goal(GoalSpec("out", 2.0, 2.0, None, 0.1))
        final = sim.run()
        assert final is not None and final.state is NavState.SUCCEEDED
        assert math.dist(sim.pose[:2], (2.0, 2.0)) < 0.05
        assert sim.goal(GoalSpec("back", -3.5, 0.0, 0.0, 0.05, 0.1))
        final = sim.run()
        assert final is not None and final.state is NavState.SUCCEEDED
        assert math.dist(sim.pose[:2], (-3.5, 0.0)) < 0.05
        assert abs(wrap(sim.pose[2])) < 0.1
        assert sim.min_clearance > 0.05
        assert sim.max_linear == pytest.approx(world.MAX_LINEAR)

    def test_reaches_an_item_beside_an_obstacle(self) -> None:
        """A goal 0.15 m from the cube's face (inside the inscribed zone) is reached within 0.1 m."""
        sim = KinematicSim()
        assert sim.goal(GoalSpec("item", 1.0, -0.6, None, 0.1))
        final = sim.run()
        assert final is not None and final.state is NavState.SUCCEEDED, sim.notes
        assert math.dist(sim.pose[:2], (1.0, -0.6)) < 0.1
        assert sim.min_clearance > 0.0

    def test_a_new_goal_preempts_the_active_one(self) -> None:
        """Accepting a second goal cancels the first with PREEMPTED and activates the second."""
        sim = KinematicSim()
        sim.goal(GoalSpec("a", 0.0, 0.0, None))
        for _ in range(10):
            sim.tick()
        sim.goal(GoalSpec("b", -3.5, 1.0, None))
        old = sim.events[-2]
        assert (old.goal_id, old.state, old.reason) == ("a", NavState.CANCELED, NavReason.PREEMPTED)
        assert (sim.events[-1].goal_id, sim.events[-1].state) == ("b", NavState.ACTIVE)
        final = sim.run()
        assert final is not None and final.goal_id == "b" and final.state is NavState.SUCCEEDED

    def test_cancel_stops_the_robot(self) -> None:
        """A cancel ends the goal CANCELED and the next commands are zero."""
        sim = KinematicSim()
        sim.goal(GoalSpec("a", 0.0, 0.0, None))
        for _ in range(40):
            sim.tick()
        ok, _, events = sim.nav.cancel(None)
        assert ok and events[0].reason is NavReason.CANCELED
        before = sim.pose
        for _ in range(5):
            sim.tick()
        assert sim.pose == before
        assert not sim.nav.cancel("a")[0]

    def test_goal_off_the_map_is_rejected(self) -> None:
        """Goals off the map, or with no free cell within their tolerance (inside an obstacle or a
        wall), are refused at accept time, so they never preempt the active goal."""
        sim = KinematicSim()
        assert not sim.goal(GoalSpec("far", 9.0, 0.0, None))
        assert not sim.goal(GoalSpec("in_obstacle", 1.0, 1.0, None, 0.05))
        assert not sim.goal(GoalSpec("in_wall", 3.05, 0.0, None, 0.05))
        assert sim.goal(GoalSpec("near_obstacle", 1.0, 1.3, None, 0.05))
        assert sim.goal(GoalSpec("in_obstacle_loose", 1.0, 1.0, None, 0.5))

    def test_goal_inside_an_obstacle_aborts_goal_occupied(self) -> None:
        """A goal just off the cylinder (free, but within the robot's radius of it) with a tiny
        tolerance aborts GOAL_OCCUPIED at once."""
        sim = KinematicSim()
        assert sim.goal(GoalSpec("x", 1.0, 1.3, None, 0.05))
        final = sim.run(1.0)
        assert final is not None and (final.state, final.reason) == (NavState.ABORTED, NavReason.GOAL_OCCUPIED)

    def test_time_limit_aborts_timed_out(self) -> None:
        """A goal that cannot be reached in its time limit aborts TIMED_OUT."""
        sim = KinematicSim()
        sim.goal(GoalSpec("slow", 2.0, 2.0, None, time_limit=3.0))
        final = sim.run(10.0)
        assert final is not None and final.reason is NavReason.TIMED_OUT

    def test_missing_pose_stops_then_aborts_no_pose(self) -> None:
        """Without a pose the robot stands still and the goal aborts NO_POSE after 5 s."""
        sim = KinematicSim(pose_ok=False)
        sim.goal(GoalSpec("a", 0.0, 0.0, None))
        final = sim.run(10.0)
        assert final is not None and final.reason is NavReason.NO_POSE
        assert 5.0 <= sim.t <= 6.0
        assert sim.pose == (-3.5, 0.0, 0.0)

    def test_estop_holds_the_goal_and_resumes(self) -> None:
        """While the e-stop is engaged the robot stands still; after release it reaches the goal."""
        sim = KinematicSim()
        sim.goal(GoalSpec("a", -2.0, 0.0, None))
        for _ in range(20):
            sim.tick()
        sim.estop = True
        held = sim.pose
        for _ in range(300):  # 15 s: longer than the progress window
            assert sim.tick() is None
        assert sim.pose == held
        sim.estop = False
        final = sim.run()
        assert final is not None and final.state is NavState.SUCCEEDED
        assert sim.recoveries == 0

    def test_detours_around_an_unmapped_obstacle(self) -> None:
        """A box on the straight route, seen only by the lidar, is driven around without touching it."""
        box = world.Box(-2.0, 0.0, 0.2, 0.2, 0.0, 0.5, world.WHITE, "box")
        sim = KinematicSim(extra=[box])
        sim.goal(GoalSpec("a", -0.5, 0.0, None, 0.1))
        final = sim.run()
        assert final is not None and final.state is NavState.SUCCEEDED
        assert math.dist(sim.pose[:2], (-0.5, 0.0)) < 0.1
        assert sim.min_clearance > 0.05

    def test_enclosed_goal_fails_to_make_progress_after_bounded_recoveries(self) -> None:
        """A goal walled in by obstacles only the lidar sees ends ABORTED FAILED_TO_MAKE_PROGRESS."""
        walls = [
            world.Box(-2.0, 0.55, 0.6, 0.05, 0.0, 0.5, world.WHITE, "n"),
            world.Box(-2.0, -0.55, 0.6, 0.05, 0.0, 0.5, world.WHITE, "s"),
            world.Box(-2.55, 0.0, 0.05, 0.6, 0.0, 0.5, world.WHITE, "w"),
            world.Box(-1.45, 0.0, 0.05, 0.6, 0.0, 0.5, world.WHITE, "e"),
        ]
        nav = Navigator(Costmap(world.occupancy_grid()), params=NavigatorParams(max_recoveries=3))
        sim = KinematicSim(nav=nav, extra=walls)
        sim.goal(GoalSpec("walled", -2.0, 0.0, None, 0.1))
        final = sim.run(150.0)
        assert final is not None and (final.state, final.reason) == (NavState.ABORTED, NavReason.FAILED_TO_MAKE_PROGRESS)
        assert sim.recoveries == 3
        assert sim.min_clearance > 0.0
