"""The NavigateToPose and NavigateThroughPoses behaviour, and the nav planner's own behaviours run
as goals, as a pure state machine: goal lifecycle, replanning, path following, goal and progress
checking, recoveries and the e-stop hold.

One `Navigator` per robot. The service feeds it goals, cancels, scans and a pose per control
tick and publishes what `step` returns (a twist, status events, feedback, a new plan). A goal runs
a behaviour tree (services/nav/tree.py, chosen by the goal's `behaviour` tag; by default Nav2's
NavigateRecovery: compute path at 1 Hz and follow it, on failure clear the costmap / spin / wait /
back up in turn, at most N retries). Its `navigate` leaf is this class's planning, following and
goal checking, with four extras: a replanned path only replaces the current one when it is clearly
cheaper (no flip-flopping between near-equal routes), a stop behind an obstacle fails the leaf
(starting a recovery) after a few seconds rather than only after the 10 s progress window, a robot
wedged with no room to turn backs out at once, and the goal checker keeps closing in until half
the tolerance (or until the distance starts growing) instead of stopping at its edge.

A NavigateThroughPoses goal is a GoalSpec with intermediate waypoints (`via`): the robot plans to
one leg at a time, an intermediate waypoint counts as passed once the robot is within the xy
tolerance of it (heading ignored, as Nav2's RemovePassedGoals), and the last one is the goal's own
pose with the full goal check. Time limit, progress window and recoveries span the whole route.

A behaviour goal (`accept_behaviour`: spin, back up, drive on heading, wait, clear the costmap, as
Nav2's behavior_server actions) runs one behaviour of services/nav/behaviours.py on its own: one
at a time, refused while a navigation goal is active, preempting an earlier behaviour goal, and
preempted by a navigation goal; the e-stop aborts it.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from enum import Enum

import numpy as np
import numpy.typing as npt
import py_trees
from py_trees.common import Status as TreeStatus

from bus_schema.messages import NavReason, NavState
from services.nav import behaviours as bh
from services.nav import tree as bt
from services.nav.controller import CollisionChecker, Command, ControllerParams, PathFollower, rotate_command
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
    max_recoveries: int = 6  # Nav2's NavigateRecovery number_of_retries (a tree's recovery node without its own)
    pose_timeout: float = 0.5  # pose older than this stops the robot [s]
    no_pose_abort: float = 5.0  # ... and aborts the goal after this long [s]
    # The tree's behaviours, Nav2's default tree's values (BackUp 0.30 m at 0.05 m/s, Spin 1.57 rad, Wait 5 s)
    # and nav2_behaviors' defaults (DriveOnHeading 0.15 m at 0.025 m/s, a time allowance of 10 s).
    backup_distance: float = 0.30  # [m]
    backup_speed: float = 0.05  # [m/s]
    spin_angle: float = 1.57  # [rad]
    wait_time: float = 5.0  # [s]
    drive_on_heading_distance: float = 0.15  # [m]
    drive_on_heading_speed: float = 0.025  # [m/s]
    time_allowance: float = 10.0  # a spin, back-up or drive-on-heading not done within this fails [s]
    backout_distance: float = 0.15  # wedged with no room to turn: back out this far at once [m] ...
    backout_speed: float = 0.1  # ... at this speed [m/s]
    trees: bt.TreeParams = field(default_factory=bt.TreeParams)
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
    behaviour: str = ""  # NavGoal.behaviour: chooses the goal's behaviour tree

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


_PLAN_REASONS = {
    PlanStatus.START_OCCUPIED: NavReason.START_OCCUPIED,
    PlanStatus.GOAL_OCCUPIED: NavReason.GOAL_OCCUPIED,
    PlanStatus.NO_VALID_PATH: NavReason.NO_VALID_PATH,
    PlanStatus.OUT_OF_MAP: NavReason.NO_VALID_PATH,
}
BEHAVIOURS = ("spin", "backup", "drive_on_heading", "wait", "clear_costmap")


@dataclass(frozen=True)
class BehaviourGoal:
    """A behaviour run as a goal of its own (Nav2's behavior_server actions); `values` are its
    parameters (the navigator's for those left out)."""

    goal_id: str
    kind: str  # one of BEHAVIOURS
    values: tuple[tuple[str, float], ...] = ()


class _GoalEnded(Exception):
    """Raised inside the tree's tick when a leaf ended the goal (reached, or a permanent failure)."""


@dataclass
class _Task:
    goal: BehaviourGoal
    behaviour: bh.Behaviour
    started: bool = False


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
    recoveries: int = 0  # recoveries started (the tree's and the back-outs), for the feedback
    failure: str = ""  # why the last leaf failed
    tree: py_trees.behaviour.Behaviour | None = None
    tree_name: str = ""
    backout: bh.BackUp | None = None  # backing out with no room to turn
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
        self.task: _Task | None = None  # a behaviour goal
        self.last_command = Command(0.0, 0.0)
        # The tick's inputs and output for the tree's leaves (set by `step` before each tick).
        self._now = 0.0
        self._pose: Pose2 = (0.0, 0.0, 0.0)
        self._res = StepResult()
        self._recovery_label = "recovery"

    @property
    def context(self) -> bh.Context:
        return bh.Context(self.costmap, self.checker, self.params.controller)

    @property
    def active_id(self) -> str | None:
        """The id of the goal running: a navigation goal's or a behaviour goal's."""
        if self.active is not None:
            return self.active.goal.goal_id
        return None if self.task is None else self.task.goal.goal_id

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
        events = self._preempt(goal.goal_id)
        self.active = act = _Active(goal=goal, started=now, checkpoint_time=now)
        act.tree_name, description = bt.choose(self.params.trees, goal.behaviour)
        act.tree = bt.build(description, self._leaf, self.params.max_recoveries, self._on_recovery)
        self.follower.set_path(np.zeros((0, 2)))
        self._set_keep_out(goal.keep_out)
        events.append(StatusEvent(goal.goal_id, NavState.ACTIVE))
        return True, "", events

    def _preempt(self, by: str) -> list[StatusEvent]:
        """End whatever goal runs (navigation or behaviour): CANCELED / PREEMPTED by goal `by`."""
        old = self.active_id
        if old is None:
            return []
        self._clear()
        return [StatusEvent(old, NavState.CANCELED, NavReason.PREEMPTED, f"preempted by {by}")]

    def behaviour_refusal(self, goal: BehaviourGoal) -> str | None:
        """Why a behaviour goal would be refused: a navigation goal is active, or the behaviour or a
        value is unknown or out of range (the ranges of a tree's leaves); None when it would run."""
        if self.active is not None:
            return f"navigation goal {self.active.goal.goal_id} is active: behaviours run only between goals (cancel it first)"
        if goal.kind not in BEHAVIOURS:
            return f"unknown behaviour {goal.kind!r}; known: {', '.join(BEHAVIOURS)}"
        try:
            bt.validate({goal.kind: dict(goal.values)}, "request")
        except bt.TreeError as exc:
            msg = str(exc)
            if "needs a 'navigate' leaf" not in msg:  # the values are fine: it is not a navigation tree
                return msg
        return None

    def accept_behaviour(self, goal: BehaviourGoal, now: float) -> tuple[bool, str, list[StatusEvent]]:
        """Run a behaviour as a goal of its own (preempting an earlier behaviour goal); refused
        while a navigation goal is active (Nav2's behaviour server runs one at a time beside it)."""
        refusal = self.behaviour_refusal(goal)
        if refusal is not None:
            return False, refusal, []
        events = self._preempt(goal.goal_id)
        self.task = _Task(goal, self._make(goal.kind, dict(goal.values), recovery=False))
        events.append(StatusEvent(goal.goal_id, NavState.ACTIVE))
        return True, "", events

    def cancel(self, goal_id: str | None) -> tuple[bool, str, list[StatusEvent]]:
        """Cancel the active goal, a navigation or behaviour goal (any goal when `goal_id` is None)."""
        active = self.active_id
        if active is None:
            return False, "no active goal", []
        if goal_id is not None and goal_id != active:
            return False, f"goal {goal_id} is not the active goal", []
        event = StatusEvent(active, NavState.CANCELED, NavReason.CANCELED, "canceled on request")
        self._clear()
        return True, "", [event]

    def _set_keep_out(self, discs: tuple[tuple[float, float, float], ...]) -> None:
        self.costmap.set_keep_out(discs)
        self.static_planner.costmap.set_keep_out(discs)

    def _clear(self) -> None:
        self._set_keep_out(())
        self.active = None
        self.task = None
        self.follower.set_path(np.zeros((0, 2)))
        self.last_command = Command(0.0, 0.0)

    def _finish(self, res: StepResult, state: NavState, reason: NavReason = NavReason.NONE, detail: str = "") -> StepResult:
        goal_id = self.active_id
        assert goal_id is not None
        res.statuses.append(StatusEvent(goal_id, state, reason, detail))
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
        if self.task is not None:
            return self._step_task(res, now, pose, pose_stamp, estop=estop, hold=hold)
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
        if act.checkpoint is None:
            act.checkpoint, act.checkpoint_time = (pose[0], pose[1]), now
        self._now, self._pose, self._res = now, pose, res
        assert act.tree is not None
        try:
            act.tree.tick_once()
        except _GoalEnded:
            return res
        if act.tree.status == TreeStatus.FAILURE:
            detail = act.failure
            if act.recoveries:
                detail = f"{detail}; {act.recoveries} recoveries did not help"
            return self._finish(res, NavState.ABORTED, NavReason.FAILED_TO_MAKE_PROGRESS, f"{detail} (tree {act.tree_name})")
        if act.tree.status == TreeStatus.SUCCESS:
            detail = f"the behaviour tree {act.tree_name} ended without reaching the goal"
            return self._finish(res, NavState.ABORTED, NavReason.FAILED_TO_MAKE_PROGRESS, detail)
        self._feedback(res, now, pose)
        return res

    def _navigate(self, res: StepResult, act: _Active, now: float, pose: Pose2) -> TreeStatus:
        """The tree's `navigate` leaf: plan at 1 Hz (faster when blocked), follow, check the goal and
        the progress. FAILURE (with `act.failure`) asks for a recovery; a goal reached or a
        permanent failure ends the goal (`self.active` None)."""
        p = self.params
        x, y, _ = pose
        goal = act.leg
        if act.backout is not None:  # backing out with no room to turn, before following again
            out = act.backout.step(self.context, now, pose)
            self._command(res, out.command)
            if out.status is bh.Status.RUNNING:
                return TreeStatus.RUNNING
            res.notes.append(f"back-out ended: {out.detail}")
            act.backout = None
            self._restart_following(act, now)
            return TreeStatus.RUNNING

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
                return TreeStatus.FAILURE
        if not len(self.follower.path):  # waiting for a path (a passing robot blocks the goal)
            self.last_command = Command(0.0, 0.0)
            return self._check_blocked(res, act, now, blocked=True)

        cmd = self.follower.compute(pose, self.last_command.linear, d_goal, final=act.final_leg)
        if cmd.blocked and d_goal <= goal.xy_tolerance:
            act.phase = Phase.ROTATE
            return self._rotate_to_goal(res, act, now, pose)
        if cmd.blocked and cmd.rotating:
            backout = bh.BackUp(p.backout_distance, p.backout_speed, p.backout_distance / p.backout_speed + 2.0)
            if backout.free(self.context, pose, p.backout_distance + bh.CHECK_MARGIN):
                # Wedged beside an obstacle (the body's rear swings wide): back out at once.
                act.recoveries += 1
                res.notes.append(f"recovery {act.recoveries}: back out {p.backout_distance:g} m (no room to turn)")
                backout.start(self.context, now, pose)
                act.backout = backout
                self._command(res, Command(0.0, 0.0))
                return TreeStatus.RUNNING
        self._command(res, cmd)
        status = self._check_blocked(res, act, now, cmd.blocked)
        if status is TreeStatus.RUNNING and act.phase is Phase.FOLLOW:
            status = self._check_progress(act, now, pose)
        return status

    def _command(self, res: StepResult, cmd: Command) -> None:
        self.last_command = cmd
        res.linear, res.angular = cmd.linear, cmd.angular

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

    def _rotate_to_goal(self, res: StepResult, act: _Active, now: float, pose: Pose2) -> TreeStatus:
        goal = act.leg
        if goal.yaw is None:
            self._finish(res, NavState.SUCCEEDED)
            return TreeStatus.SUCCESS
        err = abs(wrap(goal.yaw - pose[2]))
        if err <= max(0.5 * goal.yaw_tolerance, 0.02):
            self._finish(res, NavState.SUCCEEDED)
            return TreeStatus.SUCCESS
        cmd = rotate_command(pose, goal.yaw, self.params.controller, self.checker)
        if cmd.blocked and err <= goal.yaw_tolerance:
            self._finish(res, NavState.SUCCEEDED, detail="heading within tolerance; turning further is blocked")
            return TreeStatus.SUCCESS
        self._command(res, cmd)
        return self._check_blocked(res, act, now, cmd.blocked)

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

    def _check_blocked(self, res: StepResult, act: _Active, now: float, blocked: bool) -> TreeStatus:
        """FAILURE once an imminent collision has stopped the robot for `blocked_recovery_time`."""
        if not blocked:
            act.blocked_since = None
            return TreeStatus.RUNNING
        if act.blocked_since is None:
            act.blocked_since = now
            res.notes.append("collision imminent: stopped, replanning")
        act.need_plan = act.force_switch = True
        if now - act.blocked_since >= self.params.blocked_recovery_time:
            act.failure = "blocked by an obstacle"
            return TreeStatus.FAILURE
        return TreeStatus.RUNNING

    def _check_progress(self, act: _Active, now: float, pose: Pose2) -> TreeStatus:
        """FAILURE when the robot moved less than `progress_distance` in `progress_time` (Nav2's
        SimpleProgressChecker)."""
        if act.checkpoint is None:
            act.checkpoint, act.checkpoint_time = (pose[0], pose[1]), now
            return TreeStatus.RUNNING
        if math.hypot(pose[0] - act.checkpoint[0], pose[1] - act.checkpoint[1]) >= self.params.progress_distance:
            act.checkpoint, act.checkpoint_time = (pose[0], pose[1]), now
        elif now - act.checkpoint_time > self.params.progress_time:
            act.failure = f"moved less than {self.params.progress_distance:g} m in {self.params.progress_time:g} s"
            return TreeStatus.FAILURE
        return TreeStatus.RUNNING

    def _restart_following(self, act: _Active, now: float) -> None:
        """Follow afresh (after a recovery or a back-out): a new plan and progress window."""
        act.phase = Phase.FOLLOW
        act.blocked_since = None
        act.checkpoint, act.checkpoint_time = None, now
        act.need_plan = act.force_switch = True
        act.last_plan = -math.inf

    # --- the tree's leaves and behaviour goals ------------------------------------------------------

    def _leaf(self, kind: str, values: Mapping[str, float]) -> py_trees.behaviour.Behaviour:
        if kind == "navigate":
            return _NavigateLeaf(self)
        return _BehaviourLeaf(self, kind, dict(values))

    def _on_recovery(self, number: int, retries: int) -> None:
        act = self.active
        assert act is not None
        act.recoveries += 1
        self._recovery_label = f"recovery {number}/{retries}"

    def _make(self, kind: str, values: dict[str, float], *, recovery: bool) -> bh.Behaviour:
        """A behaviour with `values`, the navigator's parameters for those left out. A recovery spin
        turns toward the goal first, and the other way when that sweep is blocked."""
        p = self.params
        allowance = values.get("time_allowance", p.time_allowance)
        if kind == "spin":
            angle = values.get("angle", p.spin_angle)
            if recovery and self.active is not None:
                leg, (x, y, yaw) = self.active.leg, self._pose
                toward = wrap(math.atan2(leg.y - y, leg.x - x) - yaw)
                angle = math.copysign(angle, toward if toward != 0 else 1.0)
            return bh.Spin(angle, allowance, either_way=recovery)
        if kind == "backup":
            return bh.BackUp(values.get("distance", p.backup_distance), values.get("speed", p.backup_speed), allowance)
        if kind == "drive_on_heading":
            distance = values.get("distance", p.drive_on_heading_distance)
            return bh.DriveOnHeading(distance, values.get("speed", p.drive_on_heading_speed), allowance)
        if kind == "wait":
            return bh.Wait(values.get("duration", p.wait_time))
        assert kind == "clear_costmap", kind
        return bh.ClearCostmap()

    def _step_task(
        self, res: StepResult, now: float, pose: Pose2 | None, pose_stamp: float, *, estop: bool, hold: str | None
    ) -> StepResult:
        """One tick of a behaviour goal. The e-stop aborts it (a motion is not resumed later), as
        do a hold (no fresh scans) and a missing or stale pose."""
        task = self.task
        assert task is not None
        self.last_command = Command(0.0, 0.0)
        if estop:
            return self._finish(res, NavState.ABORTED, NavReason.ESTOP, "stopped by the emergency stop")
        if hold is not None:
            return self._finish(res, NavState.ABORTED, NavReason.FAILED_TO_MAKE_PROGRESS, f"stopped: {hold}")
        if pose is None or now - pose_stamp > self.params.pose_timeout:
            return self._finish(res, NavState.ABORTED, NavReason.NO_POSE, "no fresh pose")
        ctx = self.context
        if not task.started:
            task.started = True
            task.behaviour.start(ctx, now, pose)
        out = task.behaviour.step(ctx, now, pose)
        if out.status is bh.Status.SUCCESS:
            return self._finish(res, NavState.SUCCEEDED, detail=out.detail)
        if out.status is bh.Status.FAILURE:
            reason = NavReason.TIMED_OUT if out.timed_out else NavReason.FAILED_TO_MAKE_PROGRESS
            return self._finish(res, NavState.ABORTED, reason, out.detail)
        self._command(res, out.command)
        return res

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


class _NavigateLeaf(py_trees.behaviour.Behaviour):
    """The tree's `navigate` leaf: Nav2's PipelineSequence of ComputePathToPose at 1 Hz and
    FollowPath, with the goal checker (Navigator._navigate)."""

    def __init__(self, nav: Navigator) -> None:
        super().__init__("navigate")
        self.nav = nav

    def initialise(self) -> None:
        act = self.nav.active
        assert act is not None
        if act.tree is not None and act.tree.status != TreeStatus.INVALID:  # after a recovery, not at the start
            self.nav._restart_following(act, self.nav._now)

    def update(self) -> TreeStatus:
        nav = self.nav
        act = nav.active
        assert act is not None
        status = nav._navigate(nav._res, act, nav._now, nav._pose)
        if nav.active is None:
            raise _GoalEnded
        return status


class _BehaviourLeaf(py_trees.behaviour.Behaviour):
    """A tree leaf running one of services/nav/behaviours.py's behaviours as a recovery."""

    def __init__(self, nav: Navigator, kind: str, values: dict[str, float]) -> None:
        super().__init__(kind)
        self.nav = nav
        self.kind = kind
        self.values = values
        self.behaviour: bh.Behaviour | None = None

    def initialise(self) -> None:
        nav = self.nav
        act = nav.active
        assert act is not None
        self.behaviour = nav._make(self.kind, self.values, recovery=True)
        self.behaviour.start(nav.context, nav._now, nav._pose)
        nav._res.notes.append(f"{nav._recovery_label}: {self.kind} ({act.failure})")
        nav._command(nav._res, Command(0.0, 0.0))

    def update(self) -> TreeStatus:
        nav = self.nav
        act = nav.active
        assert act is not None and self.behaviour is not None
        out = self.behaviour.step(nav.context, nav._now, nav._pose)
        nav._command(nav._res, out.command)
        if out.status is bh.Status.RUNNING:
            return TreeStatus.RUNNING
        if out.status is bh.Status.FAILURE:
            act.failure = out.detail
            nav._res.notes.append(f"{self.kind} failed: {out.detail}")
            return TreeStatus.FAILURE
        return TreeStatus.SUCCESS
