"""The Robot Position node: RobotPose on `{robot}/pose` at the odometry rate.

map -> odom starts as the robot's start pose (the simulator's odom frame starts at 0, 0, 0
there) and is corrected on every scan by `services.nav.localiser` (likelihood-field scan-to-map
registration), so odometry drift does not accumulate. A restarted service starts again from
the start pose composed with the (continuous) odometry and re-converges on the next scans.
"""

from __future__ import annotations

import asyncio
import logging
import math
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel

from bus_schema import keys, world
from bus_schema.bus import Bus, Envelope
from bus_schema.clock import Clock, grid_after
from bus_schema.messages import LaserScan, Odometry, RobotPose
from bus_schema.params import ParamServer
from services.nav.geometry import Pose2, wrap
from services.nav.localiser import Localiser
from services.nav.pose_history import PoseHistory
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
        grid = world.occupancy_grid(settings.with_obstacles)
        self.localiser = Localiser(grid, settings.initial_pose, pose_params.localiser_params(settings.params.current))
        settings.params.watch(self._retune)
        self.odom = PoseHistory()
        self.pending: LaserScan | None = None
        self._key = keys.pose(settings.robot)
        self._key_10hz = keys.pose_10hz(settings.robot)
        self._next_10hz = 0.0  # [sim s] the next stamp whose pose also goes out on `pose_10hz`
        self._last_stats = 0.0
        self._rejected_logged = 0

    def _retune(self, section: BaseModel) -> None:
        """A live parameter changed (param/set): the localiser reads it at its next scan."""
        self.localiser.params = pose_params.localiser_params(section)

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
        pose = RobotPose(stamp=msg.stamp, x=x, y=y, yaw=wrap(yaw), localised=self.localiser.localised)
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
                "sim %.0f s: pose (%.2f, %.2f, %.2f), std (%.3f m, %.3f m, %.3f rad), %d scans matched, %d refused",
                msg.stamp, x, y, yaw, sx, sy, sth, self.localiser.updates, self.localiser.rejected,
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
        result = self.localiser.update(odom_pose, ranges, angles, scan.range_min, scan.range_max)
        if not result.accepted and self.localiser.rejected - self._rejected_logged >= 25:
            self._rejected_logged = self.localiser.rejected
            log.warning("scan at %.2f s not matched (%s); %d refused so far", scan.stamp, result.reason, self.localiser.rejected)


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
    x, y, yaw = settings.initial_pose
    log.info("pose service up: map -> odom starts at (%.2f, %.2f, %.2f); scan matching %s", x, y, yaw,
             "on" if settings.localise else "off")  # fmt: skip
    await stop.wait()
