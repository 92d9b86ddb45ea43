"""Every payload on the auro bus: frozen, strict pydantic models with units in descriptions.

Floats are finite (NaN and inf are refused at validation), unknown fields are refused, and
every message that describes the world carries `stamp`, the sim time [s] it refers to.
"""

from __future__ import annotations

import math
from enum import StrEnum
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, model_validator

Finite = Annotated[float, Field(allow_inf_nan=False)]
Stamp = Annotated[float, Field(ge=0.0, allow_inf_nan=False, description="sim time [s]")]
RobotId = Annotated[str, Field(pattern=r"^robot[1-9][0-9]?$", description="robot id, e.g. robot1")]
Yaw = Annotated[float, Field(ge=-10.0, le=10.0, allow_inf_nan=False, description="heading [rad]")]
# Arena coordinates stay well inside +/-10 m; anything outside is a broken sender.
Coord = Annotated[float, Field(ge=-10.0, le=10.0, allow_inf_nan=False)]


class Message(BaseModel):
    """Base of every bus payload."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)


class Colour(StrEnum):
    RED = "RED"
    GREEN = "GREEN"
    BLUE = "BLUE"


ITEM_VALUES: dict[Colour, int] = {Colour.RED: 5, Colour.GREEN: 10, Colour.BLUE: 15}


# --- time ------------------------------------------------------------------------------


class Clock(Message):
    stamp: Stamp
    speed: Finite = Field(0.0, ge=0.0, description="target real-time factor; 0 means as fast as possible")


class PaceAck(Message):
    """A paced participant tells the simulator how far its work has got: a control loop, that it
    has finished all work before `awaiting` [s] (the sim time it sleeps until); an input-driven
    participant (one holding `alive/pace_input/{name}`, the pose service), that it has handled
    every input stamped before `awaiting`."""

    participant: str = Field(min_length=1, max_length=128)
    awaiting: Stamp
    # True: a loop whose outputs the simulator never reads and which reads every input by its
    # stamp (never one stamped after its tick), so that in the exact lock step the world may
    # step on to the next stamp while it finishes its tick; the clock of that stamp still waits
    # for it. False (the default, always safe): the world waits for it before it steps.
    follows: bool = False


# --- motion and sensors ------------------------------------------------------------------


class Twist(Message):
    stamp: Stamp
    linear_x: Finite = Field(ge=-5.0, le=5.0, description="forward speed [m/s]")
    angular_z: Finite = Field(ge=-20.0, le=20.0, description="yaw rate [rad/s], counter-clockwise positive")


class Odometry(Message):
    """Odom-frame pose of base_footprint and its body-frame twist."""

    stamp: Stamp
    # Odometry drifts without bound in principle; only absurd values are refused.
    x: Finite = Field(ge=-1e4, le=1e4, description="odom-frame x [m]")
    y: Finite = Field(ge=-1e4, le=1e4, description="odom-frame y [m]")
    yaw: Yaw
    linear_x: Finite = Field(ge=-5.0, le=5.0, description="forward speed [m/s]")
    angular_z: Finite = Field(ge=-20.0, le=20.0, description="yaw rate [rad/s]")


class LaserScan(Message):
    """A 2-D scan in the lidar frame; ranges[i] is at angle_min + i * angle_increment."""

    stamp: Stamp
    # One turn either way: a receiver computes angle_min + i * angle_increment for up to 4096 rays.
    angle_min: Finite = Field(ge=-2 * math.pi, le=2 * math.pi, description="angle of the first ray [rad]")
    angle_increment: Finite = Field(gt=0.0, le=2 * math.pi, description="angle between rays [rad]")
    range_min: Finite = Field(ge=0.0, description="closest valid return [m]")
    range_max: Finite = Field(gt=0.0, description="farthest valid return [m]")
    ranges: list[Annotated[float, Field(ge=0.0, le=100.0, allow_inf_nan=False)] | None] = Field(
        max_length=4096, description="range per ray [m]; null where the ray returned nothing"
    )


class Item(Message):
    """One camera detection, in the original assessment's pixel convention."""

    x: int = Field(ge=-2000, le=2000, description="int(320 - cx) [px], positive = left of image centre")
    y: int = Field(ge=-2000, le=2000, description="int(240 - cy) [px], positive = above image centre")
    diameter: int = Field(ge=0, le=2000, description="2 * int(r) of the enclosing circle [px]")
    colour: Colour
    value: int = Field(ge=0, le=1000, description="points scored when delivered")


