"""NavigateToPose and NavigateThroughPoses over the bus for one robot, driving `{robot}/cmd_vel`
at 20 Hz of sim time.

Goal (one pose), through-poses goal (waypoints) and cancel are queryables; ACTIVE / SUCCEEDED /
ABORTED / CANCELED go out on `{robot}/nav/status`, feedback at 4 Hz on `{robot}/nav/feedback`, the
followed path on `{robot}/nav/plan` whenever it changes. Statuses are latched twice over for a
client that missed them: the kept publisher of `{robot}/nav/status` holds the last STATUS_HISTORY
for a late subscriber with history, and `{robot}/nav/result` answers with the last status of each
of the latest RESULTS_KEPT goals. The behaviours (spin, back-up, drive-on-heading, wait,
clear-costmap) are queryables too, `{robot}/nav/behaviour/{name}`, each request run as a goal of
its own with the same statuses (see services/nav/navigator.py for when one is refused).

The robot's pose is composed like tf2 does it: the last map-frame pose (published by the pose
service at the odometry rate) fixes map -> odom, and the newest odometry is composed onto it, so a
pose service lagging a few ms costs nothing. The loop is a paced Clock participant, so the
simulator cannot run ahead of the commands.

The e-stop pauses the active goal (see `Navigator.step`): it holds while either the newest
`estop` command or the simulator's latched `sim/estop` state says engaged, so a planner that
starts or restarts during a stop learns it from the simulator and holds too.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import math
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel

from bus_schema import keys, world
from bus_schema.bus import Bus, Envelope, Inbox, RateLimitedLog, Reliable
from bus_schema.clock import MAX_CLOCK_STEP, Clock, grid_after
from bus_schema.messages import (
    EStop,
    EStopState,
    LaserScan,
    NavBackUp,
    NavBehaviourRequest,
    NavCancel,
    NavCancelResponse,
    NavClearCostmap,
    NavDriveOnHeading,
    NavFeedback,
    NavGoal,
    NavGoalResponse,
    NavPlan,
    NavResultReply,
    NavResultRequest,
    NavSpin,
    NavState,
    NavStatus,
    NavThroughPoses,
    NavWait,
    Odometry,
    RobotPose,
    Twist,
)
from bus_schema.params import ParamServer
from bus_schema.stamped import StampedHistory
from services.nav.collision_monitor import CollisionMonitor, scan_points
from services.nav.costmap import Costmap
from services.nav.geometry import Pose2, compose, inverse, wrap
from services.nav.navigator import BehaviourGoal, GoalSpec, Navigator, StatusEvent, StepResult
from services.nav.pose_history import PoseHistory
from services.nav.robots_layer import OtherRobot, RobotsLayer
from services.nav.smoother import VelocitySmoother
from services.nav_planner import params as nav_params

log = logging.getLogger("auro.nav_planner")

CONTROL_PERIOD = 1.0 / world.NAV_CONTROL_RATE  # [sim s], Nav2's 20 Hz controller
REQUEST_WAIT = 0.5  # [wall s] a stamped request waits at most this long for this loop to tick up to its stamp
SCAN_MAX_AGE = 1.0  # no scan for this long (5 Hz lidar: 5 missed) and the robot is blind: stop [sim s]
POSE_MAX_AGE = 5.0  # a map pose older than this no longer fixes map -> odom (odometry bridges the gap) [sim s]
RESULTS_KEPT = 32  # goals whose last status `{robot}/nav/result` answers with
STATUS_HISTORY = 16  # statuses the kept publisher of `{robot}/nav/status` holds for late subscribers


@dataclass(frozen=True)
class NavSettings:
    robot: str
    robots: int
    with_obstacles: bool = True
    params: ParamServer = field(default_factory=lambda: ParamServer(nav_params.SECTION, nav_params.Section()))


class PoseTracker:
    """map -> odom from the pose service, composed with the newest odometry (tf2's lookup)."""

    def __init__(self) -> None:
        self.odom = PoseHistory()
        self.map_from_odom: Pose2 | None = None
        self.fixed_at = -math.inf  # stamp of the map pose that fixed map -> odom [s]
        self.localised = True

    def on_odom(self, env: Envelope[Odometry]) -> None:
        m = env.msg
        self.odom.add(m.stamp, (m.x, m.y, m.yaw))

    def on_pose(self, env: Envelope[RobotPose]) -> None:
        m = env.msg
        odom_pose = self.odom.at(m.stamp)
        if odom_pose is None:  # no odometry at that stamp yet: trust the pose as it is
            self.map_from_odom = None if not self.odom.stamps else compose((m.x, m.y, m.yaw), inverse(self.odom.poses[-1]))
        else:
            self.map_from_odom = compose((m.x, m.y, m.yaw), inverse(odom_pose))
        self.fixed_at = m.stamp
        self.localised = m.localised

    def pose(self, now: float) -> tuple[Pose2 | None, float]:
        """Map pose and its stamp [s]; None when map -> odom is unknown, stale or untrusted."""
        if self.map_from_odom is None or not self.odom.stamps or not self.localised:
            return None, -math.inf
        if now - self.fixed_at > POSE_MAX_AGE:
            return None, self.fixed_at
        return compose(self.map_from_odom, self.odom.poses[-1]), self.odom.stamps[-1]

    def at(self, stamp: float) -> Pose2 | None:
        if self.map_from_odom is None:
            return None
        odom_pose = self.odom.at(stamp)
        return None if odom_pose is None else compose(self.map_from_odom, odom_pose)


def _ticked_up_to(through: float, stamp: float) -> bool:
    """Has a loop whose newest tick ran at `through` [s] run every tick up to `stamp` [s]?"""
    if through == -math.inf:
        return False
    return stamp <= through + 1e-9 or grid_after(through, CONTROL_PERIOD) > stamp + 1e-9


class NavPlannerService:
    def __init__(self, bus: Bus, settings: NavSettings, clock: Clock) -> None:
        self.bus = bus
        self.settings = settings
        self.clock = clock
        grid = world.occupancy_grid(settings.with_obstacles)
        section = settings.params.current
        costmap = nav_params.costmap_params(section)
        self.nav = Navigator(Costmap(grid, costmap), Costmap(grid, costmap), nav_params.navigator_params(section))
        # cmd_vel goes navigator -> smoother -> collision monitor, as Nav2's controller_server ->
        # velocity_smoother -> collision_monitor chain; the e-stop's stop bypasses both (_command).
        self.smoother = VelocitySmoother(nav_params.smoother_params(section))
        self.monitor = CollisionMonitor(nav_params.monitor_params(section))
        self._scan_odom: tuple[Pose2, np.ndarray] | None = None  # newest scan's points, odom frame at its stamp
        self._cmd_at = -math.inf  # stamp of the last cmd_vel [s]
        self._monitor_action = "none"
        settings.params.watch(self._retune)
        self.tracker = PoseTracker()
        # Odometry, poses, scans and the e-stop are used at the 20 Hz ticks and by goal requests
        # only: they wait in an inbox (no wake-up per sample) drained first, odometry before
        # poses (a pose finds the odometry of its stamp).
        self.inbox = Inbox()
        self.robot = settings.robot
        self._scan: LaserScan | None = None
        self._scan_stamp = -math.inf  # newest scan's stamp [s]
        self._blind = False  # no fresh scan: the goal is held and the robot stopped
        self._k_cmd = keys.cmd_vel(self.robot)
        self._k_status = keys.nav_status(self.robot)
        self._k_feedback = keys.nav_feedback(self.robot)
        self._k_plan = keys.nav_plan(self.robot)
        self._estop = False
        self.estop_states: Reliable[EStopState] | None = None  # the simulator's, latched
        self.ticks = 0
        # (stamp it counts from [s], goal, behaviour goal or id to cancel)
        self._requests: list[tuple[float, GoalSpec | BehaviourGoal | str]] = []
        self._ticked_through = -math.inf  # the clock stamp of the newest tick [s]
        self._tick_waiters: list[tuple[float, asyncio.Future[None]]] = []
        self._refused = RateLimitedLog(log)
        self.results: OrderedDict[str, NavStatus] = OrderedDict()  # goal id -> last status, oldest goal first
        # The other robots' layer, from their 10 Hz poses, plans and goal statuses (set by `run`).
        self.robots_layer = RobotsLayer(self.nav.costmap, nav_params.robots_layer_params(section))
        self.others: tuple[StampedHistory[RobotPose], StampedHistory[NavPlan], StampedHistory[NavStatus]] | None = None
        self._others_seen: tuple[object, ...] | None = None  # what the layer was last drawn from
        self._plan_points: dict[str, tuple[NavPlan, np.ndarray]] = {}  # robot -> its plan and the plan's points

    def _retune(self, section: BaseModel) -> None:
        """A live parameter changed (param/set): the navigator and follower read it from their next tick."""
        self.nav.params = nav_params.live_update(self.nav.params, section)
        self.nav.follower.params = self.nav.params.controller
        self.smoother.params = nav_params.smoother_params(section)
        self.monitor.params = nav_params.monitor_params(section)
        self.robots_layer.params = nav_params.robots_layer_params(section)
        self._others_seen = None

    # --- bus inputs -----------------------------------------------------------------------------

    def on_scan(self, env: Envelope[LaserScan]) -> None:
        self._scan = env.msg
        self._scan_stamp = max(self._scan_stamp, env.msg.stamp)

    def on_estop(self, env: Envelope[EStop] | Envelope[EStopState]) -> None:
        """An e-stop command, or the state the simulator applied (latched): the newest wins."""
        if env.msg.engaged != self._estop:
            log.warning("e-stop %s by %r", "engaged" if env.msg.engaged else "released", env.msg.source)
        self._estop = env.msg.engaged

    def _take_estop_states(self) -> None:
        if self.estop_states is None:
            return
        while (env := self.estop_states.get_nowait()) is not None:
            self.on_estop(env)

    # A goal or cancel carries the client's sim time when it sent it. The controller that sends
    # them wakes at the same clock stamps as this loop, so whether a request beats this loop's own
    # tick at that stamp is a race. Either takes effect at the first tick after its stamp, and a
    # cancel (whose answer depends on whether its goal already ended) first waits until this loop
    # has ticked up to its stamp. So answers and ticks are the same whichever wins (a repeatable
    # lock step), at the cost of at most one control period; a goal's answer (map checks only)
    # does not wait, so the controller and this loop keep working side by side. A request without
    # a stamp counts from this loop's present time.

    def _counted_from(self, stamp: float | None) -> float:
        """The sim time [s] a request sent at `stamp` counts from (it takes effect at the first tick
        after it): its stamp, or the present for one without a plausible stamp."""
        now = self.clock.now
        if stamp is None:
            return now
        if stamp > now + MAX_CLOCK_STEP:
            self._refused.warning("stamp", "request stamped %.6g s, far past the clock (%.3f s): counted from now",
                                  stamp, now)  # fmt: skip
            return now
        return stamp

    async def _ticked_up_to_stamp(self, stamp: float | None) -> float:
        """`_counted_from(stamp)`, once every tick up to it has run: for an answer that depends on
        the navigator's state (a cancel: whether its goal already ended)."""
        if stamp is None:
            return self._counted_from(None)
        stamp = self._counted_from(stamp)
        if _ticked_up_to(self._ticked_through, stamp):
            return stamp
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self._tick_waiters.append((stamp, fut))
        try:
            await asyncio.wait_for(fut, REQUEST_WAIT)
        except TimeoutError:
            log.warning("no tick up to the request's stamp %.3f s within %.1f s wall: answering from %.3f s",
                        stamp, REQUEST_WAIT, self._ticked_through)  # fmt: skip
        return stamp

    def _ticked(self, now: float) -> None:
        self._ticked_through = now
        if self._tick_waiters:
            ready = [w for w in self._tick_waiters if _ticked_up_to(now, w[0])]
            self._tick_waiters = [w for w in self._tick_waiters if w not in ready]
            for _, fut in ready:
                if not fut.done():
                    fut.set_result(None)

    async def on_goal(self, goal: NavGoal) -> NavGoalResponse:
        spec = GoalSpec(
            goal.goal_id, goal.x, goal.y, goal.yaw, goal.xy_tolerance, goal.yaw_tolerance, goal.time_limit,
            tuple((k.x, k.y, k.radius) for k in goal.keep_out), behaviour=goal.behaviour,
        )  # fmt: skip
        return self._submit(spec, goal.stamp)

    async def on_through_poses(self, goal: NavThroughPoses) -> NavGoalResponse:
        """NavigateThroughPoses: the last pose is the goal, the ones before it its waypoints."""
        last = goal.poses[-1]
        spec = GoalSpec(
            goal.goal_id, last.x, last.y, last.yaw, goal.xy_tolerance, goal.yaw_tolerance, goal.time_limit,
            tuple((k.x, k.y, k.radius) for k in goal.keep_out), via=tuple((w.x, w.y) for w in goal.poses[:-1]),
            through_poses=True, behaviour=goal.behaviour,
        )  # fmt: skip
        return self._submit(spec, goal.stamp)

    def _submit(self, spec: GoalSpec, stamp: float | None) -> NavGoalResponse:
        # The answer depends on the map alone, so it need not wait for this loop's tick at the stamp.
        counted_from = self._counted_from(stamp)
        reason = self.nav.refusal(spec)
        if reason is not None:
            log.warning("goal %s rejected: %s", spec.goal_id, reason)
            return NavGoalResponse(goal_id=spec.goal_id, accepted=False, reason=reason[:256])
        self._requests.append((counted_from, spec))
        yaw = "any" if spec.yaw is None else f"{spec.yaw:.2f}"
        via = f" through {len(spec.via)} waypoints" if spec.via else ""
        log.info("goal %s accepted: (%.2f, %.2f) yaw %s%s, tolerance %.2f m %s", spec.goal_id, spec.x, spec.y, yaw, via,
                 spec.xy_tolerance, spec.behaviour)  # fmt: skip
        return NavGoalResponse(goal_id=spec.goal_id, accepted=True)

    def on_behaviour(self, kind: str, request: NavBehaviourRequest) -> NavGoalResponse:
        """A behaviour as a goal of its own (`{robot}/nav/behaviour/{kind}`): refused while a
        navigation goal is active or pending, or the e-stop is engaged; it preempts an earlier
        behaviour goal, as Nav2's behaviour server runs one at a time."""
        counted_from = self._counted_from(request.stamp)
        values = request.model_dump(exclude={"goal_id", "stamp"})
        goal = BehaviourGoal(request.goal_id, kind, tuple(sorted((k, float(v)) for k, v in values.items())))
        pending = self._pending()
        reason: str | None
        if self._estop:
            reason = "the emergency stop is engaged"
        elif pending is not None and pending[1]:
            reason = f"navigation goal {pending[0]} is active: behaviours run only between goals (cancel it first)"
        else:
            reason = self.nav.behaviour_refusal(goal) if self.nav.active is None else None
        if reason is not None:
            log.warning("behaviour %s %s rejected: %s", kind, request.goal_id, reason)
            return NavGoalResponse(goal_id=request.goal_id, accepted=False, reason=reason[:256])
        self._requests.append((counted_from, goal))
        log.info("behaviour %s %s accepted: %s", kind, request.goal_id, dict(goal.values))
        return NavGoalResponse(goal_id=request.goal_id, accepted=True)

    def on_result(self, request: NavResultRequest) -> NavResultReply:
        """The last status of a recent goal (the newest goal's for a null id): latched, so a client
        that restarted or missed the status learns how its goal ended."""
        goal_id = request.goal_id
        if goal_id is None:
            goal_id = next(reversed(self.results), None)
        status = None if goal_id is None else self.results.get(goal_id)
        return NavResultReply(goal_id=goal_id, found=status is not None, status=status)

    def _pending(self) -> tuple[str, bool] | None:
        """The goal that will be active once the queued requests take effect (its id, and whether it
        is a navigation goal), or None."""
        active = self.nav.active_id
        pending = None if active is None else (active, self.nav.active is not None)
        for _, request in self._requests:
            pending = None if isinstance(request, str) else (request.goal_id, isinstance(request, GoalSpec))
        return pending

    def _pending_goal(self) -> str | None:
        """The id of the goal that will be active once the queued requests take effect."""
        pending = self._pending()
        return None if pending is None else pending[0]

    async def on_cancel(self, cancel: NavCancel) -> NavCancelResponse:
        counted_from = await self._ticked_up_to_stamp(cancel.stamp)
        target = self._pending_goal()
        if target is None:
            return NavCancelResponse(goal_id=cancel.goal_id, canceled=False, reason="no active goal")
        if cancel.goal_id is not None and cancel.goal_id != target:
            reason = f"goal {cancel.goal_id} is not the active goal"
            return NavCancelResponse(goal_id=cancel.goal_id, canceled=False, reason=reason)
        self._requests.append((counted_from, target))
        return NavCancelResponse(goal_id=target, canceled=True)

    def _take_requests(self, now: float) -> None:
        """Apply the goals and cancels that arrived at stamps before `now` [s], in order."""
        while self._requests and self._requests[0][0] < now - 1e-9:
            _, request = self._requests.pop(0)
            if isinstance(request, GoalSpec):
                _, _, events = self.nav.accept(request, now)
                self._publish_statuses(events)
            elif isinstance(request, BehaviourGoal):
                accepted, reason, events = self.nav.accept_behaviour(request, now)
                if not accepted:  # a navigation goal took over after it was answered (cannot happen in order)
                    events = [StatusEvent(request.goal_id, NavState.ABORTED, detail=reason)]
                self._publish_statuses(events)
            else:
                canceled, _, events = self.nav.cancel(request)
                self._publish_statuses(events)
                if canceled:
                    log.info("goal %s canceled", request)

    # --- outputs ---------------------------------------------------------------------------------

    def _publish_twist(self, linear: float, angular: float) -> None:
        self.bus.publish(self._k_cmd, Twist(stamp=self.clock.now, linear_x=linear, angular_z=angular))

    def _publish_statuses(self, events: list[StatusEvent]) -> None:
        for e in events:
            status = NavStatus(stamp=self.clock.now, goal_id=e.goal_id, state=e.state, reason=e.reason, detail=e.detail[:256])
            self.bus.publish_kept(self._k_status, status, STATUS_HISTORY)
            self._keep_result(status)
            if e.state is not NavState.ACTIVE:
                log.info("goal %s %s %s %s", e.goal_id, e.state.value, e.reason.value, e.detail)

    def _keep_result(self, status: NavStatus) -> None:
        """Latch `status` as its goal's last; a goal keeps its place (first status), the oldest goes first."""
        self.results[status.goal_id] = status
        while len(self.results) > RESULTS_KEPT:
            self.results.popitem(last=False)

    def _robot_points(self) -> np.ndarray | None:
        """The newest scan's points in the robot frame now [m]: moved by the odometry since the scan
        (up to 0.2 s of driving at 5 Hz), as Nav2's collision monitor transforms its sources."""
        if self._scan_odom is None or not self.tracker.odom.stamps:
            return None
        at_scan, pts = self._scan_odom
        dx, dy, dth = compose(inverse(self.tracker.odom.poses[-1]), at_scan)
        c, s = math.cos(dth), math.sin(dth)
        return np.stack([dx + c * pts[:, 0] - s * pts[:, 1], dy + s * pts[:, 0] + c * pts[:, 1]], -1)

    def _command(self, linear: float, angular: float, now: float) -> tuple[float, float]:
        """The navigator's command through the smoother and the collision monitor. An engaged e-stop
        bypasses both: its stop goes out as it is, in this tick (so does any (0, 0): see smoother)."""
        dt = now - self._cmd_at if math.isfinite(self._cmd_at) else CONTROL_PERIOD
        self._cmd_at = now
        if self._estop:
            self.smoother.reset()
            return 0.0, 0.0
        v, w = self.smoother.step(linear, angular, dt)
        verdict = self.monitor.apply(v, w, self._robot_points())
        if verdict.action.value != self._monitor_action:
            if verdict.action.value != "none":
                log.info("collision monitor: %s (%.2f, %.2f) -> (%.2f, %.2f)", verdict.action.value, v, w,
                         verdict.linear, verdict.angular)  # fmt: skip
            self._monitor_action = verdict.action.value
        self.smoother.observe(verdict.linear, verdict.angular)
        return verdict.linear, verdict.angular

    def _publish(self, res: StepResult) -> None:
        now = self.clock.now
        self._publish_twist(*self._command(res.linear, res.angular, now))
        self._publish_statuses(res.statuses)
        for note in res.notes:
            log.info("%s", note)
        if res.plan is not None:
            goal_id, pts = res.plan
            points = [(round(float(x), 3), round(float(y), 3)) for x, y in pts[:10000]]
            self.bus.publish(self._k_plan, NavPlan(stamp=now, goal_id=goal_id, points=points))
        fb = res.feedback
        if fb is not None:
            x, y, yaw = fb.pose
            self.bus.publish(
                self._k_feedback,
                NavFeedback(
                    stamp=now, goal_id=fb.goal_id, distance_remaining=fb.distance_remaining,
                    estimated_time_remaining=fb.estimated_time_remaining, navigation_time=fb.navigation_time,
                    number_of_recoveries=fb.number_of_recoveries, x=x, y=y, yaw=wrap(yaw),
                    number_of_poses_remaining=fb.poses_remaining,
                ),
            )  # fmt: skip

    # --- the loop ---------------------------------------------------------------------------------

    def _feed_scan(self) -> None:
        scan, self._scan = self._scan, None
        if scan is None:
            return
        n = len(scan.ranges)
        angles = scan.angle_min + scan.angle_increment * np.arange(n, dtype=np.float64)
        ranges = np.array([math.nan if r is None else r for r in scan.ranges], dtype=np.float64)
        odom_at = self.tracker.odom.at(scan.stamp)
        if odom_at is None and self.tracker.odom.stamps:
            odom_at = self.tracker.odom.poses[-1]
        if odom_at is not None:
            self._scan_odom = (odom_at, scan_points(angles, ranges, scan.range_min, scan.range_max))
        pose = self.tracker.at(scan.stamp)
        if pose is None:
            return
        lidar = compose(pose, (world.LIDAR_POSITION[0], world.LIDAR_POSITION[1], 0.0))
        self.nav.on_scan(lidar, angles, ranges, scan.range_min, scan.range_max)

    def _other_robots(self, now: float) -> list[tuple[str, RobotPose, NavPlan | None]]:
        """The other robots at `now`: each one's newest 10 Hz pose, and its plan while the goal it
        was made for is active. Plans and statuses are other control loops' outputs, read
        strictly before `now` (see `bus_schema.stamped`), so the lock step stays exact."""
        if self.others is None:
            return []
        poses, plans, statuses = self.others
        max_age = self.robots_layer.params.pose_max_age
        others: list[tuple[str, RobotPose, NavPlan | None]] = []
        for key, pose in sorted(poses.by_key_at(now).items()):
            name = key.split("/", 1)[0]
            if name == self.robot or now - pose.stamp > max_age:
                continue
            plan = plans.at(now, keys.nav_plan(name))
            status = statuses.at(now, keys.nav_status(name))
            if plan is None or status is None or status.goal_id != plan.goal_id or status.state is not NavState.ACTIVE:
                plan = None
            others.append((name, pose, plan))
        return others

    def _points_of(self, robot: str, plan: NavPlan | None) -> np.ndarray | None:
        """A plan's points as an array, converted once per plan (the layer is redrawn at 10 Hz)."""
        if plan is None or not plan.points:
            return None
        kept = self._plan_points.get(robot)
        if kept is None or kept[0] is not plan:
            kept = self._plan_points[robot] = (plan, np.asarray(plan.points, dtype=np.float64))
        return kept[1]

    def _update_robots_layer(self, now: float) -> None:
        """Redraw the other robots' layer when one of them moved or its plan changed."""
        others = self._other_robots(now) if self.robots_layer.params.enabled else []
        seen = tuple((name, pose.x, pose.y, None if plan is None else plan.stamp) for name, pose, plan in others)
        if seen == self._others_seen:
            return
        self._others_seen = seen
        robots = [OtherRobot(name, pose.x, pose.y, self._points_of(name, plan)) for name, pose, plan in others]
        self.nav.costmap.set_robots(self.robots_layer.costs(robots))

    def tick(self, now: float) -> None:
        self._take_estop_states()
        self._take_requests(now)
        self._feed_scan()
        self._update_robots_layer(now)
        pose, stamp = self.tracker.pose(now)
        # Without fresh scans the costmap and collision check are stale: hold the goal and stop
        # the robot the way the e-stop does, and say so (the e-stop's own notes would mislead).
        blind = now - self._scan_stamp > SCAN_MAX_AGE
        if blind != self._blind:
            self._blind = blind
            if blind:
                since = "yet" if self._scan_stamp == -math.inf else f"for {now - self._scan_stamp:.1f} s of sim time"
                log.warning("no scan %s: robot stopped, goal held", since)
            else:
                log.warning("scans are back: resuming")
        # Without a pose the navigator stops the robot itself (and aborts NO_POSE in time).
        hold = "no fresh scan" if blind and pose is not None else None
        res = self.nav.step(now, pose, stamp, self._estop, hold)
        self._publish(res)
        self.ticks += 1
        self._ticked(now)


async def run(bus: Bus, settings: NavSettings, stop: asyncio.Event) -> None:
    """Serve NavigateToPose for `settings.robot` and drive it every control period until `stop` is set."""
    clock = Clock(bus, participant=f"nav_planner-{settings.robot}")
    service = NavPlannerService(bus, settings, clock)
    inbox = service.inbox
    bus.latest(keys.odom(settings.robot), Odometry, inbox=inbox).on_update.append(service.tracker.on_odom)
    bus.latest(keys.pose(settings.robot), RobotPose, inbox=inbox).on_update.append(service.tracker.on_pose)
    bus.latest(keys.scan(settings.robot), LaserScan, inbox=inbox).on_update.append(service.on_scan)
    bus.latest(keys.ESTOP, EStop, inbox=inbox).on_update.append(service.on_estop)
    service.estop_states = bus.reliable(keys.SIM_ESTOP, EStopState, maxsize=64, history=1, inbox=inbox)
    service.others = (
        StampedHistory(bus.latest(keys.ALL_POSES_10HZ, RobotPose, inbox=inbox)),
        StampedHistory(bus.latest(keys.ALL_PLANS, NavPlan, inbox=inbox), strict=True),
        StampedHistory(bus.latest(keys.ALL_NAV_STATUS, NavStatus, inbox=inbox), strict=True),
    )
    bus.serve(keys.nav_goal(settings.robot), NavGoal, service.on_goal)
    bus.serve(keys.nav_cancel(settings.robot), NavCancel, service.on_cancel)
    bus.serve(keys.nav_through_poses(settings.robot), NavThroughPoses, service.on_through_poses)
    bus.serve(keys.nav_result(settings.robot), NavResultRequest, service.on_result)
    behaviours: tuple[tuple[str, str, type[NavBehaviourRequest]], ...] = (
        ("spin", keys.nav_spin(settings.robot), NavSpin), ("backup", keys.nav_backup(settings.robot), NavBackUp),
        ("drive_on_heading", keys.nav_drive_on_heading(settings.robot), NavDriveOnHeading),
        ("wait", keys.nav_wait(settings.robot), NavWait),
        ("clear_costmap", keys.nav_clear_costmap(settings.robot), NavClearCostmap),
    )  # fmt: skip
    for kind, key, request in behaviours:
        bus.serve(key, request, functools.partial(service.on_behaviour, kind))
    log.info("nav planner up for %s (obstacles %s); waiting for the clock", settings.robot, settings.with_obstacles)
    await clock.wait_started()
    async for now in clock.every(CONTROL_PERIOD):
        if stop.is_set():
            break
        inbox.drain()
        service.tick(now)
