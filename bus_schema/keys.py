"""Every key expression of the auro bus, built by small functions and validated at import.

Builders return keys relative to the bus namespace (default `auro`); `Bus` prefixes them, so
`keys.odom("robot1")` travels as `auro/robot1/odom`. Wildcards appear only in the `ALL_*`
subscription patterns.
"""

from __future__ import annotations

import re

import zenoh

DEFAULT_NAMESPACE = "auro"

_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")


def _chunk(value: str, what: str) -> str:
    if not _CHUNK.match(value):
        raise ValueError(f"{what} {value!r} is not a plain key chunk (letters, digits, _ . -)")
    return value


# --- world and sim -------------------------------------------------------------------------

CLOCK = "clock"
ITEM_HOLDERS = "item_holders"
ITEM_LOG = "item_log"
ESTOP = "estop"
SIM_TRUTH = "sim/truth"
SIM_MISSION = "sim/mission"
SIM_ITEM_LOG_HISTORY = "sim/item_log_history"  # queryable: ItemLogHistoryRequest -> ItemLogHistory
SIM_ESTOP = "sim/estop"  # EStopState: the e-stop state the simulator applied, latched
SIM_TELEPORT = "sim/teleport"  # queryable: Teleport -> TeleportResponse (tests, fault injection)
SVC_ITEM_ASSESSMENT = "svc/item_assessment"
SVC_RANDOM_GOAL = "svc/random_goal"


def pace(participant: str) -> str:
    """Where a paced participant reports the sim time it is waiting for."""
    return f"pace/{_chunk(participant, 'participant')}"


# --- per robot -----------------------------------------------------------------------------


def cmd_vel(robot: str) -> str:
    return f"{_chunk(robot, 'robot')}/cmd_vel"


def odom(robot: str) -> str:
    return f"{_chunk(robot, 'robot')}/odom"


def scan(robot: str) -> str:
    return f"{_chunk(robot, 'robot')}/scan"


def items(robot: str) -> str:
    return f"{_chunk(robot, 'robot')}/items"


def camera(robot: str) -> str:
    return f"{_chunk(robot, 'robot')}/camera"


def pose(robot: str) -> str:
    return f"{_chunk(robot, 'robot')}/pose"


POSE_10HZ_PERIOD = 0.1  # [sim s] `pose_10hz` carries the pose at every multiple of this


def pose_initial(robot: str) -> str:
    """Queryable: an initial pose, or global relocalisation, for the robot's pose service (ROS's `/initialpose`)."""
    return f"{_chunk(robot, 'robot')}/pose/initial"


def pose_10hz(robot: str) -> str:
    """The same map-frame poses as `pose`, only those stamped at multiples of POSE_10HZ_PERIOD:
    for readers that need no more (other robots' controllers, the recorder)."""
    return f"{_chunk(robot, 'robot')}/pose_10hz"


def state(robot: str) -> str:
    return f"{_chunk(robot, 'robot')}/state"


def nav_goal(robot: str) -> str:
    """Queryable: NavGoal -> NavGoalResponse."""
    return f"{_chunk(robot, 'robot')}/nav/goal"


def nav_cancel(robot: str) -> str:
    """Queryable: NavCancel -> NavCancelResponse."""
    return f"{_chunk(robot, 'robot')}/nav/cancel"


def nav_through_poses(robot: str) -> str:
    """Queryable: NavThroughPoses -> NavGoalResponse (Nav2's NavigateThroughPoses)."""
    return f"{_chunk(robot, 'robot')}/nav/through_poses"


def nav_result(robot: str) -> str:
    """Queryable: NavResultRequest -> NavResultReply, the latched last status of a recent goal."""
    return f"{_chunk(robot, 'robot')}/nav/result"


def nav_spin(robot: str) -> str:
    """Queryable: NavSpin -> NavGoalResponse, the Spin behaviour as a goal."""
    return f"{_chunk(robot, 'robot')}/nav/behaviour/spin"


def nav_backup(robot: str) -> str:
    """Queryable: NavBackUp -> NavGoalResponse, the BackUp behaviour as a goal."""
    return f"{_chunk(robot, 'robot')}/nav/behaviour/backup"


def nav_drive_on_heading(robot: str) -> str:
    """Queryable: NavDriveOnHeading -> NavGoalResponse, the DriveOnHeading behaviour as a goal."""
    return f"{_chunk(robot, 'robot')}/nav/behaviour/drive_on_heading"


def nav_wait(robot: str) -> str:
    """Queryable: NavWait -> NavGoalResponse, the Wait behaviour as a goal."""
    return f"{_chunk(robot, 'robot')}/nav/behaviour/wait"


def nav_clear_costmap(robot: str) -> str:
    """Queryable: NavClearCostmap -> NavGoalResponse, the ClearCostmap behaviour as a goal."""
    return f"{_chunk(robot, 'robot')}/nav/behaviour/clear_costmap"


def nav_feedback(robot: str) -> str:
    return f"{_chunk(robot, 'robot')}/nav/feedback"


def nav_status(robot: str) -> str:
    return f"{_chunk(robot, 'robot')}/nav/status"


