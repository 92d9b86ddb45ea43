"""The nav planner's section of the parameters file: navigator, path follower, planner, costmap,
velocity smoother, collision monitor and the other robots' costmap layer.

Navigator, path-follower, smoother, collision-monitor and robots-layer values are read at each
tick, so they may change while a mission runs (`auro param set nav_planner-robot1
controller.max_linear 0.2`); the planner and costmap are built once from theirs.
"""

from __future__ import annotations

import dataclasses
import math

from pydantic import BaseModel

from bus_schema.params import apply, group, group_model, section_model, spec
from services.nav.collision_monitor import MonitorParams
from services.nav.controller import ControllerParams
from services.nav.costmap import CostmapParams
from services.nav.navigator import NavigatorParams
from services.nav.planner import PlannerParams
from services.nav.robots_layer import RobotsLayerParams
from services.nav.smoother import SmootherParams
from services.nav.tree import TREES, TreeError, TreeParams, check_params

SECTION = "nav_planner"

Navigator = group_model("NavigatorGroup", NavigatorParams, {
    "replan_period": spec("s", 0.05, 30.0, "replan at this period while following (Nav2's 1 Hz)", live=True),
    "blocked_replan_period": spec("s", 0.05, 30.0, "fastest replanning while the path is blocked", live=True),
    "path_switch_ratio": spec("", 0.1, 1.0, "a new path must cost less than this share of the old one's rest", live=True),
    "max_deviation": spec("m", 0.05, 2.0, "off the path by more than this forces the new plan", live=True),
    "progress_distance": spec("m", 0.01, 5.0, "progress check: move at least this far ...", live=True),
    "progress_time": spec("s", 0.5, 120.0, "... within this time, or recover (Nav2 SimpleProgressChecker)", live=True),
    "blocked_recovery_time": spec("s", 0.1, 60.0, "stopped by an imminent collision this long starts a recovery", live=True),
    "max_recoveries": spec("", 0, 100, "recoveries before the goal aborts (Nav2's number_of_retries)", live=True),
    "pose_timeout": spec("s", 0.05, 10.0, "a pose older than this stops the robot", live=True),
    "no_pose_abort": spec("s", 0.1, 60.0, "... and aborts the goal after this long", live=True),
    "backup_distance": spec("m", 0.01, 5.0, "a tree's back-up without its own distance (Nav2's default tree: 0.30)",
                            live=True),
    "backup_speed": spec("m/s", 0.01, 0.26, "... and speed (Nav2's default tree: 0.05)", live=True),
    "spin_angle": spec("rad", 0.01, 4 * math.pi, "a tree's spin without its own angle (Nav2's default tree: 1.57)",
                       live=True),
    "wait_time": spec("s", 0.0, 600.0, "a tree's wait without its own duration (Nav2's default tree: 5)", live=True),
    "drive_on_heading_distance": spec("m", 0.01, 5.0, "a tree's drive-on-heading without its own distance", live=True),
    "drive_on_heading_speed": spec("m/s", 0.01, 0.26, "... and speed (Nav2's defaults: 0.15 m at 0.025 m/s)", live=True),
    "time_allowance": spec("s", 0.1, 600.0, "a spin, back-up or drive-on-heading not done within this fails (Nav2's 10)",
                           live=True),
    "backout_distance": spec("m", 0.0, 1.0, "wedged with no room to turn: back out this far at once ...", live=True),
    "backout_speed": spec("m/s", 0.01, 0.26, "... at this speed", live=True),
    "feedback_period": spec("s", 0.05, 10.0, "between two feedback messages", live=True),
    "goal_precision": spec("", 0.05, 1.0, "keep closing in until this share of the xy tolerance", live=True),
    "min_precision": spec("m", 0.0, 0.5, "closing in never aims closer than this", live=True),
    "final_approach": spec("m", 0.0, 1.0, "an untraversable goal is planned to a cell this close, then approached straight",
                           live=True),
})  # fmt: skip

