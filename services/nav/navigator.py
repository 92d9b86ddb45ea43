"""The NavigateToPose and NavigateThroughPoses behaviour as a pure state machine: goal lifecycle,
replanning, path following, goal and progress checking, recoveries and the e-stop hold.

One `Navigator` per robot. The service feeds it goals, cancels, scans and a pose per control
tick and publishes what `step` returns (a twist, status events, feedback, a new plan). Nav2's
behaviour tree (NavigateRecovery: compute path at 1 Hz, follow, on failure clear costmaps /
spin / wait / back up, at most N retries) is flattened into this class, with three changes:
a replanned path only replaces the current one when it is clearly cheaper (no flip-flopping
between near-equal routes), a stop behind an obstacle starts recoveries after a few seconds
rather than only after the 10 s progress window, and the goal checker keeps closing in until
half the tolerance (or until the distance starts growing) instead of stopping at its edge.

A NavigateThroughPoses goal is a GoalSpec with intermediate waypoints (`via`): the robot plans to
one leg at a time, an intermediate waypoint counts as passed once the robot is within the xy
tolerance of it (heading ignored, as Nav2's RemovePassedGoals), and the last one is the goal's own
pose with the full goal check. Time limit, progress window and recoveries span the whole route.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field, replace
from enum import Enum

import numpy as np
import numpy.typing as npt

from bus_schema.messages import NavReason, NavState
from services.nav.controller import CollisionChecker, Command, ControllerParams, PathFollower, arc, rotate_command
from services.nav.costmap import Costmap
from services.nav.geometry import Pose2, wrap
from services.nav.planner import Plan, Planner, PlannerParams, PlanStatus

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class NavigatorParams:
    controller: ControllerParams = field(default_factory=ControllerParams)
    planner: PlannerParams = field(default_factory=PlannerParams)
    replan_period: float = 1.0  # [s], Nav2's 1 Hz
    blocked_replan_period: float = 0.4  # fastest replanning while the path is blocked [s]
    path_switch_ratio: float = 0.9  # a new path must cost less than this share of the old one's rest
    max_deviation: float = 0.35  # off the path by more than this [m] forces the new plan
    progress_distance: float = 0.5  # [m] ...
    progress_time: float = 10.0  # ... within [s] (Nav2 SimpleProgressChecker)
    blocked_recovery_time: float = 3.0  # stopped by an imminent collision this long starts a recovery [s]
    max_recoveries: int = 6  # Nav2's NavigateRecovery number_of_retries
    pose_timeout: float = 0.5  # pose older than this stops the robot [s]
    no_pose_abort: float = 5.0  # ... and aborts the goal after this long [s]
    backup_distance: float = 0.15  # [m]
    backup_speed: float = 0.1  # [m/s]
    spin_angle: float = math.pi / 2  # [rad]
    wait_time: float = 2.0  # [s]
    feedback_period: float = 0.25  # [s]
    goal_precision: float = 0.5  # keep closing in until this share of the xy tolerance
    min_precision: float = 0.02  # [m]
    final_approach: float = 0.35  # an untraversable goal may be planned to a cell this far away [m] and
    # reached by a straight footprint-checked approach (items beside obstacles)


@dataclass(frozen=True)
class GoalSpec:
    goal_id: str
    x: float  # [m]
    y: float  # [m]
    yaw: float | None  # [rad]; None = any heading
    xy_tolerance: float = 0.25  # [m]
    yaw_tolerance: float = 0.25  # [rad]
    time_limit: float | None = None  # [s]
    keep_out: tuple[tuple[float, float, float], ...] = ()  # soft keep-out discs (x, y, radius) [m]
    via: tuple[tuple[float, float], ...] = ()  # intermediate waypoints (x, y) [m] driven through before (x, y)
    through_poses: bool = False  # a NavigateThroughPoses goal (its feedback counts the poses remaining)

    def leg(self, index: int) -> GoalSpec:
        """The goal of leg `index`: an intermediate waypoint (any heading), or the goal itself."""
        if index >= len(self.via):
            return self
        x, y = self.via[index]
        return replace(self, x=x, y=y, yaw=None, via=())


@dataclass(frozen=True)
class StatusEvent:
    goal_id: str
    state: NavState
    reason: NavReason = NavReason.NONE
    detail: str = ""


@dataclass(frozen=True)
class Feedback:
    goal_id: str
    distance_remaining: float  # [m]
    estimated_time_remaining: float  # [s]
    navigation_time: float  # [s]
    number_of_recoveries: int
    pose: Pose2
    poses_remaining: int = 0  # NavigateThroughPoses: waypoints not yet reached, the final one included


@dataclass
class StepResult:
    linear: float = 0.0  # [m/s]
    angular: float = 0.0  # [rad/s]
    statuses: list[StatusEvent] = field(default_factory=list)
    feedback: Feedback | None = None
    plan: tuple[str, F64] | None = None  # (goal id, points) when the followed path changed
    notes: list[str] = field(default_factory=list)  # worth a log line


class Phase(Enum):
    FOLLOW = "FOLLOW"
    ROTATE = "ROTATE"  # xy reached, turning to the goal heading
    RECOVER = "RECOVER"


_PLAN_REASONS = {
    PlanStatus.START_OCCUPIED: NavReason.START_OCCUPIED,
    PlanStatus.GOAL_OCCUPIED: NavReason.GOAL_OCCUPIED,
    PlanStatus.NO_VALID_PATH: NavReason.NO_VALID_PATH,
    PlanStatus.OUT_OF_MAP: NavReason.NO_VALID_PATH,
}
_RECOVERIES = ("clear", "backup", "spin", "wait")


@dataclass
class _Recovery:
    kind: str
    started: float  # [s]
    origin: Pose2
    direction: float = 1.0


@dataclass
class _Active:
    goal: GoalSpec
    started: float
    leg_index: int = 0  # the waypoint driven to: an index into goal.via, len(goal.via) for the goal itself
    phase: Phase = Phase.FOLLOW
    need_plan: bool = True
    force_switch: bool = True
    last_plan: float = -math.inf
    planned_points: int = 0  # how many leading path points came from the planner (the rest is the final approach)
    target: tuple[float, float] | None = None
    checkpoint: tuple[float, float] | None = None
    checkpoint_time: float = 0.0
    recoveries: int = 0
    recovery: _Recovery | None = None
    blocked_since: float | None = None
    stale_since: float | None = None
    last_goal_distance: float = math.inf
    last_feedback: float = -math.inf
    checked_version: int = -1
    estop: bool = False  # held: by the e-stop or by the service's own hold (no fresh scans)
    by_estop: bool = False  # ... and the e-stop is one of the causes (its statuses were sent)
    held_since: float = 0.0  # [s] when the current hold began
    held_for: float = 0.0  # [s] of sim time held so far; not counted against the time limit

    @property
    def leg(self) -> GoalSpec:
        return self.goal.leg(self.leg_index)

    @property
    def final_leg(self) -> bool:
        return self.leg_index >= len(self.goal.via)


class Navigator:
    """NavigateToPose for one robot over one costmap."""

    def __init__(self, costmap: Costmap, static_costmap: Costmap | None = None, params: NavigatorParams | None = None) -> None:
        self.params = params or NavigatorParams()
        self.costmap = costmap
        self.planner = Planner(costmap, self.params.planner)
        # Plans on the static map alone tell a permanent failure from a passing robot.
        self.static_planner = Planner(static_costmap or Costmap(costmap.grid, costmap.params), self.params.planner)
        self.checker = CollisionChecker(costmap, self.params.controller.footprint_padding)
        self.static_checker = CollisionChecker(self.static_planner.costmap, self.params.controller.footprint_padding)
        self.follower = PathFollower(self.checker, self.params.controller)
        self.active: _Active | None = None
        self.last_command = Command(0.0, 0.0)

    # --- goal lifecycle ----------------------------------------------------------------------

    def refusal(self, goal: GoalSpec) -> str | None:
        """Why `goal` would be refused (non-finite, off the map, nothing free within its tolerance), or
        None; a route is refused at its first such waypoint."""
        for i in range(len(goal.via) + 1):
            reason = self._pose_refusal(goal.leg(i))
            if reason is not None:
                return reason if not goal.through_poses else f"waypoint {i + 1} of {len(goal.via) + 1}: {reason}"
        return None

    def _pose_refusal(self, goal: GoalSpec) -> str | None:
        if not all(math.isfinite(v) for v in (goal.x, goal.y, goal.xy_tolerance, goal.yaw_tolerance)):
            return "goal has non-finite values"
        if not self.costmap.in_bounds(goal.x, goal.y):
            return f"goal ({goal.x:.2f}, {goal.y:.2f}) is outside the map"
        if not self.costmap.static_free_near(goal.x, goal.y, goal.xy_tolerance):
            return (
                f"goal ({goal.x:.2f}, {goal.y:.2f}) cannot be reached: inside a wall or obstacle or outside the arena, "
                f"nothing free within its tolerance {goal.xy_tolerance:.2f} m"
            )
        return None

    def accept(self, goal: GoalSpec, now: float) -> tuple[bool, str, list[StatusEvent]]:
        """Take a new goal (preempting the active one); refuse goals off the map."""
        refusal = self.refusal(goal)
        if refusal is not None:
            return False, refusal, []
        events: list[StatusEvent] = []
        if self.active is not None:
            old = self.active.goal.goal_id
            events.append(StatusEvent(old, NavState.CANCELED, NavReason.PREEMPTED, f"preempted by {goal.goal_id}"))
        self.active = _Active(goal=goal, started=now, checkpoint_time=now)
        self.follower.set_path(np.zeros((0, 2)))
        self._set_keep_out(goal.keep_out)
        events.append(StatusEvent(goal.goal_id, NavState.ACTIVE))
        return True, "", events

    def cancel(self, goal_id: str | None) -> tuple[bool, str, list[StatusEvent]]:
        """Cancel the active goal (any goal when `goal_id` is None)."""
        if self.active is None:
            return False, "no active goal", []
        if goal_id is not None and goal_id != self.active.goal.goal_id:
            return False, f"goal {goal_id} is not the active goal", []
        event = StatusEvent(self.active.goal.goal_id, NavState.CANCELED, NavReason.CANCELED, "canceled on request")
        self._clear()
        return True, "", [event]

    def _set_keep_out(self, discs: tuple[tuple[float, float, float], ...]) -> None:
        self.costmap.set_keep_out(discs)
        self.static_planner.costmap.set_keep_out(discs)

    def _clear(self) -> None:
        self._set_keep_out(())
        self.active = None
        self.follower.set_path(np.zeros((0, 2)))
        self.last_command = Command(0.0, 0.0)

    def _finish(self, res: StepResult, state: NavState, reason: NavReason = NavReason.NONE, detail: str = "") -> StepResult:
        assert self.active is not None
        res.statuses.append(StatusEvent(self.active.goal.goal_id, state, reason, detail))
        res.linear = res.angular = 0.0
        self._clear()
        return res

    # --- sensing -------------------------------------------------------------------------------

    def on_scan(self, lidar_pose: Pose2, angles: F64, ranges: F64, range_min: float, range_max: float) -> None:
        """Update the obstacle layer and the live scan points used by the collision check."""
        self.costmap.update_scan(lidar_pose, angles, ranges, range_min, range_max)
        ok = np.isfinite(ranges) & (ranges >= max(range_min, self.costmap.params.self_radius))
        a = angles[ok] + lidar_pose[2]
        r = ranges[ok]
        self.checker.set_scan_points(np.stack([lidar_pose[0] + r * np.cos(a), lidar_pose[1] + r * np.sin(a)], -1))

    # --- the tick ----------------------------------------------------------------------------

    def step(
        self, now: float, pose: Pose2 | None, pose_stamp: float, estop: bool = False, hold: str | None = None
    ) -> StepResult:
        """One control tick at sim time `now` [s] with the latest map pose (stamped `pose_stamp`).

        An engaged e-stop (`estop`) pauses the goal, it does not end it: the robot is stopped,
        the goal stays ACTIVE and its feedback goes on, and a status ACTIVE / ESTOP says why it
        does not move; on release a status ACTIVE / NONE says it resumes, with a fresh plan and
        progress window. The time held does not count against the goal's time limit. `hold`
        (a reason) pauses the goal the same way for the service's own causes (no fresh scans),
        without the e-stop's statuses.
        """
        res = StepResult()
        act = self.active
        if act is None:
            self.last_command = Command(0.0, 0.0)
            return res
        p = self.params
        goal_id = act.goal.goal_id
        if estop != act.by_estop:  # the e-stop's own statuses, whatever else holds the goal
            act.by_estop = estop
            if estop:
                res.notes.append("e-stop engaged: holding the goal, robot stopped")
                detail = "held by the emergency stop: robot stopped, goal paused"
                res.statuses.append(StatusEvent(goal_id, NavState.ACTIVE, NavReason.ESTOP, detail))
            else:
                res.notes.append("e-stop released")
                detail = "e-stop released: resuming" if hold is None else f"e-stop released; still held: {hold}"
                res.statuses.append(StatusEvent(goal_id, NavState.ACTIVE, NavReason.NONE, detail))
        if estop or hold is not None:
            if not act.estop:
                act.held_since = now
                if hold is not None and not estop:
                    res.notes.append(f"{hold}: holding the goal, robot stopped")
            act.estop = True
            self.last_command = Command(0.0, 0.0)
            self._feedback(res, now, pose)
            return res
        if act.estop:
            act.estop = False
            act.held_for += now - act.held_since
            act.checkpoint, act.checkpoint_time = None, now
            act.blocked_since = None
            act.need_plan = act.force_switch = True
            res.notes.append("hold released: resuming")
        goal = act.leg
        if goal.time_limit is not None and now - act.started - act.held_for > goal.time_limit:
            return self._finish(res, NavState.ABORTED, NavReason.TIMED_OUT, f"not reached within {goal.time_limit:g} s")
        if pose is None or now - pose_stamp > p.pose_timeout:
            if act.stale_since is None:
                act.stale_since = now
                res.notes.append("pose is stale or missing: stopping")
            self.last_command = Command(0.0, 0.0)
            if now - act.stale_since > p.no_pose_abort:
                return self._finish(res, NavState.ABORTED, NavReason.NO_POSE, f"no fresh pose for {now - act.stale_since:.1f} s")
            return res
        if act.stale_since is not None:
            res.notes.append("pose is fresh again: resuming")
            act.stale_since = None
            act.checkpoint, act.checkpoint_time = None, now
        x, y, _ = pose
        if act.checkpoint is None:
            act.checkpoint, act.checkpoint_time = (x, y), now

        # Goal check (stateful like Nav2's: once xy is reached only the heading is left).
        d_goal = math.hypot(goal.x - x, goal.y - y)
        while act.phase is Phase.FOLLOW and not act.final_leg and d_goal <= goal.xy_tolerance:
            self._next_leg(res, act)
            goal = act.leg
            d_goal = math.hypot(goal.x - x, goal.y - y)
        if act.phase is Phase.FOLLOW and self._xy_reached(act, x, y, d_goal):
            act.phase = Phase.ROTATE
        if act.phase is Phase.ROTATE:
            return self._rotate_to_goal(res, act, now, pose)

        if act.phase is Phase.RECOVER:
            self._recover(res, act, now, pose)
            if self.active is not None:
                self._feedback(res, now, pose)
            return res

        # Replan at 1 Hz, when forced, and faster when the costmap shows the path blocked.
        if self.costmap.version != act.checked_version and len(self.follower.path):
            act.checked_version = self.costmap.version
            ahead = self.follower.path[self.follower.nearest_index(x, y) : act.planned_points]
            if self.planner.blocked(ahead):
                act.need_plan = act.force_switch = True
        due = now - act.last_plan >= (p.blocked_replan_period if act.force_switch else p.replan_period)
        if (act.need_plan and now - act.last_plan >= p.blocked_replan_period) or due:
            self._plan(res, act, now, pose)
            if self.active is None:
                return res
        if not len(self.follower.path):  # waiting for a path (a passing robot blocks the goal)
            self.last_command = Command(0.0, 0.0)
            self._check_blocked(res, act, now, pose, blocked=True)
            self._feedback(res, now, pose)
            return res

        cmd = self.follower.compute(pose, self.last_command.linear, d_goal, final=act.final_leg)
        if cmd.blocked and d_goal <= goal.xy_tolerance:
            act.phase = Phase.ROTATE
            return self._rotate_to_goal(res, act, now, pose)
        if cmd.blocked and cmd.rotating and self._backup_free(pose):
            # Wedged beside an obstacle (the body's rear swings wide): back out at once.
            self._start_recovery(res, act, now, pose, "no room to turn", kind="backup")
            self._feedback(res, now, pose)
            return res
        self.last_command = cmd
        res.linear, res.angular = cmd.linear, cmd.angular
        self._check_blocked(res, act, now, pose, cmd.blocked)
        if self.active is not None and act.phase is Phase.FOLLOW:
            self._check_progress(res, act, now, pose)
        if self.active is not None:
            self._feedback(res, now, pose)
        return res

    # --- parts of the tick -----------------------------------------------------------------------

    def _next_leg(self, res: StepResult, act: _Active) -> None:
        """An intermediate waypoint is passed: plan to the next one at once."""
        act.leg_index += 1
        res.notes.append(f"waypoint {act.leg_index} of {len(act.goal.via) + 1} passed")
        act.need_plan = act.force_switch = True
        act.last_plan = -math.inf
        act.target = None
        act.last_goal_distance = math.inf

    def _xy_reached(self, act: _Active, x: float, y: float, d_goal: float) -> bool:
        goal = act.leg
        if d_goal > goal.xy_tolerance:
            act.last_goal_distance = d_goal
            return False
        tx, ty = act.target or (goal.x, goal.y)
        d_target = math.hypot(tx - x, ty - y)
        slack = goal.xy_tolerance - math.hypot(tx - goal.x, ty - goal.y)
        precision = max(self.params.min_precision, self.params.goal_precision * slack)
        passing = d_target > act.last_goal_distance + 1e-3
        act.last_goal_distance = d_target
        return d_target <= precision or d_goal <= self.params.goal_precision * goal.xy_tolerance or passing

    def _rotate_to_goal(self, res: StepResult, act: _Active, now: float, pose: Pose2) -> StepResult:
        goal = act.leg
        if goal.yaw is None:
            return self._finish(res, NavState.SUCCEEDED)
        err = abs(wrap(goal.yaw - pose[2]))
        if err <= max(0.5 * goal.yaw_tolerance, 0.02):
            return self._finish(res, NavState.SUCCEEDED)
        cmd = rotate_command(pose, goal.yaw, self.params.controller, self.checker)
        if cmd.blocked and err <= goal.yaw_tolerance:
            return self._finish(res, NavState.SUCCEEDED, detail="heading within tolerance; turning further is blocked")
        self.last_command = cmd
        res.linear, res.angular = cmd.linear, cmd.angular
        self._check_blocked(res, act, now, pose, cmd.blocked)
        if self.active is not None:
            self._feedback(res, now, pose)
        return res

    def _plan(self, res: StepResult, act: _Active, now: float, pose: Pose2) -> None:
        p = self.params
        goal = act.leg
        act.last_plan = now
        forced = act.force_switch
        act.need_plan = act.force_switch = False
        reach = max(goal.xy_tolerance, p.final_approach)
        plan = self.planner.plan((pose[0], pose[1]), (goal.x, goal.y), reach)
        pts, target = self._final_path(plan, self.checker) if plan.ok else (plan.points, None)
        if not plan.ok or (target is not None and math.hypot(target[0] - goal.x, target[1] - goal.y) > goal.xy_tolerance):
            static = self.static_planner.plan((pose[0], pose[1]), (goal.x, goal.y), reach)
            if not static.ok:
                self._finish(res, NavState.ABORTED, _PLAN_REASONS[static.status], static.detail)
                return
            _, st_target = self._final_path(static, self.static_checker)
            if st_target is not None and math.hypot(st_target[0] - goal.x, st_target[1] - goal.y) > goal.xy_tolerance:
                detail = "the robot does not fit within tolerance of the goal"
                self._finish(res, NavState.ABORTED, NavReason.GOAL_OCCUPIED, detail)
                return
            # Only the obstacle layer is in the way (another robot, a stale mark): stop, wait for
            # it to clear and let the blocked timer start recoveries.
            if len(self.follower.path) or act.blocked_since is None:  # once per blockage, not per replan
                why = plan.detail if not plan.ok else "the goal is taken by an obstacle the map does not have"
                res.notes.append(f"no way to the goal on the live costmap ({why}); waiting")
            self.follower.set_path(np.zeros((0, 2)))
            act.need_plan = act.force_switch = True
            return
        if len(self.follower.path) and not forced:
            i = self.follower.nearest_index(pose[0], pose[1])
            old_rest = self.follower.path[i : act.planned_points]
            old_cost = self.planner.path_cost(np.concatenate([[pose[:2]], old_rest])) if len(old_rest) else math.inf
            if self.follower.deviation(pose[0], pose[1]) < p.max_deviation and plan.cost > p.path_switch_ratio * old_cost:
                return  # keep following the current path
        act.planned_points = len(plan.points)
        act.target = target
        self.follower.set_path(pts)
        act.last_goal_distance = math.inf
        res.plan = (goal.goal_id, pts)

    def _final_path(self, plan: Plan, checker: CollisionChecker) -> tuple[F64, tuple[float, float] | None]:
        """The plan, extended by a straight final approach when it ends short of the goal, and the
        point the robot will aim for."""
        assert self.active is not None
        goal = self.active.leg
        pts = plan.points
        target = plan.goal
        if plan.goal is not None and plan.goal != (goal.x, goal.y) and len(pts) >= 2:
            # The goal itself is in the inscribed zone: drive the last stretch straight to it when
            # the body fits there (the collision check then guards every tick).
            d = np.asarray([goal.x, goal.y]) - pts[-1]
            heading = math.atan2(d[1], d[0]) if np.hypot(*d) > 1e-6 else 0.0
            n = max(2, math.ceil(float(np.hypot(*d)) / 0.02) + 1)
            line = pts[-1] + np.linspace(0.0, 1.0, n)[:, None] * d
            poses = np.column_stack([line, np.full(n, heading)])
            if not checker.collides(poses).any():
                pts = np.concatenate([pts, line[1:]])
                target = (goal.x, goal.y)
        return pts, target

    def _check_blocked(self, res: StepResult, act: _Active, now: float, pose: Pose2, blocked: bool) -> None:
        if not blocked:
            act.blocked_since = None
            return
        if act.blocked_since is None:
            act.blocked_since = now
            res.notes.append("collision imminent: stopped, replanning")
        act.need_plan = act.force_switch = True
        if now - act.blocked_since >= self.params.blocked_recovery_time:
            self._start_recovery(res, act, now, pose, "blocked by an obstacle")

    def _check_progress(self, res: StepResult, act: _Active, now: float, pose: Pose2) -> None:
        if act.checkpoint is None:
            act.checkpoint, act.checkpoint_time = (pose[0], pose[1]), now
            return
        if math.hypot(pose[0] - act.checkpoint[0], pose[1] - act.checkpoint[1]) >= self.params.progress_distance:
            act.checkpoint, act.checkpoint_time = (pose[0], pose[1]), now
        elif now - act.checkpoint_time > self.params.progress_time:
            why = f"moved less than {self.params.progress_distance:g} m in {self.params.progress_time:g} s"
            self._start_recovery(res, act, now, pose, why)

    def _start_recovery(
        self, res: StepResult, act: _Active, now: float, pose: Pose2, why: str, *, kind: str | None = None
    ) -> None:
        p = self.params
        act.recoveries += 1
        if act.recoveries > p.max_recoveries:
            detail = f"{why}; {p.max_recoveries} recoveries did not help"
            self._finish(res, NavState.ABORTED, NavReason.FAILED_TO_MAKE_PROGRESS, detail)
            return
        kind = kind or _RECOVERIES[(act.recoveries - 1) % len(_RECOVERIES)]
        rec = _Recovery(kind, now, pose)
        if kind == "backup" and not self._backup_free(pose):
            rec.kind = "spin"
        if rec.kind == "spin":
            toward = wrap(math.atan2(act.leg.y - pose[1], act.leg.x - pose[0]) - pose[2])
            rec.direction = 1.0 if toward >= 0 else -1.0
            if not self.checker.rotation_free(pose, rec.direction * p.spin_angle):
                rec.direction = -rec.direction
                if not self.checker.rotation_free(pose, rec.direction * p.spin_angle):
                    rec.kind = "wait"
        res.notes.append(f"recovery {act.recoveries}/{p.max_recoveries}: {rec.kind} ({why})")
        res.linear = res.angular = 0.0
        self.last_command = Command(0.0, 0.0)
        if rec.kind == "clear":
            self.costmap.clear_obstacles()
            self._end_recovery(act, now)
            return
        act.phase = Phase.RECOVER
        act.recovery = rec

    def _backup_free(self, pose: Pose2) -> bool:
        p = self.params
        t = p.backup_distance / p.backup_speed
        return not self.checker.collides(arc(pose, -p.backup_speed, 0.0, np.linspace(0.1, t + 0.5, 8))).any()

    def _end_recovery(self, act: _Active, now: float) -> None:
        act.phase = Phase.FOLLOW
        act.recovery = None
        act.blocked_since = None
        act.checkpoint, act.checkpoint_time = None, now
        act.need_plan = act.force_switch = True
        act.last_plan = -math.inf

    def _recover(self, res: StepResult, act: _Active, now: float, pose: Pose2) -> None:
        p = self.params
        rec = act.recovery
        assert rec is not None
        elapsed = now - rec.started
        done = False
        cmd = Command(0.0, 0.0)
        if rec.kind == "backup":
            moved = math.hypot(pose[0] - rec.origin[0], pose[1] - rec.origin[1])
            if moved >= p.backup_distance or elapsed > p.backup_distance / p.backup_speed + 2.0 or not self._backup_free(pose):
                done = True
            else:
                cmd = Command(-p.backup_speed, 0.0)
        elif rec.kind == "spin":
            target = wrap(rec.origin[2] + rec.direction * p.spin_angle)
            c = rotate_command(pose, target, p.controller, self.checker)
            if abs(wrap(target - pose[2])) < 0.05 or c.blocked or elapsed > p.spin_angle / p.controller.rotate_angular + 3.0:
                done = True
            else:
                cmd = c
        else:
            done = elapsed >= p.wait_time
        if done:
            self._end_recovery(act, now)
            cmd = Command(0.0, 0.0)
        self.last_command = cmd
        res.linear, res.angular = cmd.linear, cmd.angular

    def _feedback(self, res: StepResult, now: float, pose: Pose2 | None) -> None:
        act = self.active
        if act is None or pose is None or now - act.last_feedback < self.params.feedback_period - 1e-9:
            return
        act.last_feedback = now
        leg = act.leg
        if len(self.follower.path):
            remaining = self.follower.remaining(pose[0], pose[1])
        else:
            remaining = math.hypot(leg.x - pose[0], leg.y - pose[1])
        # The legs still ahead, straight from waypoint to waypoint (their plans are not made yet).
        ahead = [*act.goal.via[act.leg_index :], (act.goal.x, act.goal.y)]
        remaining += sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in itertools.pairwise(ahead))
        c = self.params.controller
        eta = remaining / (0.85 * c.max_linear)
        if act.goal.yaw is not None:
            eta += abs(wrap(act.goal.yaw - pose[2])) / c.rotate_angular
        poses_remaining = len(ahead) if act.goal.through_poses else 0
        res.feedback = Feedback(act.goal.goal_id, remaining, eta, now - act.started, act.recoveries, pose, poses_remaining)