class ItemList(Message):
    stamp: Stamp
    items: list[Item] = Field(max_length=256)


class CameraFrame(Message):
    """A rendered camera image for the recorder (render mode only)."""

    stamp: Stamp
    width: int = Field(gt=0, le=4096)
    height: int = Field(gt=0, le=4096)
    jpeg_base64: str = Field(max_length=4_000_000, description="JPEG bytes, base64")


class RobotPose(Message):
    """Map-frame pose of base_footprint (the report's robot_position)."""

    stamp: Stamp
    x: Coord = Field(description="map-frame x [m]")
    y: Coord = Field(description="map-frame y [m]")
    yaw: Yaw
    localised: bool = Field(True, description="false while the estimate is not trusted")


class InitialPose(Message):
    """Where the robot is, told to its pose service at run time (ROS's `/initialpose`), or a request
    to relocalise globally (AMCL's `reinitialize_global_localization`)."""

    x: Coord | None = Field(None, description="map-frame x [m]; null with global_localisation")
    y: Coord | None = Field(None, description="map-frame y [m]; null with global_localisation")
    yaw: Yaw | None = Field(None, description="map-frame heading [rad]; null with global_localisation")
    covariance: list[Finite] | None = Field(
        None, min_length=9, max_length=9,
        description="3x3 row-major covariance of x [m], y [m], yaw [rad] (only the diagonal is used); "
        "null: the localiser's initial_sigma. An xy std above its localised_sigma spreads particles there",
    )  # fmt: skip
    global_localisation: bool = Field(False, description="forget the pose and relocalise over the whole map")

    @model_validator(mode="after")
    def _pose_or_global(self) -> InitialPose:
        given = [v is not None for v in (self.x, self.y, self.yaw)]
        if self.global_localisation and any(given):
            raise ValueError("global_localisation takes no x, y, yaw")
        if not self.global_localisation and not all(given):
            raise ValueError("x, y and yaw are required unless global_localisation is set")
        if self.covariance is not None and min(self.covariance[0], self.covariance[4], self.covariance[8]) < 0:
            raise ValueError("the covariance's diagonal must not be negative")
        return self


class InitialPoseResponse(Message):
    accepted: bool
    reason: str = Field("", max_length=256)
    stamp: Stamp = Field(description="the odometry stamp the pose was applied at [s]")


# --- items -------------------------------------------------------------------------------


class ItemHolder(Message):
    robot_id: RobotId
    holding_item: bool
    item_colour: Colour | None = None
    item_value: int = Field(0, ge=0, le=1000)


class ItemHolders(Message):
    stamp: Stamp
    data: list[ItemHolder] = Field(max_length=16)


class ItemLog(Message):
    """Cumulative delivered items, as the original item manager's log."""

    stamp: Stamp
    red_count: int = Field(ge=0)
    green_count: int = Field(ge=0)
    blue_count: int = Field(ge=0)
    total_count: int = Field(ge=0)
    red_value: int = Field(ge=0)
    green_value: int = Field(ge=0)
    blue_value: int = Field(ge=0)
    total_value: int = Field(ge=0)


class ItemLogHistoryRequest(Message):
    """Ask the simulator for the item logs it published after sim time `after` (a restarted
    logger fills a gap with it)."""

    after: Stamp = Field(description="only item logs stamped later than this [sim s]")
    limit: int = Field(5000, ge=1, le=5000, description="most item logs in one reply")


class ItemLogHistory(Message):
    items: list[ItemLog] = Field(max_length=5000, description="in sim-time order")
    more: bool = Field(description="later item logs remain: ask again after the last stamp")


# --- navigation (NavigateToPose over the bus) ---------------------------------------------