Controller = group_model("ControllerGroup", ControllerParams, {
    "max_linear": spec("m/s", 0.0, 0.26, "top tracking speed (the robot's limit is 0.26)", live=True),
    "max_angular": spec("rad/s", 0.1, 1.82, "top yaw rate while tracking", live=True),
    "rotate_angular": spec("rad/s", 0.1, 1.82, "yaw rate of a rotation in place", live=True),
    "max_angular_accel": spec("rad/s^2", 0.1, 20.0, "yaw acceleration limit (Nav2 RPP)", live=True),
    "max_linear_accel": spec("m/s^2", 0.1, 20.0, "linear acceleration limit (Nav2 RPP)", live=True),
    "lookahead_time": spec("s", 0.1, 10.0, "lookahead distance = speed x this", live=True),
    "min_lookahead": spec("m", 0.05, 3.0, "shortest lookahead", live=True),
    "max_lookahead": spec("m", 0.05, 5.0, "longest lookahead", live=True),
    "rotate_to_heading_min_angle": spec("rad", 0.0, math.pi, "rotate in place when the path turns more than this",
                                        live=True),
    "regulated_min_radius": spec("m", 0.0, 10.0, "slow down below this turning radius", live=True),
    "proximity_slow_clearance": spec("m", 0.0, 3.0, "slow down with less origin clearance than this", live=True),
    "proximity_min_scale": spec("", 0.05, 1.0, "speed factor at the planning radius", live=True),
    "approach_gain": spec("1/s", 0.1, 20.0, "near the goal v <= gain x distance left", live=True),
    "min_approach_linear": spec("m/s", 0.0, 0.26, "slowest approach speed", live=True),
    "collision_horizon": spec("s", 0.1, 5.0, "motion checked ahead for collisions", live=True),
    "collision_step": spec("s", 0.01, 1.0, "time step of that check", live=True),
    "footprint_padding": spec("m", 0.0, 0.2, "added around the body box by the collision check"),
})  # fmt: skip

Planner = group_model("PlannerGroup", PlannerParams, {
    "cost_weight": spec("", 0.0, 100.0, "how strongly cost lengthens an edge (NavFn's cost factor)"),
    "start_escape_radius": spec("m", 0.0, 2.0, "how far to look for a free cell from an inscribed start"),
    "smooth_iterations": spec("", 0, 1000, "path smoother iterations"),
    "smooth_weight": spec("", 0.0, 1.0, "smoother's w_smooth (Nav2 simple smoother)"),
    "data_weight": spec("", 0.0, 1.0, "smoother's w_data"),
})  # fmt: skip

Costmap = group_model("CostmapGroup", CostmapParams, {
    "robot_radius": spec("m", 0.05, 1.0, "planning radius of the robot"),
    "planning_margin": spec("m", 0.0, 0.5, "added to the radius for the inscribed zone"),
    "inflation_radius": spec("m", 0.0, 3.0, "cost inflation radius"),
    "cost_scaling_factor": spec("1/m", 0.01, 100.0, "exponential decay of inflated cost"),
    "obstacle_max_range": spec("m", 0.1, 3.5, "scan returns mark obstacles up to this range"),
    "raytrace_max_range": spec("m", 0.1, 3.5, "scan rays clear cells up to this range"),
    "static_margin": spec("m", 0.0, 0.5, "returns this close to the static map are the map itself"),
    "self_radius": spec("m", 0.0, 0.5, "returns closer to the lidar are the robot's own body"),
})  # fmt: skip

Smoother = group_model("VelocitySmootherGroup", SmootherParams, {
    "enabled": spec("", None, None, "smooth cmd_vel (Nav2 velocity_smoother); a stop always goes out at once", live=True),
    "max_linear": spec("m/s", 0.0, 0.26, "|linear| bound (Nav2 max_velocity[0])", live=True),
    "max_angular": spec("rad/s", 0.0, 1.82, "|angular| bound (Nav2 max_velocity[2])", live=True),
    "max_linear_accel": spec("m/s^2", 0.01, 20.0, "linear acceleration bound (Nav2 max_accel[0])", live=True),
    "max_linear_decel": spec("m/s^2", 0.01, 20.0, "linear deceleration bound, a magnitude (Nav2 max_decel[0])",
                             live=True),
    "max_angular_accel": spec("rad/s^2", 0.01, 50.0, "angular acceleration bound (Nav2 max_accel[2])", live=True),
    "max_angular_decel": spec("rad/s^2", 0.01, 50.0, "angular deceleration bound, a magnitude (Nav2 max_decel[2])",
                              live=True),
    "max_linear_jerk": spec("m/s^3", 0.0, 1000.0, "linear jerk bound, 0 for none", live=True),
    "max_angular_jerk": spec("rad/s^3", 0.0, 1000.0, "angular jerk bound, 0 for none", live=True),
    "linear_deadband": spec("m/s", 0.0, 0.26, "|linear| below this is sent as 0 (Nav2 deadband_velocity[0])", live=True),
    "angular_deadband": spec("rad/s", 0.0, 1.82, "|angular| below this is sent as 0 (Nav2 deadband_velocity[2])",
                             live=True),
})  # fmt: skip

