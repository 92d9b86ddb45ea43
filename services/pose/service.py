"""The Robot Position node: RobotPose on `{robot}/pose` at the odometry rate.

map -> odom starts as the robot's start pose (the simulator's odom frame starts at 0, 0, 0
there) and is corrected on every scan by `services.nav.localiser` (likelihood-field scan-to-map
registration), so odometry drift does not accumulate. A restarted service starts again from
the start pose composed with the (continuous) odometry and re-converges on the next scans.

A robot whose scans the localiser refuses `lost.lost_scans` times in a row is lost (kidnapped, or
odometry gone wrong): its poses go out with localised=False, and `services.nav.relocalise`'s
particle filter runs over the whole map on each scan (odometry moving its particles) until it
converges and the localiser, reset there, accepts a scan again. `{robot}/pose/initial` (ROS's
/initialpose) sets the pose at run time, spreads the filter around a pose given with a wide
covariance, or starts global relocalisation.
"""

from __future__ import annotations

import asyncio
import logging
import math
import zlib
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel

from bus_schema import keys, world
from bus_schema.bus import Bus, Envelope
from bus_schema.clock import Clock, grid_after
from bus_schema.messages import InitialPose, InitialPoseResponse, LaserScan, Odometry, RobotPose
from bus_schema.params import ParamServer
from services.nav.geometry import Pose2, wrap
from services.nav.localiser import F64, Localiser, MatchResult
from services.nav.pose_history import PoseHistory
from services.nav.relocalise import Relocaliser
from services.pose import params as pose_params

log = logging.getLogger("auro.pose")

STATS_PERIOD = 30.0  # [sim s] between localisation summaries in the log


@dataclass(frozen=True)
class PoseSettings:
    robot: str
    robots: int
    initial_pose: Pose2  # map-frame start pose = map -> odom at sim start [m, m, rad]
    with_obstacles: bool = True
    localise: bool = True
    params: ParamServer = field(default_factory=lambda: ParamServer(pose_params.SECTION, pose_params.Section()))