class KeepOut(Message):
    """A soft keep-out disc: plans go around it when a way around exists (Nav2's keepout filter)."""

    x: Coord = Field(description="map-frame centre x [m]")
    y: Coord = Field(description="map-frame centre y [m]")
    radius: Finite = Field(gt=0.0, le=1.0, description="[m]")


# A request's stamp is the client's sim time when it sent it: the navigator applies it at its first
# tick after that stamp, so a lock-step run does not depend on which of the two loops woke first.
_REQUEST_STAMP = (
    "the client's sim time when it sent this [s]; it takes effect at the navigator's first tick after it "
    "(null: after the navigator's present time)"
)


class NavGoal(Message):
    goal_id: str = Field(min_length=1, max_length=64)
    stamp: Stamp | None = Field(None, description=_REQUEST_STAMP)
    x: Coord = Field(description="map-frame goal x [m]")
    y: Coord = Field(description="map-frame goal y [m]")
    yaw: Yaw | None = Field(None, description="goal heading [rad]; null = any heading")
    xy_tolerance: Finite = Field(0.25, gt=0.0, le=5.0, description="position tolerance [m]")
    yaw_tolerance: Finite = Field(0.25, gt=0.0, le=7.0, description="heading tolerance [rad]")
    time_limit: Finite | None = Field(None, gt=0.0, le=3600.0, description="abort after this long [s]; null = none")
    behaviour: str = Field("", max_length=64, description="free-form tag, e.g. ITEM, HOME, SEARCH")
    keep_out: list[KeepOut] = Field(
        default_factory=list, max_length=64,
        description="discs the plan avoids when it can, e.g. items a holding robot must not drive over",
    )  # fmt: skip


class NavGoalResponse(Message):
    goal_id: str
    accepted: bool
    reason: str = Field("", max_length=256)


class NavCancel(Message):
    goal_id: str | None = Field(None, max_length=64, description="null cancels whatever goal is active")
    stamp: Stamp | None = Field(None, description=_REQUEST_STAMP)


class NavCancelResponse(Message):
    goal_id: str | None
    canceled: bool
    reason: str = Field("", max_length=256)


class NavFeedback(Message):
    stamp: Stamp
    goal_id: str
    distance_remaining: Finite = Field(ge=0.0, description="along the current plan [m]")
    estimated_time_remaining: Finite = Field(ge=0.0, description="[s]")
    navigation_time: Finite = Field(ge=0.0, description="since the goal was accepted [s]")
    number_of_recoveries: int = Field(ge=0)
    x: Coord = Field(description="current map-frame x [m]")
    y: Coord = Field(description="current map-frame y [m]")
    yaw: Yaw
    number_of_poses_remaining: int = Field(
        0, ge=0, le=64,
        description="NavigateThroughPoses: waypoints not yet reached, the final one included (0 for a NavigateToPose goal)",
    )  # fmt: skip


class Waypoint(Message):
    """One pose of a NavigateThroughPoses route."""

    x: Coord = Field(description="map-frame x [m]")
    y: Coord = Field(description="map-frame y [m]")
    yaw: Yaw | None = Field(None, description="heading [rad], checked at the final waypoint only; null = any heading")


class NavThroughPoses(Message):
    """A NavigateThroughPoses goal: drive through `poses` in order (Nav2's NavigateThroughPoses). The
    intermediate ones count as passed within `xy_tolerance` whatever the heading; the last one is
    checked as a NavGoal is. Answered with NavGoalResponse; feedback and status as for NavGoal."""

    goal_id: str = Field(min_length=1, max_length=64)
    stamp: Stamp | None = Field(None, description=_REQUEST_STAMP)
    poses: list[Waypoint] = Field(min_length=1, max_length=64, description="the route, in driving order")
    xy_tolerance: Finite = Field(0.25, gt=0.0, le=5.0, description="position tolerance at every waypoint [m]")
    yaw_tolerance: Finite = Field(0.25, gt=0.0, le=7.0, description="heading tolerance at the final waypoint [rad]")
    time_limit: Finite | None = Field(None, gt=0.0, le=3600.0, description="abort after this long [s]; null = none")
    behaviour: str = Field("", max_length=64, description="free-form tag, e.g. ITEM, HOME, SEARCH")
    keep_out: list[KeepOut] = Field(default_factory=list, max_length=64, description="as NavGoal's")


