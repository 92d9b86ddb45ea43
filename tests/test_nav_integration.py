"""NavigateToPose end to end: the real simulator, pose and nav_planner processes on the real router,
judged by the simulator's ground truth (which robot logic never reads)."""

from __future__ import annotations

import asyncio
import math
import subprocess
import sys
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from conftest import ROOT, stop_group, wait_matching, wait_queryable

from bus_schema import keys, world
from bus_schema.bus import Bus, Envelope, QueryError
from bus_schema.messages import Clock as ClockMsg
from bus_schema.messages import (
    EStop,
    KeepOut,
    NavCancel,
    NavCancelResponse,
    NavFeedback,
    NavGoal,
    NavGoalResponse,
    NavPlan,
    NavReason,
    NavState,
    NavStatus,
    RobotPose,
    SimTruth,
    Twist,
)


@dataclass
class Watch:
    """Ground-truth bookkeeping per robot: closest approach, contacts, pose error."""

    min_clearance: float = math.inf
    collisions: int = 0
    max_pos_error: float = 0.0
    max_yaw_error: float = 0.0
    compared: int = 0
    truths: dict[float, tuple[float, float, float]] = field(default_factory=dict)  # awaiting their pose
    poses: dict[float, RobotPose] = field(default_factory=dict)  # awaiting their truth
    order: deque[float] = field(default_factory=deque)
    pose_order: deque[float] = field(default_factory=deque)

    def compare(self, est: RobotPose, truth: tuple[float, float, float]) -> None:
        self.compared += 1
        self.max_pos_error = max(self.max_pos_error, math.hypot(est.x - truth[0], est.y - truth[1]))
        self.max_yaw_error = max(self.max_yaw_error, abs(math.remainder(est.yaw - truth[2], 2 * math.pi)))


POSE_ERROR = 0.05  # [m] the pose service's bound: goals are reached as the pose measures them

def spawn(args: list[str], env: dict[str, str], log: Path) -> subprocess.Popen[bytes]:
    """Start `python -m args` in its own process group, output to `log`."""
    with log.open("wb") as out:  # the child has its own copy of the descriptor
        return subprocess.Popen([sys.executable, "-m", *args], cwd=ROOT, env=env, start_new_session=True, stdout=out, stderr=out)


class Stack:
    """Simulator + pose + nav_planner for a fleet, started in their own process groups."""

    def __init__(self, bus: Bus, env: dict[str, str], logs: Path, robots: int) -> None:
        self.bus = bus
        self.env = env
        self.logs = logs
        self.robots = robots
        self.ids = world.robot_ids(robots)
        self.procs: list[subprocess.Popen[bytes]] = []
        self.watch = {r: Watch() for r in self.ids}
        self.truth = bus.latest(keys.SIM_TRUTH, SimTruth)
        self.truth.on_update.append(self._on_truth)
        self.status = {r: bus.reliable(keys.nav_status(r), NavStatus) for r in self.ids}
        self.feedback = {r: bus.reliable(keys.nav_feedback(r), NavFeedback) for r in self.ids}
        self.plans = {r: bus.reliable(keys.nav_plan(r), NavPlan) for r in self.ids}
        self.pose = {r: bus.latest(keys.pose(r), RobotPose) for r in self.ids}
        for r in self.ids:
            self.pose[r].on_update.append(self._pose_recorder(r))

    def _pose_recorder(self, robot: str):  # type: ignore[no-untyped-def]
        def record(env: Envelope[RobotPose]) -> None:
            w = self.watch[robot]
            truth = w.truths.pop(env.msg.stamp, None)  # either may arrive first
            if truth is not None:
                w.compare(env.msg, truth)
                return
            w.poses[env.msg.stamp] = env.msg
            w.pose_order.append(env.msg.stamp)
            while len(w.pose_order) > 250:
                w.poses.pop(w.pose_order.popleft(), None)

        return record

    def _on_truth(self, env: Envelope[SimTruth]) -> None:
        for r in env.msg.robots:
            w = self.watch[r.robot_id]
            w.min_clearance = min(w.min_clearance, r.min_clearance)
            w.collisions += int(r.in_collision)
            est = w.poses.pop(env.msg.stamp, None)
            if est is not None:
                w.compare(est, (r.x, r.y, r.yaw))
                continue
            w.truths[env.msg.stamp] = (r.x, r.y, r.yaw)
            w.order.append(env.msg.stamp)
            while len(w.order) > 50:
                w.truths.pop(w.order.popleft(), None)

    def spawn(self, name: str, *args: str) -> None:
        self.procs.append(spawn(list(args), self.env, self.logs / f"{name}.log"))

    async def start(self, *sim_args: str, duration: float = 900.0) -> None:
        n = str(self.robots)
        alive = self.bus.alive(keys.ALL_ALIVE)
        for r in self.ids:
            self.spawn(f"pose-{r}", "services.pose", "--robot", r, "--robots", n)
            self.spawn(f"nav-{r}", "services.nav_planner", "--robot", r, "--robots", n)
        wanted = {keys.alive(f"{s}-{r}") for r in self.ids for s in ("pose", "nav_planner")}
        await alive.wait_for(lambda tokens: wanted <= tokens, 60)
        for r in self.ids:  # a service declares its queryables before its token; the goals need them
            await wait_queryable(self.bus, keys.nav_goal(r))
        self.spawn("simulator", "simulator", "--robots", n, "--seed", "3", "--duration", str(duration), "--speed", "max",
                   "--await-participants", n, *sim_args)  # fmt: skip
        for r in self.ids:
            await self.pose[r].first(60)

    def stop(self) -> list[int]:
        return [stop_group(p) for p in reversed(self.procs)]

    async def goal(self, robot: str, goal: NavGoal) -> NavGoalResponse:
        return await self.bus.query(keys.nav_goal(robot), goal, NavGoalResponse, timeout=5.0)

    async def final(self, robot: str, goal_id: str, timeout: float = 60.0) -> NavStatus:
        """The first non-ACTIVE status of `goal_id`."""
        loop = asyncio.get_running_loop()
        end = loop.time() + timeout
        while True:
            env = await self.status[robot].recv(max(0.1, end - loop.time()))
            if env.msg.goal_id == goal_id and env.msg.state is not NavState.ACTIVE:
                return env.msg

    async def truth_after(self, stamp: float, timeout: float = 30.0) -> SimTruth:
        """The first ground truth at or after sim time `stamp`."""
        while True:
            msg = await self.truth.next(timeout)
            if msg.stamp >= stamp:
                return msg

    def robot_truth(self, truth: SimTruth, robot: str) -> tuple[float, float, float]:
        r = next(r for r in truth.robots if r.robot_id == robot)
        return r.x, r.y, r.yaw


