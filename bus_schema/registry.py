"""The bus's one registry: every key expression with its message type, delivery and parties.

Each entry names a key once, as a template relative to the namespace (`{robot}/cmd_vel`), with
the pydantic type of its payload (of its request and reply, for a queryable), whether it is
per robot, its delivery (must-arrive: congestion control BLOCK on a reliable link; droppable:
zenoh's default DROP), who publishes and reads it and, for a queryable, who may call it. The QoS
of every publisher (`keys.must_arrive`), the fuzzer's targets, the recorder's subscriptions, the
secure deployment's access control (deploy/secure/configs.py) and the README's bus table derive
from it.
"""

from __future__ import annotations

import functools
import re
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum

import zenoh
from pydantic import BaseModel

from bus_schema import keys, world
from bus_schema import messages as m


class Kind(StrEnum):
    TOPIC = "topic"  # put / subscribe
    QUERYABLE = "queryable"  # get / reply, a ROS service or an action's goal and cancel
    TOKEN = "token"  # zenoh liveliness token: presence, no payload


class Delivery(StrEnum):
    MUST_ARRIVE = "must-arrive"  # congestion control BLOCK, reliable: an event that must not be lost
    DROPPABLE = "droppable"  # congestion control DROP: a stream whose next sample supersedes this one
    KEPT = "must-arrive, kept"  # BLOCK, and the publisher caches samples for late or reconnecting readers


class Callers(StrEnum):
    """Who may query a queryable; the secure deployment's access control enforces it."""

    SERVICES = "services"  # any service, not a read-only viewer (a `{robot}/...` key: that robot's processes only)
    ANYONE = "anyone"  # services and read-only viewers: a read without side effects
    # Only the processes on the server's own side: a robot process's own robot (its host), a
    # fleet process's fleet-wide peers (the sim host). For a change that steers what it serves.
    OWN_SIDE = "own side"


@dataclass(frozen=True)
class Entry:
    """One key of the bus. `key` is relative to the namespace; `{robot}` stands for a robot id,
    `{participant}` for a paced process's name, `{process}` for any process's name."""

    key: str
    kind: Kind
    message: type[BaseModel] | None  # the payload of a topic, the request of a queryable
    description: str
    publishers: tuple[str, ...]  # process kinds that put it (serve it, for a queryable)
    readers: tuple[str, ...]  # process kinds that subscribe to it (query it)
    delivery: Delivery = Delivery.DROPPABLE
    reply: type[BaseModel] | None = None  # a queryable's answer; errors are `ServiceError`
    tick_output: bool = False  # published by a paced control loop at its ticks (see `keys.tick_output`)
    callers: Callers = Callers.SERVICES  # who may query a queryable
    # Nominal samples per sim second on each key (per robot for a `{robot}` key); None: on events,
    # or at the stamps a paced loop chooses. `auro bench profile` shows it beside the measured rate.
    rate: float | None = None

    @property
    def per_robot(self) -> bool:
        return "{robot}" in self.key

    @property
    def must_arrive(self) -> bool:
        return self.delivery is not Delivery.DROPPABLE

    @property
    def pattern(self) -> str:
        """The key with each `{...}` placeholder as `*` (one chunk), for matching."""
        return re.sub(r"\{[a-z]+\}", "*", self.key)

    def instance(self, **params: str) -> str:
        """The concrete key, e.g. `entry.instance(robot="robot1")`."""
        return self.key.format(**params)


_SIM = ("simulator",)
_ITEM_RULE_RATE = 1.0 / world.ITEM_RULE_PERIOD  # item_holders and item_log go out at every rule check
_ALL = ("all",)
_PARAMS = ("controller", "nav_planner", "pose", "random_goal", "world_model")  # the processes with a params section