class NavState(StrEnum):
    ACTIVE = "ACTIVE"
    SUCCEEDED = "SUCCEEDED"
    ABORTED = "ABORTED"
    CANCELED = "CANCELED"


class NavReason(StrEnum):
    NONE = "NONE"
    NO_VALID_PATH = "NO_VALID_PATH"
    START_OCCUPIED = "START_OCCUPIED"
    GOAL_OCCUPIED = "GOAL_OCCUPIED"
    FAILED_TO_MAKE_PROGRESS = "FAILED_TO_MAKE_PROGRESS"
    TIMED_OUT = "TIMED_OUT"
    PREEMPTED = "PREEMPTED"
    CANCELED = "CANCELED"
    NO_POSE = "NO_POSE"
    ESTOP = "ESTOP"


class NavStatus(Message):
    stamp: Stamp
    goal_id: str
    state: NavState
    reason: NavReason = NavReason.NONE
    detail: str = Field("", max_length=256)


class NavResultRequest(Message):
    goal_id: str | None = Field(None, max_length=64, description="null: the newest goal")


class NavResultReply(Message):
    """The last status of a goal the navigator still remembers (the latest 32 goals)."""

    goal_id: str | None = Field(description="the goal asked about, or the newest goal's id")
    found: bool = Field(description="false: the goal is unknown or forgotten (or none was ever given)")
    status: NavStatus | None = None


class NavBehaviourRequest(Message):
    """A behaviour of the nav planner run as a goal of its own (Nav2's behavior_server actions),
    answered with NavGoalResponse; status on `{robot}/nav/status` and `{robot}/nav/result`. One runs
    at a time: refused while a navigation goal is active, it preempts an earlier behaviour goal."""

    goal_id: str = Field(min_length=1, max_length=64)
    stamp: Stamp | None = Field(None, description=_REQUEST_STAMP)


class NavSpin(NavBehaviourRequest):
    """Rotate in place by `angle` (Nav2's Spin: target_yaw, time_allowance); FAILS when the sweep is blocked."""

    angle: Finite = Field(1.57, ge=-12.56, le=12.56, description="counter-clockwise positive [rad], up to two turns")
    time_allowance: Finite = Field(10.0, gt=0.0, le=600.0, description="fail when not done within this [s]")


class NavBackUp(NavBehaviourRequest):
    """Drive straight back (Nav2's BackUp); FAILS when the stretch behind the body is blocked."""

    distance: Finite = Field(0.15, gt=0.0, le=5.0, description="[m]")
    speed: Finite = Field(0.025, gt=0.0, le=0.26, description="[m/s]")
    time_allowance: Finite = Field(10.0, gt=0.0, le=600.0, description="fail when not done within this [s]")


class NavDriveOnHeading(NavBackUp):
    """Drive straight ahead (Nav2's DriveOnHeading); FAILS when the stretch ahead of the body is blocked."""


class NavWait(NavBehaviourRequest):
    """Stand still (Nav2's Wait)."""

    duration: Finite = Field(1.0, ge=0.0, le=600.0, description="[s]")


class NavClearCostmap(NavBehaviourRequest):
    """Forget the costmap's obstacle layer (Nav2's ClearEntireCostmap); succeeds at the next tick."""


class NavPlan(Message):
    stamp: Stamp
    goal_id: str
    points: list[tuple[Coord, Coord]] = Field(max_length=10000, description="map-frame path [m]")


# --- services ----------------------------------------------------------------------------


class ItemAssessmentRequest(Message):
    items: list[Item] = Field(max_length=256)
    previous_value: int = Field(0, ge=0, le=1000, description="value of a failed previous goal; only better items qualify")
    value_threshold: int = Field(0, ge=0, le=1000, description="items must be worth more than this")


class ItemAssessmentReply(Message):
    found: bool
    item: Item | None = None
    distance: Finite = Field(0.0, ge=0.0, description="from the camera [m]")
    bearing: Finite = Field(0.0, ge=-4.0, le=4.0, description="relative to the robot's heading, left positive [rad]")
    value: int = Field(0, ge=0)