def nav_plan(robot: str) -> str:
    return f"{_chunk(robot, 'robot')}/nav/plan"


# --- presence ------------------------------------------------------------------------------


def alive(process: str) -> str:
    """Liveliness token of one process, e.g. `alive/controller-robot1`."""
    return f"alive/{_chunk(process, 'process')}"


def alive_pace(participant: str) -> str:
    """Liveliness token held by a paced participant while it drives sim time."""
    return f"alive/pace/{_chunk(participant, 'participant')}"


def alive_pace_input(participant: str) -> str:
    """Liveliness token held, besides `alive_pace`, by a paced participant driven by inputs (it
    acks the inputs it has handled, and the simulator publishes no clock stamp past them)."""
    return f"alive/pace_input/{_chunk(participant, 'participant')}"


# --- subscription patterns -------------------------------------------------------------------

ALL = "**"
ALL_ALIVE = "alive/*"
ALL_PACE = "pace/*"
ALL_CMD_VEL = "*/cmd_vel"
ALL_PACE_ALIVE = "alive/pace/*"
ALL_PACE_INPUT_ALIVE = "alive/pace_input/*"
ALL_POSES = "*/pose"
ALL_POSES_10HZ = "*/pose_10hz"
ALL_STATES = "*/state"
ALL_SCANS = "*/scan"
ALL_ITEMS = "*/items"
ALL_CAMERAS = "*/camera"
ALL_PLANS = "*/nav/plan"
ALL_NAV_STATUS = "*/nav/status"

# Fleet strategy: the shared world model and the robots' claims.
WORLD_ITEMS = "world/items"
WORLD_COVERAGE = "world/coverage"
ALL_FLEET_STATES = "*/fleet/state"


def fleet_state(robot: str) -> str:
    """A fleet controller's FleetState (intent and claims)."""
    return f"{_chunk(robot, 'robot')}/fleet/state"


# Events that must not be lost under congestion (a dropped item log is a lost log.csv row, a
# dropped final status strands a controller, a dropped clock sample leaves the participants that
# wait for it asleep: the simulator publishes only the stamps someone awaits): their publishers
# block briefly instead of dropping. Streams (odometry, scans, detections, pose, feedback) keep
# zenoh's default drop. Which is which is written once, in `bus_schema.registry`.
#
# Keys that paced control loops publish at their ticks (nav planner, world model, controllers):
# loops woken at the same stamp t tick concurrently, so a loop ticking at t can count only on
# another loop's samples stamped before t; samples of the simulator and of input-driven
# participants stamped up to t are all out before the clock reaches t.


def tick_output(rel: str) -> bool:
    """True for keys (or patterns) published by control loops at their ticks (registry's `tick_output`)."""
    from bus_schema import registry  # noqa: PLC0415  (the registry imports this module)

    return any(entry.tick_output for entry in registry.matching(rel))


def must_arrive(rel: str) -> bool:
    """True for keys whose publishers use congestion control BLOCK (registry's delivery); a key
    the registry does not know is droppable."""
    from bus_schema import registry  # noqa: PLC0415  (the registry imports this module)

    entry = registry.lookup(rel)
    return entry is not None and entry.must_arrive


def absolute(relative: str, namespace: str = DEFAULT_NAMESPACE) -> str:
    """The full key expression of a relative key under `namespace`."""
    return f"{namespace}/{relative}"


def relative(absolute_key: str, namespace: str = DEFAULT_NAMESPACE) -> str:
    """Strip `namespace/` from a received key."""
    prefix = f"{namespace}/"
    return absolute_key[len(prefix) :] if absolute_key.startswith(prefix) else absolute_key


def _validate() -> None:
    examples = [
        CLOCK, ITEM_HOLDERS, ITEM_LOG, ESTOP, SIM_ESTOP, SIM_TRUTH, SIM_MISSION, SIM_ITEM_LOG_HISTORY, SIM_TELEPORT,
        SVC_ITEM_ASSESSMENT, SVC_RANDOM_GOAL, pace("controller-robot1"), alive("nav_planner-robot1"),
        alive_pace("nav_planner-robot1"), alive_pace_input("pose-robot1"), ALL, ALL_ALIVE, ALL_PACE, ALL_PACE_ALIVE,
        ALL_PACE_INPUT_ALIVE, ALL_POSES, ALL_POSES_10HZ,
        ALL_CMD_VEL, ALL_STATES, ALL_SCANS, ALL_ITEMS, ALL_CAMERAS, ALL_PLANS, ALL_NAV_STATUS,
        WORLD_ITEMS, WORLD_COVERAGE, ALL_FLEET_STATES,
    ]  # fmt: skip
    per_robot = (
        cmd_vel, odom, scan, items, camera, pose, pose_initial, pose_10hz, state, nav_goal, nav_cancel, nav_feedback, nav_status,
        nav_plan, nav_through_poses, nav_result, nav_spin, nav_backup, nav_drive_on_heading, nav_wait, nav_clear_costmap,
    )  # fmt: skip
    examples.extend(fn("robot1") for fn in (*per_robot, fleet_state))
    for key in examples:
        zenoh.KeyExpr(absolute(key))


_validate()