class PoseService:
    def __init__(self, bus: Bus, settings: PoseSettings, clock: Clock | None = None) -> None:
        self.bus = bus
        self.clock = clock  # an input-driven pacing participant: acks each odometry it has turned into a pose
        self.settings = settings
        self.grid = grid = world.occupancy_grid(settings.with_obstacles)
        current = settings.params.current
        self.localiser = Localiser(grid, settings.initial_pose, pose_params.localiser_params(current))
        self.lost_params = pose_params.lost_params(current)
        # The localiser's likelihood field serves the particle filter too; one seeded stream per robot.
        self.relocaliser = Relocaliser(self.localiser.field, pose_params.relocaliser_params(current),
                                       seed=zlib.crc32(settings.robot.encode()))  # fmt: skip
        self.lost = False
        self.refused_in_row = 0  # scans the localiser refused since it last accepted one
        self.lost_since = 0.0  # [sim s] when the robot was last declared lost
        self.relocalisations = 0  # times the robot was lost and found again
        settings.params.watch(self._retune)
        self.odom = PoseHistory()
        self.pending: LaserScan | None = None
        self._key = keys.pose(settings.robot)
        self._key_10hz = keys.pose_10hz(settings.robot)
        self._next_10hz = 0.0  # [sim s] the next stamp whose pose also goes out on `pose_10hz`
        self._last_stats = 0.0
        self._rejected_logged = 0

    def _retune(self, section: BaseModel) -> None:
        """A live parameter changed (param/set): the localiser and the relocaliser read it at their next scan."""
        self.localiser.params = pose_params.localiser_params(section)
        self.lost_params = pose_params.lost_params(section)
        self.relocaliser.params = pose_params.relocaliser_params(section)

    def on_odom(self, env: Envelope[Odometry]) -> None:
        msg = env.msg
        odom_pose = (msg.x, msg.y, msg.yaw)
        self.odom.add(msg.stamp, odom_pose)
        if self.pending is not None and self.pending.stamp <= msg.stamp + 1e-9:
            scan, self.pending = self.pending, None
            self._register(scan)
        x, y, yaw = self.localiser.map_pose(odom_pose)
        if not (abs(x) <= 10 and abs(y) <= 10):
            log.warning("pose estimate (%.2f, %.2f) left the arena; not publishing", x, y)
            if self.clock is not None:
                self.clock.handled(msg.stamp)
            return
        localised = self.localiser.localised and not self.lost
        pose = RobotPose(stamp=msg.stamp, x=x, y=y, yaw=wrap(yaw), localised=localised)
        self.bus.publish(self._key, pose)
        if msg.stamp >= self._next_10hz - 1e-9:
            self.bus.publish(self._key_10hz, pose)
            self._next_10hz = grid_after(msg.stamp, keys.POSE_10HZ_PERIOD)
        if self.clock is not None:
            self.clock.handled(msg.stamp)
        if msg.stamp - self._last_stats >= STATS_PERIOD:
            self._last_stats = msg.stamp
            sx, sy, sth = self.localiser.sigma
            log.info(
                "sim %.0f s: pose (%.2f, %.2f, %.2f), std (%.3f m, %.3f m, %.3f rad), %d scans matched, %d refused, "
                "%d relocalisations%s",
                msg.stamp, x, y, yaw, sx, sy, sth, self.localiser.updates, self.localiser.rejected, self.relocalisations,
                ", LOST" if self.lost else "",
            )  # fmt: skip

    def on_scan(self, env: Envelope[LaserScan]) -> None:
        if not self.settings.localise:
            return
        scan = env.msg
        if scan.stamp <= self.odom.newest + 1e-9:
            self._register(scan)
        else:
            self.pending = scan  # its odometry has not arrived yet

    def _register(self, scan: LaserScan) -> None:
        odom_pose = self.odom.at(scan.stamp)
        if odom_pose is None:
            return
        n = len(scan.ranges)
        angles = scan.angle_min + scan.angle_increment * np.arange(n, dtype=np.float64)
        ranges = np.array([math.nan if r is None else r for r in scan.ranges], dtype=np.float64)
        if self.lost:
            self._relocalise(scan, odom_pose, ranges, angles)
            return
        result = self.localiser.update(odom_pose, ranges, angles, scan.range_min, scan.range_max)
        if result.accepted:
            self.refused_in_row = 0
            return
        self.refused_in_row += 1
        if self.localiser.rejected - self._rejected_logged >= 25:
            self._rejected_logged = self.localiser.rejected
            log.warning("scan at %.2f s not matched (%s); %d refused so far", scan.stamp, result.reason, self.localiser.rejected)
        if self.refused_in_row >= self.lost_params.lost_scans:
            self._declare_lost(scan.stamp, f"{self.refused_in_row} scans in a row refused (the last: {result.reason})")

    def _declare_lost(self, stamp: float, why: str) -> None:
        self.lost = True
        self.lost_since = stamp
        if self.lost_params.relocalise:
            self.relocaliser.start_global()
        log.warning("%s lost at sim %.2f s: %s; %s", self.settings.robot, stamp, why,
                    "relocalising globally" if self.lost_params.relocalise else "staying on odometry")  # fmt: skip

    def _relocalise(self, scan: LaserScan, odom_pose: Pose2, ranges: F64, angles: F64) -> None:
        """One scan of a lost robot: the particle filter's update; once it has converged, the
        localiser starts again from its estimate, and the robot is found when it accepts the scan."""
        stamp, rmin, rmax = scan.stamp, scan.range_min, scan.range_max
        if not self.relocaliser.active:
            if not self.lost_params.relocalise:
                # No relocalisation: the robot is found again only if the localiser matches a scan
                # where odometry says it is (e.g. after an initial pose).
                self._found_if(stamp, self.localiser.update(odom_pose, ranges, angles, rmin, rmax), "on odometry")
                return
            self.relocaliser.start_global()  # relocalisation switched on while lost
        estimate = self.relocaliser.update(odom_pose, self.localiser.scan_points(ranges, angles, rmin, rmax))
        if not estimate.converged:
            return
        floor = self.localiser.params.initial_sigma
        sigma = (max(estimate.sigma[0], floor[0]), max(estimate.sigma[1], floor[1]), max(estimate.sigma[2], floor[2]))
        before = self.localiser.map_from_odom
        self.localiser.reset(estimate.pose, odom_pose, sigma)
        result = self.localiser.update(odom_pose, ranges, angles, rmin, rmax)
        if not self._found_if(stamp, result, f"by the particle filter after {self.relocaliser.updates} scans"):
            self.localiser.map_from_odom = before  # the filter goes on; the published pose stays where it was

    def _found_if(self, stamp: float, result: MatchResult, how: str) -> bool:
        if not result.accepted:
            return False
        self.lost = False
        self.refused_in_row = 0
        self.relocalisations += 1
        self.relocaliser.stop()
        x, y, yaw = result.pose
        log.warning("%s found again at sim %.2f s (%.1f s after it was lost) %s: (%.2f, %.2f, %.2f)",
                    self.settings.robot, stamp, stamp - self.lost_since, how, x, y, yaw)  # fmt: skip
        return True

    def on_initial_pose(self, request: InitialPose) -> InitialPoseResponse:
        """`{robot}/pose/initial`: a pose (reset there), a pose with a wide covariance (the particle
        filter spread around it) or global relocalisation. Applied at the newest odometry; before any,
        at odom (0, 0, 0), where the simulator's odometry starts."""
        stamp = max(self.odom.newest, 0.0)
        odom_pose = self.odom.latest() or (0.0, 0.0, 0.0)

        def refuse(reason: str) -> InitialPoseResponse:
            log.warning("initial pose refused: %s (%s)", reason, request.model_dump_json())
            return InitialPoseResponse(accepted=False, reason=reason, stamp=stamp)

        if request.global_localisation:
            if not self.settings.localise:
                return refuse("scan matching is off (--no-localise): nothing to relocalise with")
            self._declare_lost(stamp, "global localisation requested")
            self.relocaliser.start_global()  # even with lost.relocalise off: it was asked for
            return InitialPoseResponse(accepted=True, reason="relocalising globally", stamp=stamp)
        assert request.x is not None and request.y is not None and request.yaw is not None  # InitialPose's validator
        pose = (request.x, request.y, wrap(request.yaw))
        if not self.grid.is_free(pose[0], pose[1]):
            return refuse(f"({pose[0]:.2f}, {pose[1]:.2f}) is not a free cell of the map")
        p = self.localiser.params
        if request.covariance is None:
            sigma = p.initial_sigma
        else:
            c = request.covariance
            # A zero variance would make the localiser's prior singular: the floor is its own.
            sigma = (max(math.sqrt(c[0]), p.floor_sigma), max(math.sqrt(c[4]), p.floor_sigma),
                     max(math.sqrt(c[8]), p.floor_sigma))  # fmt: skip
        if max(sigma[0], sigma[1]) > p.localised_sigma and self.settings.localise:
            self.lost, self.lost_since = True, stamp
            self.relocaliser.start_around(pose, sigma)
            log.warning("%s: initial pose (%.2f, %.2f, %.2f) with std (%.2f m, %.2f m, %.2f rad): relocalising around it",
                        self.settings.robot, *pose, *sigma)  # fmt: skip
            return InitialPoseResponse(accepted=True, reason="relocalising around the pose", stamp=stamp)
        self.localiser.reset(pose, odom_pose, sigma)
        self.lost = False
        self.refused_in_row = 0
        self.relocaliser.stop()
        log.warning("%s: initial pose set to (%.2f, %.2f, %.2f) at sim %.2f s", self.settings.robot, *pose, stamp)
        return InitialPoseResponse(accepted=True, reason="", stamp=stamp)


async def run(bus: Bus, settings: PoseSettings, stop: asyncio.Event) -> None:
    """Publish the pose of `settings.robot` until `stop` is set."""
    # The pose is event-driven, and on the navigation's critical path: as an input-driven paced
    # participant it acks each odometry once its pose is out, and the simulator publishes no
    # clock stamp past that, so a loop woken at t finds the pose of t (and a CPU-starved pose
    # service cannot fall seconds of sim time behind at --speed max).
    clock = Clock(bus, participant=f"pose-{settings.robot}", input_driven=True)
    service = PoseService(bus, settings, clock)
    bus.latest(keys.odom(settings.robot), Odometry).on_update.append(service.on_odom)
    bus.latest(keys.scan(settings.robot), LaserScan).on_update.append(service.on_scan)
    bus.serve(keys.pose_initial(settings.robot), InitialPose, service.on_initial_pose)
    x, y, yaw = settings.initial_pose
    log.info("pose service up: map -> odom starts at (%.2f, %.2f, %.2f); scan matching %s", x, y, yaw,
             "on" if settings.localise else "off")  # fmt: skip
    await stop.wait()