class RandomGoalRequest(Message):
    robot_id: RobotId | None = None
    x: Coord
    y: Coord
    yaw: Yaw = 0.0


class RandomGoalReply(Message):
    x: Coord
    y: Coord
    yaw: Yaw


class ServiceError(Message):
    """Replied instead of hanging when a queryable's handler fails or its request is invalid."""

    error: str = Field(max_length=64, description="short code, e.g. BAD_REQUEST, HANDLER_FAILED")
    detail: str = Field("", max_length=2048)


# --- mission -----------------------------------------------------------------------------


class FsmState(Message):
    stamp: Stamp
    robot_id: RobotId
    state: str = Field(max_length=64)
    previous: str | None = Field(None, max_length=64, description="set on a transition")
    reason: str = Field("", max_length=256)
    strategy: str = Field("seed", max_length=32)


class EStop(Message):
    """A request to engage or release the emergency stop (anyone -> simulator, nav planners)."""

    stamp: Stamp = Field(0.0, description="sim time the sender saw [s], 0 when unknown")
    engaged: bool
    source: str = Field("", max_length=64)
    command_id: str = Field("", max_length=64, description="echoed in the EStopState that applies it")


class EStopState(Message):
    """The e-stop state the simulator applies (simulator -> all), latched: published at start-up
    and on every EStop it receives, through a publisher that keeps the last sample, so a process
    that joins or restarts later learns whether the stop holds."""

    stamp: Stamp = Field(description="sim time the state was applied at [s]")
    engaged: bool
    source: str = Field("", max_length=64, description="who asked for it; 'start' for the initial state")
    command_id: str = Field("", max_length=64, description="the applied EStop's command_id")
    since: Stamp = Field(description="sim time the current state began [s]")


class Teleport(Message):
    """Carry a robot to a map pose at run time (tests and fault injection: a kidnapped robot)."""

    robot_id: RobotId
    x: Coord = Field(description="map-frame x [m]")
    y: Coord = Field(description="map-frame y [m]")
    yaw: Yaw
    reset_odometry: bool = Field(False, description="restart odometry at zero there (false: it goes on unbroken, "
                                 "as encoders that did not see the robot carried off)")  # fmt: skip


class TeleportResponse(Message):
    accepted: bool
    reason: str = Field("", max_length=256)
    stamp: Stamp = Field(description="sim time the robot was moved at [s]")


# --- ground truth (simulator -> recorder, tests, benchmarks; never robot logic) ---------------


class RobotTruth(Message):
    robot_id: RobotId
    x: Coord
    y: Coord
    yaw: Yaw
    holding: int | None = Field(None, description="id of the held item")
    in_collision: bool = Field(False, description="touching a wall, obstacle or robot this step")
    min_clearance: Finite = Field(0.0, description="body distance to the nearest wall, obstacle or robot [m]")


class ItemTruth(Message):
    item_id: int = Field(ge=0)
    colour: Colour
    value: int = Field(ge=0)
    x: Coord
    y: Coord
    cluster: int = Field(ge=0, description="index of the cluster it respawns in (swaps exchange it)")
    held_by: RobotId | None = None


class ClusterTruth(Message):
    index: int = Field(ge=0)
    colour: Colour = Field(description="the colour the cluster was seeded with")
    x: Coord = Field(description="centre [m]")
    y: Coord = Field(description="centre [m]")


class SimTruth(Message):
    stamp: Stamp
    robots: list[RobotTruth] = Field(max_length=16)
    items: list[ItemTruth] = Field(max_length=512)
    score: int = Field(ge=0)
    clusters: list[ClusterTruth] = Field(default_factory=list, max_length=64, description="respawn clusters")


class MissionInfo(Message):
    """Published once the simulator is up: what is being run."""

    stamp: Stamp
    robots: int = Field(ge=1, le=3)
    seed: int
    duration: Finite = Field(gt=0.0, description="mission length [sim s]")
    obstacles: bool
    camera: str
    input_acks: bool = Field(
        True,
        description="whether the clock waits for the input-driven participants' acks (the exact lock step); "
        "when false they may leave them out",
    )