ENTRIES: tuple[Entry, ...] = (
    # --- world and sim ---------------------------------------------------------------------
    Entry(keys.CLOCK, Kind.TOPIC, m.Clock, "sim time, at the stamps the paced loops sleep until", _SIM, _ALL,
          Delivery.MUST_ARRIVE),
    Entry("pace/{participant}", Kind.TOPIC, m.PaceAck,
          "a paced loop's ack: the sim time it waits for, and whether it `follows` (the lock step steps on without it)",
          ("controller", "nav_planner", "pose", "world_model"), _SIM, Delivery.MUST_ARRIVE),
    Entry(keys.ESTOP, Kind.TOPIC, m.EStop, "emergency stop engaged / released", ("auro estop",),
          ("simulator", "nav_planner"), Delivery.MUST_ARRIVE),
    Entry(keys.ITEM_HOLDERS, Kind.TOPIC, m.ItemHolders, "per robot: holding, colour, value", _SIM,
          ("controller", "world_model"), Delivery.MUST_ARRIVE, rate=_ITEM_RULE_RATE),
    Entry(keys.ITEM_LOG, Kind.TOPIC, m.ItemLog, "cumulative delivered counts and values per colour", _SIM,
          ("logger", "recorder", "auro up"), Delivery.KEPT, rate=_ITEM_RULE_RATE),
    Entry(keys.SIM_TRUTH, Kind.TOPIC, m.SimTruth, "ground truth: robot poses, items, holders (never read by robot logic)",
          _SIM, ("recorder", "controller (oracle)", "auro chaos"), rate=world.TRUTH_RATE),
    Entry(keys.SIM_ESTOP, Kind.TOPIC, m.EStopState, "the e-stop state the simulator applied, latched for late joiners",
          _SIM, ("auro estop", "nav_planner"), Delivery.KEPT),
    Entry(keys.SIM_MISSION, Kind.TOPIC, m.MissionInfo,
          "what is being run (robots, seed, duration, camera), and whether the clock waits for input acks", _SIM,
          ("controller (oracle)", "pose"), Delivery.MUST_ARRIVE),
    Entry(keys.SIM_ITEM_LOG_HISTORY, Kind.QUERYABLE, m.ItemLogHistoryRequest,
          "item logs after a sim time, for a restarted logger's gap", _SIM, ("logger",), reply=m.ItemLogHistory),
    # A sim-side control (faults, tests): only the sim host's processes may move robots about.
    Entry(keys.SIM_TELEPORT, Kind.QUERYABLE, m.Teleport, "carry a robot to a map pose (a kidnapping; tests, faults)", _SIM,
          ("auro tests",), reply=m.TeleportResponse, callers=Callers.OWN_SIDE),
    Entry(keys.SVC_ITEM_ASSESSMENT, Kind.QUERYABLE, m.ItemAssessmentRequest, "the report's Item Assessment service",
          ("item_assessment",), ("controller",), reply=m.ItemAssessmentReply, callers=Callers.ANYONE),
    Entry(keys.SVC_RANDOM_GOAL, Kind.QUERYABLE, m.RandomGoalRequest, "the report's Random Goal service",
          ("random_goal",), ("controller",), reply=m.RandomGoalReply, callers=Callers.ANYONE),
    # --- per robot -------------------------------------------------------------------------
    Entry("{robot}/cmd_vel", Kind.TOPIC, m.Twist, "linear x [m/s], angular z [rad/s]; the simulator clamps",
          ("nav_planner",), _SIM, rate=world.NAV_CONTROL_RATE),
    Entry("{robot}/odom", Kind.TOPIC, m.Odometry, "odom-frame pose and twist", _SIM, ("pose", "nav_planner"),
          rate=world.ODOM_RATE),
    Entry("{robot}/scan", Kind.TOPIC, m.LaserScan, "laser scan", _SIM, ("nav_planner", "pose", "recorder"),
          rate=world.LIDAR_RATE),
    Entry("{robot}/items", Kind.TOPIC, m.ItemList, "camera detections", _SIM, ("controller", "world_model", "recorder"),
          rate=world.CAMERA_RATE),
    Entry("{robot}/camera", Kind.TOPIC, m.CameraFrame, "rendered camera image (render mode)", _SIM, ("recorder",),
          rate=world.CAMERA_RATE),
    Entry("{robot}/pose", Kind.TOPIC, m.RobotPose, "map-frame pose (the report's robot_position), at the odometry rate",
          ("pose",), ("controller", "nav_planner"), rate=world.ODOM_RATE),
    Entry("{robot}/pose_10hz", Kind.TOPIC, m.RobotPose, "the poses of `{robot}/pose` stamped at multiples of 0.1 s",
          ("pose",), ("controller", "nav_planner", "world_model", "recorder"), rate=1.0 / keys.POSE_10HZ_PERIOD),
    Entry("{robot}/pose/initial", Kind.QUERYABLE, m.InitialPose,
          "set the pose at run time (ROS's /initialpose), or relocalise globally", ("pose",), ("operator", "tests"),
          reply=m.InitialPoseResponse, callers=Callers.OWN_SIDE),
    Entry("{robot}/state", Kind.TOPIC, m.FsmState, "FSM state and transitions", ("controller",), ("recorder",),
          Delivery.MUST_ARRIVE),
    Entry("{robot}/nav/goal", Kind.QUERYABLE, m.NavGoal, "NavigateToPose goal, with optional soft keep-out discs",
          ("nav_planner",), ("controller",), reply=m.NavGoalResponse, callers=Callers.OWN_SIDE),
    Entry("{robot}/nav/cancel", Kind.QUERYABLE, m.NavCancel, "cancel the active (or a named) goal", ("nav_planner",),
          ("controller",), reply=m.NavCancelResponse, callers=Callers.OWN_SIDE),
    Entry("{robot}/nav/through_poses", Kind.QUERYABLE, m.NavThroughPoses,
          "NavigateThroughPoses goal: waypoints in order, the same feedback and status as a NavigateToPose goal",
          ("nav_planner",), ("operator", "tests"), reply=m.NavGoalResponse, callers=Callers.OWN_SIDE),
    Entry("{robot}/nav/result", Kind.QUERYABLE, m.NavResultRequest,
          "the last status of one of the latest 32 goals (null: the newest), for a client that missed it",
          ("nav_planner",), ("operator", "tests"), reply=m.NavResultReply, callers=Callers.ANYONE),
    Entry("{robot}/nav/behaviour/spin", Kind.QUERYABLE, m.NavSpin,
          "Spin behaviour as a goal: rotate in place by an angle; one behaviour at a time, none during a navigation goal",
          ("nav_planner",), ("operator", "tests"), reply=m.NavGoalResponse, callers=Callers.OWN_SIDE),
    Entry("{robot}/nav/behaviour/backup", Kind.QUERYABLE, m.NavBackUp,
          "BackUp behaviour as a goal: drive straight back by a distance at a speed", ("nav_planner",),
          ("operator", "tests"), reply=m.NavGoalResponse, callers=Callers.OWN_SIDE),
    Entry("{robot}/nav/behaviour/drive_on_heading", Kind.QUERYABLE, m.NavDriveOnHeading,
          "DriveOnHeading behaviour as a goal: drive straight ahead by a distance at a speed", ("nav_planner",),
          ("operator", "tests"), reply=m.NavGoalResponse, callers=Callers.OWN_SIDE),
    Entry("{robot}/nav/behaviour/wait", Kind.QUERYABLE, m.NavWait, "Wait behaviour as a goal: stand still for a duration",
          ("nav_planner",), ("operator", "tests"), reply=m.NavGoalResponse, callers=Callers.OWN_SIDE),
    Entry("{robot}/nav/behaviour/clear_costmap", Kind.QUERYABLE, m.NavClearCostmap,
          "ClearCostmap behaviour as a goal: forget the obstacle layer", ("nav_planner",), ("operator", "tests"),
          reply=m.NavGoalResponse, callers=Callers.OWN_SIDE),
    Entry("{robot}/nav/feedback", Kind.TOPIC, m.NavFeedback, "goal progress: distance and time remaining, recoveries",
          ("nav_planner",), ("controller",), tick_output=True),
    Entry("{robot}/nav/status", Kind.TOPIC, m.NavStatus,
          "goal result: ACTIVE, SUCCEEDED, ABORTED, CANCELED with a reason; the last 16 kept for late subscribers",
          ("nav_planner",), ("controller", "nav_planner"), Delivery.KEPT, tick_output=True),
    Entry("{robot}/nav/plan", Kind.TOPIC, m.NavPlan, "the planned path", ("nav_planner",),
          ("controller", "nav_planner", "recorder"), tick_output=True),
    # --- fleet strategy ----------------------------------------------------------------------
    Entry(keys.WORLD_ITEMS, Kind.TOPIC, m.WorldItems, "the fused item map with claims", ("world_model",), ("controller",),
          tick_output=True, rate=world.CAMERA_RATE),
    Entry(keys.WORLD_COVERAGE, Kind.TOPIC, m.WorldCoverage, "when each cell of the floor was last seen", ("world_model",),
          ("controller",), tick_output=True),
    Entry("{robot}/fleet/state", Kind.TOPIC, m.FleetState, "a robot's intent and claims", ("controller",),
          ("world_model", "controller"), Delivery.MUST_ARRIVE, tick_output=True),
    # --- presence ----------------------------------------------------------------------------
    # --- parameters (bus_schema/params.py) -------------------------------------------------
    Entry("{process}/param/get", Kind.QUERYABLE, m.ParamGet, "a process's parameters: value, unit, range, live",
          _PARAMS, ("auro param",), reply=m.ParamReply, callers=Callers.ANYONE),
    # A set changes how a process drives its robot: no other robot, nor the sim host, may make it.
    Entry("{process}/param/set", Kind.QUERYABLE, m.ParamSet, "change one live parameter; others are refused",
          _PARAMS, ("auro param",), reply=m.ParamReply, callers=Callers.OWN_SIDE),
    Entry("alive/{process}", Kind.TOKEN, None, "liveliness of each process", _ALL, ("auro up", "simulator")),
    Entry("alive/pace/{participant}", Kind.TOKEN, None, "a paced loop drives sim time", ("controller", "nav_planner",
          "pose", "world_model"), _SIM),
    Entry("alive/pace_input/{participant}", Kind.TOKEN, None, "a paced participant driven by inputs (acks each one)",
          ("pose",), _SIM),
)  # fmt: skip

