"""Camera geometry of the report's FIND_NEAREST_ITEM state: an item's map position from its
image column and the assessed distance.

f = w / (2 tan(FOV / 2)); the item's bearing is atan2(x, f) (x positive left of centre) plus the
robot's yaw, wrapped into [-pi, pi) (`bus_schema.angles`); the position is pose + r (cos, sin) (Cartesian conversion).
"""

from __future__ import annotations

import math

from bus_schema import world
from bus_schema.angles import wrap


def focal_length(image_width: int = world.CAMERA_WIDTH, hfov: float = world.CAMERA_HFOV) -> float:
    """Pinhole focal length [px] of a camera `image_width` [px] wide with horizontal FOV `hfov` [rad]."""
    return (image_width / 2) / math.tan(hfov / 2)


def item_map_position(
    x: float, y: float, yaw: float, item_x_px: float, distance: float, *, f: float | None = None
) -> tuple[float, float, float]:
    """Map position (x [m], y [m]) and map bearing [rad] of an item seen `item_x_px` left of the
    image centre at `distance` [m], from a robot at (x, y, yaw)."""
    f = focal_length() if f is None else f
    # cos and sin need no wrapped angle, and wrapping first would round it (bus_schema.angles).
    bearing = math.atan2(item_x_px, f) + yaw
    return x + distance * math.cos(bearing), y + distance * math.sin(bearing), wrap(bearing)


def home_goal(y: float, margin: float = world.PLANNING_RADIUS + 0.08) -> tuple[float, float]:
    """The report's home goal: x on the zone's central line, y the robot's own, clamped inside
    the zone and `margin` [m] off the side walls."""
    low = max(world.HOME_Y[0], world.INTERIOR_Y[0]) + margin
    high = min(world.HOME_Y[1], world.INTERIOR_Y[1]) - margin
    return world.HOME_CENTRE_X, min(max(y, low), high)