# --- fleet: shared world model and claims (the `fleet` strategy) ------------------------------


class WorldItem(Message):
    """One fused item track of the shared world model."""

    item_id: int = Field(ge=0, description="track id, unique within one world model run")
    colour: Colour
    value: int = Field(ge=0, le=1000)
    x: Coord = Field(description="map-frame estimate [m]")
    y: Coord = Field(description="map-frame estimate [m]")
    sigma: Finite = Field(ge=0.0, le=10.0, description="1-sigma position uncertainty, larger principal axis [m]")
    observations: int = Field(ge=0, description="detections fused into the track")
    last_seen: Stamp = Field(description="sim time of the newest detection (of the prediction, when predicted) [s]")
    cluster_x: Coord = Field(description="centre of the cluster the item belongs to (respawns in) [m]")
    cluster_y: Coord = Field(description="[m]")
    predicted: bool = Field(False, description="a respawn predicted from a delivery, not yet seen")
    claimed_by: RobotId | None = Field(None, description="robot granted this item, if any")


class WorldItems(Message):
    """The fused map of free items from every robot's detections (world_model -> controllers)."""

    stamp: Stamp
    items: list[WorldItem] = Field(max_length=512)


class WorldCoverage(Message):
    """When each cell of a coarse arena grid was last seen by any camera (exploration)."""

    stamp: Stamp
    origin_x: Coord = Field(description="lower-left corner of cell (0, 0) [m]")
    origin_y: Coord = Field(description="[m]")
    resolution: Finite = Field(gt=0.0, le=5.0, description="cell size [m]")
    width: int = Field(gt=0, le=200, description="cells along x")
    height: int = Field(gt=0, le=200, description="cells along y")
    age: list[Annotated[int, Field(ge=0, le=65535)]] = Field(
        max_length=40000, description="row-major (row 0 at low y), whole sim seconds since last seen, capped"
    )


class FleetState(Message):
    """A fleet controller's intent and claims (controller -> world_model and peers)."""

    stamp: Stamp
    robot_id: RobotId
    want: list[Annotated[int, Field(ge=0)]] = Field(
        default_factory=list, max_length=4, description="track ids requested, in pursuit order"
    )
    claimed: list[Annotated[int, Field(ge=0)]] = Field(
        default_factory=list, max_length=4, description="track ids granted to this robot and being pursued"
    )
    task: str = Field("", max_length=32, description="what the robot is doing, e.g. PICKUP, UPGRADE, HOME, EXPLORE")
    goal_x: Coord | None = Field(None, description="current navigation goal [m]")
    goal_y: Coord | None = None
    holding: Colour | None = None


# --- parameters (bus_schema/params.py) ------------------------------------------------------

ParamName = Annotated[str, Field(min_length=1, max_length=128, pattern=r"^[a-z_][a-z0-9_]*\.[a-z_][a-z0-9_]*$",
                                 description="group.field, e.g. navigator.replan_period")]  # fmt: skip
# bool before int: JSON true stays a bool (strict), so a float parameter refuses it.
ParamValue = bool | int | Finite | Annotated[str, Field(max_length=256)]


class ParamInfo(Message):
    """One parameter of a process: its value, unit, inclusive range and whether it may change live."""

    name: ParamName
    value: ParamValue
    unit: str = Field(max_length=32, description="e.g. m, s, rad/s; - when none")
    minimum: Finite | None = None
    maximum: Finite | None = None
    live: bool = Field(description="may change while the process runs (param/set)")
    description: str = Field("", max_length=512)


class ParamGet(Message):
    name: ParamName | None = Field(None, description="the parameter; None: all of the process's")


class ParamSet(Message):
    name: ParamName
    value: ParamValue


class ParamReply(Message):
    """The parameters asked for (after a set: the new value), or why the request was refused."""

    process: str = Field(max_length=128)
    accepted: bool = True
    reason: str = Field("", max_length=1024, description="why a get or set was refused")
    params: list[ParamInfo] = Field(default_factory=list, max_length=1000)