BY_KEY: dict[str, Entry] = {e.key: e for e in ENTRIES}


def topics() -> list[Entry]:
    return [e for e in ENTRIES if e.kind is Kind.TOPIC]


def queryables() -> list[Entry]:
    return [e for e in ENTRIES if e.kind is Kind.QUERYABLE]


@functools.cache
def _exprs() -> list[tuple[Entry, zenoh.KeyExpr]]:
    # Fixed keys before templates, so that `world/items` is not taken for `{robot}/items`.
    ordered = sorted(ENTRIES, key=lambda e: "{" in e.key)
    return [(e, zenoh.KeyExpr(keys.absolute(e.pattern))) for e in ordered]


ROBOT_ID = r"robot[1-9][0-9]?"  # as `messages.RobotId` (tests check that they agree)
_PLACEHOLDERS = {"robot": ROBOT_ID, "participant": r"[A-Za-z0-9_.\-]+", "process": r"[A-Za-z0-9_.\-]+"}


@functools.cache
def _regexes() -> list[tuple[Entry, re.Pattern[str]]]:
    out = []
    for entry, _ in _exprs():
        parts = re.split(r"\{([a-z]+)\}", entry.key)  # literal, name, literal, ...
        body = "".join(re.escape(p) if i % 2 == 0 else f"(?:{_PLACEHOLDERS[p]})" for i, p in enumerate(parts))
        out.append((entry, re.compile(f"^{body}$")))
    return out