@pytest.fixture
async def stack_factory(bus: Bus, proc_env: dict[str, str], tmp_path: Path):  # type: ignore[no-untyped-def]
    stacks: list[Stack] = []

    def make(robots: int = 1) -> Stack:
        stack = Stack(bus, proc_env, tmp_path, robots)
        stacks.append(stack)
        return stack

    yield make
    for stack in stacks:
        for robot, w in stack.watch.items():  # figures for the report (shown with -s)
            print(f"[nav-figures] {robot}: closest approach {w.min_clearance:.3f} m, contacts {w.collisions}, "
                  f"max pose error {w.max_pos_error:.3f} m / {math.degrees(w.max_yaw_error):.2f} deg over {w.compared} samples")
        codes = stack.stop()
        assert all(c in (0, -15) for c in codes), codes


class TestNavigateToPose:
    async def test_round_trip_to_the_far_corner_without_touching(self, stack_factory) -> None:  # type: ignore[no-untyped-def]
        """Home -> (2, 2) around the obstacles -> home facing +x: both succeed within tolerance, with
        feedback at >= 2 Hz and a published plan, and the body never touches anything."""
        stack: Stack = stack_factory(1)
        await stack.start()
        robot = "robot1"
        for goal_id, (x, y, yaw) in (("out", (2.0, 2.0, None)), ("back", (-3.5, 0.0, 0.0))):
            reply = await stack.goal(robot, NavGoal(goal_id=goal_id, x=x, y=y, yaw=yaw, xy_tolerance=0.1, yaw_tolerance=0.15))
            assert reply.accepted
            final = await stack.final(robot, goal_id)
            assert (final.state, final.reason) == (NavState.SUCCEEDED, NavReason.NONE), final
            tx, ty, tyaw = stack.robot_truth(await stack.truth_after(final.stamp + 0.2), robot)
            assert math.hypot(tx - x, ty - y) < 0.1 + POSE_ERROR
            if yaw is not None:
                assert abs(math.remainder(tyaw - yaw, 2 * math.pi)) < 0.15
            plans = []
            while (env := stack.plans[robot].get_nowait()) is not None:
                plans.append(env.msg)
            assert plans and all(p.goal_id == goal_id for p in plans)
            assert len(plans[0].points) > 20 and plans[-1].points[-1] == pytest.approx((x, y), abs=0.01)
        stamps = []
        while (env := stack.feedback[robot].get_nowait()) is not None:
            stamps.append(env.msg.stamp)
        assert len(stamps) >= 2 * final.stamp * 0.9
        w = stack.watch[robot]
        assert w.collisions == 0 and w.min_clearance > 0.05
        assert w.compared > 100 and w.max_pos_error < 0.05

    async def test_a_keep_out_disc_on_the_way_is_driven_around(self, stack_factory) -> None:  # type: ignore[no-untyped-def]
        """A goal straight ahead with a keep-out disc on the straight line (an item a holding robot
        must not drive over): the plan and the driven path stay out of it, and the goal succeeds."""
        stack: Stack = stack_factory(1)
        await stack.start()
        robot, centre = "robot1", (-2.5, 0.0)
        closest = [math.inf]

        def record(env: Envelope[SimTruth]) -> None:
            x, y, _ = stack.robot_truth(env.msg, robot)
            closest[0] = min(closest[0], math.hypot(x - centre[0], y - centre[1]))

        stack.truth.on_update.append(record)
        goal = NavGoal(goal_id="past", x=-1.5, y=0.0, xy_tolerance=0.1, keep_out=[KeepOut(x=centre[0], y=centre[1], radius=0.24)])
        assert (await stack.goal(robot, goal)).accepted
        final = await stack.final(robot, "past")
        assert final.state is NavState.SUCCEEDED, final
        plans = []
        while (env := stack.plans[robot].get_nowait()) is not None:
            plans.append(env.msg)
        assert plans and min(math.hypot(x - centre[0], y - centre[1]) for x, y in plans[0].points) >= 0.24
        print(f"[nav-figures] keep-out: closest approach of the origin to the disc centre {closest[0]:.3f} m")
        assert 0.15 < closest[0] < math.inf  # never within the arena's pickup / swap radius

    async def test_estop_holds_the_goal_and_cancel_stops_the_robot(self, stack_factory, bus: Bus) -> None:  # type: ignore[no-untyped-def]
        """E-stop freezes the robot with its goal still active; released it drives on; cancel stops it."""
        stack: Stack = stack_factory(1)
        await stack.start()
        robot = "robot1"
        assert (await stack.goal(robot, NavGoal(goal_id="far", x=2.0, y=-2.0))).accepted
        fb = await stack.feedback[robot].recv(30)
        while fb.msg.navigation_time < 3.0:
            fb = await stack.feedback[robot].recv(30)
        bus.publish(keys.ESTOP, EStop(stamp=fb.msg.stamp, engaged=True, source="test"))
        held = await stack.truth_after(fb.msg.stamp + 1.0)
        later = await stack.truth_after(held.stamp + 3.0)
        assert math.dist(stack.robot_truth(held, robot)[:2], stack.robot_truth(later, robot)[:2]) < 0.005
        statuses = [(env.msg.state, env.msg.reason) for env in iter(stack.status[robot].get_nowait, None)]
        assert statuses == [(NavState.ACTIVE, NavReason.NONE), (NavState.ACTIVE, NavReason.ESTOP)]  # paused, not ended
        bus.publish(keys.ESTOP, EStop(stamp=later.stamp, engaged=False, source="test"))
        moving = await stack.truth_after(later.stamp + 2.0)
        assert math.dist(stack.robot_truth(moving, robot)[:2], stack.robot_truth(later, robot)[:2]) > 0.2
        reply = await bus.query(keys.nav_cancel(robot), NavCancel(goal_id=None), NavCancelResponse)
        assert reply.canceled and reply.goal_id == "far"
        final = await stack.final(robot, "far", 10)
        assert (final.state, final.reason) == (NavState.CANCELED, NavReason.CANCELED)
        # Stopped once the wheels have braked: at most 0.26 s from full speed at 1 m/s² (the Gazebo
        # model's limit), after a control tick and the simulator's lag.
        a = await stack.truth_after(final.stamp + 0.5)
        b = await stack.truth_after(a.stamp + 2.0)
        assert math.dist(stack.robot_truth(a, robot)[:2], stack.robot_truth(b, robot)[:2]) < 0.005
        assert stack.watch[robot].collisions == 0

    async def test_bad_and_unreachable_goals_end_with_the_right_code(self, stack_factory, bus: Bus) -> None:  # type: ignore[no-untyped-def]
        """Off the map, malformed, in an obstacle and behind a wall: refused with a reason; a new
        goal preempts the old one."""
        stack: Stack = stack_factory(1)
        await stack.start()
        robot = "robot1"
        off = await stack.goal(robot, NavGoal(goal_id="off", x=9.0, y=0.0))
        assert not off.accepted and "outside the map" in off.reason
        with pytest.raises(QueryError) as err:
            await bus.query(keys.nav_goal(robot), NavCancel(goal_id="x"), NavGoalResponse)
        assert err.value.code == "BAD_REQUEST"
        for goal_id, x, y in (("cylinder", 1.0, 1.0), ("behind_wall", -4.2, 0.0)):
            # Nothing of the static map is free within the tolerance: refused at once, with the
            # reason (the GOAL_OCCUPIED abort, for goals the live costmap takes, is in test_nav_control).
            refused = await stack.goal(robot, NavGoal(goal_id=goal_id, x=x, y=y, xy_tolerance=0.05))
            assert not refused.accepted and "cannot be reached" in refused.reason, refused
        assert (await stack.goal(robot, NavGoal(goal_id="first", x=0.0, y=0.0))).accepted
        assert (await stack.goal(robot, NavGoal(goal_id="second", x=-3.5, y=0.5))).accepted
        final = await stack.final(robot, "first", 10)
        assert (final.state, final.reason) == (NavState.CANCELED, NavReason.PREEMPTED)
        final = await stack.final(robot, "second", 30)
        assert final.state is NavState.SUCCEEDED


