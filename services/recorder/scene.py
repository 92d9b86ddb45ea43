"""Pure helpers of the recorder: scans into the map frame, robot bodies, trails and throttles.

Nothing here imports rerun; the recorder turns these arrays into archetypes.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from bus_schema import world
from bus_schema.messages import LaserScan

F32 = npt.NDArray[np.float32]


def scan_points(scan: LaserScan, x: float, y: float, yaw: float, z: float = world.LIDAR_POSITION[2]) -> F32:
    """The scan's returns as (N, 3) map-frame points [m] for a robot at (x, y, yaw); rays without a
    return or outside [range_min, range_max] are left out."""
    ranges = np.array([np.nan if r is None else r for r in scan.ranges], dtype=np.float64)
    valid = np.isfinite(ranges) & (ranges >= scan.range_min) & (ranges <= scan.range_max)
    angles = scan.angle_min + np.arange(ranges.size) * scan.angle_increment
    r, a = ranges[valid], angles[valid] + yaw
    c, s = math.cos(yaw), math.sin(yaw)
    lx, ly = world.LIDAR_POSITION[0], world.LIDAR_POSITION[1]
    ox, oy = x + c * lx - s * ly, y + s * lx + c * ly
    points = np.stack([ox + r * np.cos(a), oy + r * np.sin(a), np.full(r.shape, z)], axis=1)
    return points.astype(np.float32)


def body_centre(x: float, y: float, yaw: float) -> tuple[float, float, float]:
    """Centre [m] of the robot's body box (0.064 m behind the origin), half its height up."""
    return (
        x + world.BODY_OFFSET_X * math.cos(yaw),
        y + world.BODY_OFFSET_X * math.sin(yaw),
        world.BODY_HEIGHT / 2,
    )


BODY_HALF_SIZE = (world.BODY_SIZE[0] / 2, world.BODY_SIZE[1] / 2, world.BODY_HEIGHT / 2)


def yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """Quaternion (x, y, z, w) of a rotation by `yaw` [rad] about +z."""
    return (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


@dataclass
class Trail:
    """The last `maxlen` positions of a robot, sampled no closer than `min_step` [m]."""

    maxlen: int = 300
    min_step: float = 0.02
    points: deque[tuple[float, float]] = field(default_factory=deque)

    def add(self, x: float, y: float) -> bool:
        """Add a position; returns True when it was far enough from the last one to be kept."""
        if self.points and math.hypot(x - self.points[-1][0], y - self.points[-1][1]) < self.min_step:
            return False
        self.points.append((x, y))
        while len(self.points) > self.maxlen:
            self.points.popleft()
        return True

    def strip(self, z: float = 0.01) -> list[tuple[float, float, float]]:
        return [(px, py, z) for px, py in self.points]


class Throttle:
    """Lets one event per `period` [s] of sim time through for each key; a jump back in time
    (a restarted simulator) re-arms it."""

    def __init__(self, period: float) -> None:
        self.period = period
        self._last: dict[str, float] = {}

    def __call__(self, key: str, stamp: float) -> bool:
        last = self._last.get(key)
        if last is not None and last <= stamp < last + self.period:
            return False
        self._last[key] = stamp
        return True


def robot_of(key: str) -> str:
    """The robot id that a relative per-robot key (`robot1/scan`) starts with."""
    return key.split("/", 1)[0]