@functools.cache
def lookup(rel: str) -> Entry | None:
    """The entry of a concrete relative key (`robot1/odom` -> `{robot}/odom`), or None; a
    `{robot}` chunk must be a robot id (`sim/state` is no robot's state)."""
    for entry, regex in _regexes():
        if regex.match(rel):
            return entry
    return None


@functools.cache
def matching(rel: str) -> tuple[Entry, ...]:
    """The entries whose keys intersect a key or a subscription pattern (`*/pose`)."""
    expr = zenoh.KeyExpr(keys.absolute(rel))
    return tuple(entry for entry, pattern in _exprs() if pattern.intersects(expr))


ROBOT_KINDS = ("controller", "nav_planner", "pose")  # process kinds that run once per robot, as `{kind}-{robot}`


def process_names(kinds: Sequence[str], robots: Sequence[str]) -> list[str]:
    """The processes of `kinds` in a mission of `robots`: `{kind}-{robot}` per robot for robot
    processes, the kind alone for the fleet's own (world_model, random_goal, ...)."""
    per_robot = [f"{kind}-{robot}" for robot in robots for kind in kinds if kind in ROBOT_KINDS]
    return [*per_robot, *(kind for kind in kinds if kind not in ROBOT_KINDS)]


def paced_participants(robots: Sequence[str]) -> list[str]:
    """The names of the paced participants of a mission."""
    return process_names(BY_KEY["pace/{participant}"].publishers, robots)