class TestNavPlannerAlone:
    async def test_idles_with_zero_twists_on_sim_time_and_aborts_no_pose(
        self, bus: Bus, proc_env: dict[str, str], tmp_path: Path
    ) -> None:
        """Driven by a hand-made clock: zero twists stamped with sim time at 20 Hz while idle; a goal
        without any pose keeps the robot still and aborts NO_POSE after 5 s of sim time."""
        proc = spawn(["services.nav_planner", "--robot", "robot1", "--robots", "1"], proc_env, tmp_path / "nav.log")
        try:
            alive = bus.alive(keys.ALL_ALIVE)
            await alive.wait_for(lambda t: keys.alive("nav_planner-robot1") in t, 30)
            twists = bus.reliable(keys.cmd_vel("robot1"), Twist)
            status = bus.reliable(keys.nav_status("robot1"), NavStatus)
            # Our clock reaches the planner once it matches; the router hands the planner our
            # subscriptions before the clock we publish after declaring them.
            await wait_matching(bus, keys.CLOCK)
            t = 0.0
            bus.publish(keys.CLOCK, ClockMsg(stamp=t))
            first = (await twists.recv(10)).msg
            assert (first.linear_x, first.angular_z) == (0.0, 0.0)
            reply = await bus.query(keys.nav_goal("robot1"), NavGoal(goal_id="blind", x=0.0, y=0.0), NavGoalResponse)
            assert reply.accepted
            final = None
            while final is None and t < 8.0:
                t = round(t + 0.05, 3)
                bus.publish(keys.CLOCK, ClockMsg(stamp=t))
                tw = (await twists.recv(10)).msg
                assert (tw.linear_x, tw.angular_z) == (0.0, 0.0) and tw.stamp <= t
                while (env := status.get_nowait()) is not None:
                    if env.msg.state is not NavState.ACTIVE:
                        final = env.msg
            assert final is not None and (final.state, final.reason) == (NavState.ABORTED, NavReason.NO_POSE)
            assert 5.0 <= final.stamp <= 6.0
        finally:
            assert stop_group(proc) == 0


class TestFleet:
    @pytest.mark.slow
    async def test_two_robots_on_crossing_paths_both_arrive_without_touching(self, stack_factory) -> None:  # type: ignore[no-untyped-def]
        """robot1 heads for the far low corner and robot2 for the far high one, their routes crossing in
        front of home: both arrive and neither touches the other or anything else."""
        stack: Stack = stack_factory(2)
        await stack.start()
        goals = {"robot1": (-1.5, -2.0), "robot2": (-1.5, 2.0)}
        for robot, (x, y) in goals.items():
            assert (await stack.goal(robot, NavGoal(goal_id=f"cross-{robot}", x=x, y=y, xy_tolerance=0.1))).accepted
        finals = await asyncio.gather(*(stack.final(robot, f"cross-{robot}", 90) for robot in goals))
        assert all(f.state is NavState.SUCCEEDED for f in finals), finals
        truth = await stack.truth_after(max(f.stamp for f in finals) + 0.2)
        for robot, goal in goals.items():
            assert math.dist(stack.robot_truth(truth, robot)[:2], goal) < 0.1 + POSE_ERROR
            assert stack.watch[robot].collisions == 0, robot
            assert stack.watch[robot].min_clearance > 0.02, robot