Monitor = group_model("CollisionMonitorGroup", MonitorParams, {
    "enabled": spec("", None, None, "check cmd_vel against the lidar after the smoother (Nav2 collision_monitor)",
                    live=True),
    "stop_distance": spec("m", 0.0, 0.5, "stop zone: this far beyond the body's front and back faces", live=True),
    "stop_margin": spec("m", 0.0, 0.3, "... and this far beside its sides; no rotation brings the body closer", live=True),
    "stop_min_points": spec("", 1, 360, "lidar points in the stop zone that trigger it (Nav2 min_points)", live=True),
    "slowdown_distance": spec("m", 0.0, 1.0, "slowdown zone: this far beyond the front and back faces", live=True),
    "slowdown_margin": spec("m", 0.0, 0.5, "... and this far beside the sides", live=True),
    "slowdown_min_points": spec("", 1, 360, "points ahead in the slowdown zone that trigger it", live=True),
    "slowdown_ratio": spec("", 0.0, 1.0, "command scale while slowed (Nav2 slowdown_ratio)", live=True),
    "rotation_check_time": spec("s", 0.0, 2.0, "a rotation bringing the body within stop_margin of a point within this is cut",
                                live=True),
})  # fmt: skip

Robots = group_model("RobotsLayerGroup", RobotsLayerParams, {
    "enabled": spec("", None, None, "a costmap layer of the other robots' footprints and plans, from the bus", live=True),
    "footprint_radius": spec("m", 0.05, 1.0, "another robot's body as a disc; inflated like an obstacle", live=True),
    "plan_horizon": spec("m", 0.0, 10.0, "the stretch of another robot's plan ahead of it that costs", live=True),
    "plan_cost": spec("", 0, 252, "cost at that stretch's near end, falling to 0 at its far end", live=True),
    "plan_max_offset": spec("m", 0.05, 5.0, "a plan farther than this from its robot is stale: ignored", live=True),
    "pose_max_age": spec("s", 0.1, 60.0, "a robot whose newest pose is older than this is left out", live=True),
})  # fmt: skip

Trees = group_model("BehaviourTreesGroup", TreeParams, {
    "default": spec("", None, None, f"the behaviour tree of a goal whose behaviour is not mapped: {', '.join(TREES)} "
                    "or custom", live=True),
    "by_behaviour": spec("", None, None, "NavGoal.behaviour -> tree, e.g. SEARCH=no_backup,HOME=nav2_default", live=True),
    "custom": spec("", None, None, "a tree description in JSON (see services/nav/tree.py), chosen by the name custom",
                   live=True),
})  # fmt: skip

Section = section_model("NavPlannerSection", {"navigator": Navigator, "controller": Controller, "planner": Planner,
                                              "costmap": Costmap, "velocity_smoother": Smoother,
                                              "collision_monitor": Monitor, "behaviour_trees": Trees,
                                              "robots_layer": Robots})  # fmt: skip


def navigator_params(section: BaseModel) -> NavigatorParams:
    """The NavigatorParams (with its controller and planner) a section holds."""
    controller = apply(ControllerParams(), group(section, "controller"))
    planner = apply(PlannerParams(), group(section, "planner"))
    trees = apply(TreeParams(), group(section, "behaviour_trees"))
    return apply(NavigatorParams(), group(section, "navigator"), controller=controller, planner=planner, trees=trees)


def tree_problem(section: BaseModel) -> str | None:
    """What is wrong with the section's behaviour trees (a tree that does not exist or a malformed
    description, named in full), or None."""
    try:
        check_params(apply(TreeParams(), group(section, "behaviour_trees")))
    except TreeError as exc:
        return f"{SECTION}.{exc}"
    return None


def costmap_params(section: BaseModel) -> CostmapParams:
    return apply(CostmapParams(), group(section, "costmap"))


def live_update(current: NavigatorParams, section: BaseModel) -> NavigatorParams:
    """`current` with the section's live values (the navigator, controller and behaviour-tree groups);
    the rest stays. ValueError for trees that cannot be used (ParamServer then refuses the set)."""
    if problem := tree_problem(section):
        raise ValueError(problem)
    new = navigator_params(section)
    controller = dataclasses.replace(new.controller, footprint_padding=current.controller.footprint_padding)
    return dataclasses.replace(new, controller=controller, planner=current.planner)


def smoother_params(section: BaseModel) -> SmootherParams:
    return apply(SmootherParams(), group(section, "velocity_smoother"))


def monitor_params(section: BaseModel) -> MonitorParams:
    return apply(MonitorParams(), group(section, "collision_monitor"))


def robots_layer_params(section: BaseModel) -> RobotsLayerParams:
    return apply(RobotsLayerParams(), group(section, "robots_layer"))