def read_by(reader: str) -> list[Entry]:
    """The topics a process kind subscribes to, as the registry lists them."""
    return [e for e in topics() if reader in e.readers]


def subscription(entry: Entry, robots: Sequence[str]) -> list[str]:
    """The keys that subscribe to `entry` in a mission of `robots`: its pattern (`*/scan`), or each
    robot's key where the pattern would also match another fixed key (`*/items` is `world/items` too)."""
    if any(other is not entry and "{" not in other.key for other in matching(entry.pattern)):
        return instances(entry, robots)
    return [entry.pattern]


def instances(entry: Entry, robots: Sequence[str]) -> list[str]:
    """The concrete keys of `entry` in a mission of `robots`."""
    if "{robot}" in entry.key:
        return [entry.instance(robot=r) for r in robots]
    if "{participant}" in entry.key:
        return [entry.instance(participant=p) for p in paced_participants(robots)]
    if "{process}" in entry.key and entry.kind is not Kind.TOKEN:  # a queryable of each process that serves it
        return [entry.instance(process=p) for p in process_names(entry.publishers, robots)]
    if "{" in entry.key:
        return []  # alive/{process}: tokens, not fuzzed
    return [entry.key]


def markdown_table() -> str:
    """The README's bus table, one row per entry."""
    lines = [
        "| key (under `auro/`) | message | delivery | per sim s | from -> to | content |",
        "| --- | --- | --- | ---: | --- | --- |",
    ]
    for e in ENTRIES:
        if e.kind is Kind.QUERYABLE:
            assert e.message is not None and e.reply is not None
            message = f"`{e.message.__name__}` -> `{e.reply.__name__}`"
            delivery = "queryable" if e.callers is Callers.SERVICES else f"queryable, callers: {e.callers.value}"
        elif e.kind is Kind.TOKEN:
            message, delivery = "-", "liveliness token"
        else:
            assert e.message is not None
            message, delivery = f"`{e.message.__name__}`", e.delivery.value
        rate = "-" if e.rate is None else f"{e.rate:g}"
        lines.append(
            f"| `{e.key}` | {message} | {delivery} | {rate} | {', '.join(e.publishers)} -> {', '.join(e.readers)} "
            f"| {e.description} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    import sys

    sys.stdout.write(markdown_table() + "\n")
