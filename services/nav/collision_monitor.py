"""The last check on cmd_vel, after the smoother, as Nav2's collision_monitor: zones around the
body box fed by the newest lidar points in the robot frame, bypassing costmap and planner.

Two polygons (Nav2 `type: polygon`), each the body box (world.BODY_SIZE, centred at
world.BODY_OFFSET_X) grown by a distance ahead of its front face, the same behind its back face,
and a margin beside its sides:

- stop (Nav2 `action_type: stop`): with at least `stop_min_points` points in it, motion toward
  them is cut. Nav2 stops the robot entirely; here a point ahead of the body's centre forbids
  driving forward and one behind it forbids backing, and rotation stays allowed unless turning
  for `rotation_check_time` would bring the body closer than `stop_margin` to a point it is not
  already that close to. So a robot next to a
  wall can still turn away or back off (the navigator's recoveries do exactly that) instead of
  standing there for ever.
- slowdown (Nav2 `action_type: slowdown`, `slowdown_ratio`): with at least
  `slowdown_min_points` points in it on the side the robot is driving toward, the command (v and
  w) is scaled by `slowdown_ratio`. Points beside or behind a robot driving forward do not slow
  it, so passing an obstacle at the planner's distance costs no speed.

Nav2's `min_points` (default 4 in its tutorial, a count of points needed in a polygon to act) is
1 here by default: a single lidar return is a real surface in this arena (no dust, no people).
Points outside both zones leave the command alone. Units: metres, seconds, radians.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np
import numpy.typing as npt

from bus_schema import world

F64 = npt.NDArray[np.float64]
ROTATION_STEP = 0.01  # [rad] between two checked headings of a rotation (1.6 mm at the body's far corner)


@dataclass(frozen=True)
class MonitorParams:
    enabled: bool = True
    stop_distance: float = 0.05  # stop zone: beyond the body's front and back faces [m]
    stop_margin: float = 0.02  # ... and beside its sides [m]
    stop_min_points: int = 1  # points in the zone that trigger it (Nav2 min_points)
    slowdown_distance: float = 0.2  # slowdown zone beyond the front and back faces [m]
    slowdown_margin: float = 0.04  # ... and beside the sides [m]
    slowdown_min_points: int = 1
    slowdown_ratio: float = 0.5  # command scale in the slowdown zone (Nav2's default slowdown_ratio)
    rotation_check_time: float = 0.25  # a rotation is cut if this long of it brings a point within stop_margin [s]


class Action(Enum):
    NONE = "none"
    STOP = "stop"
    SLOWDOWN = "slowdown"


@dataclass(frozen=True)
class Verdict:
    linear: float  # [m/s]
    angular: float  # [rad/s]
    action: Action


def zone(distance: float, margin: float) -> tuple[float, float, float, float]:
    """The body box grown by `distance` ahead and behind and `margin` beside: (x0, x1, y0, y1), robot frame [m]."""
    hx, hy = world.BODY_SIZE[0] / 2, world.BODY_SIZE[1] / 2
    cx = world.BODY_OFFSET_X
    return cx - hx - distance, cx + hx + distance, -hy - margin, hy + margin


def _inside(points: F64, box: tuple[float, float, float, float]) -> npt.NDArray[np.bool_]:
    x0, x1, y0, y1 = box
    x, y = points[:, 0], points[:, 1]
    return (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)


def scan_points(angles: F64, ranges: F64, range_min: float, range_max: float) -> F64:
    """The lidar's valid returns as points in the robot frame [m] (shape (n, 2)); the mount is
    world.LIDAR_POSITION, facing +x."""
    ok = np.isfinite(ranges) & (ranges >= range_min) & (ranges <= range_max)
    r, a = ranges[ok], angles[ok]
    return np.stack([world.LIDAR_POSITION[0] + r * np.cos(a), world.LIDAR_POSITION[1] + r * np.sin(a)], -1)


class CollisionMonitor:
    """Applies the zones to each command; `points` are the newest lidar points in the robot frame."""

    def __init__(self, params: MonitorParams | None = None) -> None:
        self.params = params or MonitorParams()

    def apply(self, linear: float, angular: float, points: F64 | None) -> Verdict:
        p = self.params
        if not p.enabled or points is None or len(points) == 0 or (linear == 0.0 and angular == 0.0):
            return Verdict(linear, angular, Action.NONE)
        ahead = points[:, 0] > world.BODY_OFFSET_X
        stop = _inside(points, zone(p.stop_distance, p.stop_margin))
        action = Action.NONE
        if int(np.count_nonzero(stop)) >= p.stop_min_points:
            toward = ahead if linear > 0.0 else ~ahead
            if linear != 0.0 and bool(np.any(stop & toward)):
                linear, action = 0.0, Action.STOP
            if angular != 0.0 and self._rotation_hits(points[stop], angular):
                angular, action = 0.0, Action.STOP
        if action is Action.STOP or linear == 0.0:
            return Verdict(linear, angular, action)
        slow = _inside(points, zone(p.slowdown_distance, p.slowdown_margin)) & (ahead if linear > 0.0 else ~ahead)
        if int(np.count_nonzero(slow)) >= p.slowdown_min_points:
            return Verdict(linear * p.slowdown_ratio, angular * p.slowdown_ratio, Action.SLOWDOWN)
        return Verdict(linear, angular, Action.NONE)

    def _rotation_hits(self, points: F64, angular: float) -> bool:
        """Would turning at `angular` [rad/s] for rotation_check_time bring the body closer than
        stop_margin to one of `points`, closer than it is now? (Turning away is always allowed.)"""
        turn = angular * self.params.rotation_check_time
        body = zone(0.0, 0.0)
        now = _box_distance(points, body)
        # The body turning by +turn is the points turning by -turn in the body's frame; check steps
        # of at most ROTATION_STEP on the way, since a corner can pass a point within a few degrees.
        steps = max(1, math.ceil(abs(turn) / ROTATION_STEP))
        for k in range(1, steps + 1):
            c, s = math.cos(-turn * k / steps), math.sin(-turn * k / steps)
            turned = np.stack([c * points[:, 0] - s * points[:, 1], s * points[:, 0] + c * points[:, 1]], -1)
            d = _box_distance(turned, body)
            if bool(np.any((d < self.params.stop_margin) & (d < now - 1e-6))):
                return True
        return False


def _box_distance(points: F64, box: tuple[float, float, float, float]) -> F64:
    """Distance [m] of each point from the box (0 inside)."""
    x0, x1, y0, y1 = box
    dx = np.maximum(np.maximum(x0 - points[:, 0], points[:, 0] - x1), 0.0)
    dy = np.maximum(np.maximum(y0 - points[:, 1], points[:, 1] - y1), 0.0)
    return np.hypot(dx, dy)
