"""The item detector's measurement model and the camera's view, shared by the world model and
the fleet controller's approach.

A detection gives the item's bearing from its image column (pinhole, f = 320 / tan(FOV / 2))
and its range from its pixel diameter. The enclosing circle of an off-axis sphere is stretched
radially, so the sphere's angular radius `a` solves tan(b + a) - tan(b - a) = 2 r / f for the
measured radius r (the detector's `2 * int(r)` truncation and its ~0.6 px contour inset add
about 1.1 px back), and the distance from the camera is R / sin(a). Calibrated against the
simulator's detector: unbiased, range sd about 0.007 d^2 m. Both are measured from the camera,
0.076 m ahead of the robot's origin, which the map position accounts for.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from bus_schema import world
from bus_schema.angles import wrap_array
from bus_schema.messages import Item

F64 = npt.NDArray[np.float64]

ITEM_RADIUS = world.ITEM_DIAMETER / 2  # [m]
CAMERA_X = world.CAMERA_POSITION[0]  # camera ahead of the robot origin [m]
HALF_FOV = world.CAMERA_HFOV / 2  # [rad]
RADIUS_CORRECTION = 1.1  # [px] int() truncation (0.5 on average) plus the contour inset (0.6)
RELIABLE_RANGE = (0.3, 3.0)  # camera distances at which an unoccluded item is reliably detected [m]


@dataclass(frozen=True)
class Measurement:
    """An item position from one detection: map-frame x, y [m] with covariance [m^2]."""

    x: float
    y: float
    cov: F64  # 2 x 2
    range: float  # from the camera [m]
    bearing: float  # from the camera axis, left positive [rad]


def camera_pose(x: float, y: float, yaw: float) -> tuple[float, float, float]:
    """Map-frame camera position (x, y) [m] and heading [rad] of a robot at (x, y, yaw)."""
    return x + CAMERA_X * math.cos(yaw), y + CAMERA_X * math.sin(yaw), yaw


def bearing_of(x_px: int, f: float = world.FOCAL_LENGTH) -> float:
    """Bearing [rad] of an item `x_px` left of the image centre (int() truncated toward zero)."""
    centre = x_px + 0.5 * (1 if x_px > 0 else -1 if x_px < 0 else 0)
    return math.atan2(centre, f)


def range_of(diameter: int, x_px: int, f: float = world.FOCAL_LENGTH) -> float:
    """Horizontal distance [m] from the camera to the item centre of a detection."""
    r = max(diameter / 2 + RADIUS_CORRECTION, 1.0)
    b = abs(bearing_of(x_px, f))
    target = 2 * r / f
    lo, hi = 0.0, min(1.2, math.pi / 2 - b - 1e-6)
    for _ in range(32):  # the left side grows monotonically with a
        a = (lo + hi) / 2
        if math.tan(b + a) - math.tan(b - a) > target:
            hi = a
        else:
            lo = a
    a = max((lo + hi) / 2, 1e-6)
    return ITEM_RADIUS / math.sin(a)


def range_sigma(d: float) -> float:
    """1-sigma range error [m] at camera distance `d` [m] (pixel quantisation plus pose error)."""
    return 0.02 + 0.009 * d * d


BEARING_SIGMA = 0.015  # [rad]: detector plus the pose's heading error at the detection stamp
POSITION_SIGMA = 0.03  # [m]: the pose's position error


def measure(pose: tuple[float, float, float], item: Item, f: float = world.FOCAL_LENGTH) -> Measurement:
    """Map-frame position and covariance of a detected item seen from robot pose (x, y, yaw)."""
    cx, cy, yaw = camera_pose(*pose)
    b = bearing_of(item.x, f)
    d = range_of(item.diameter, item.x, f)
    heading = yaw + b
    c, s = math.cos(heading), math.sin(heading)
    rot = np.array([[c, -s], [s, c]])
    polar = np.diag([range_sigma(d) ** 2, (d * BEARING_SIGMA) ** 2])
    cov = rot @ polar @ rot.T + np.eye(2) * POSITION_SIGMA**2
    return Measurement(cx + d * c, cy + d * s, cov, d, b)


def in_view(
    cam: tuple[float, float, float],
    x: F64,
    y: F64,
    *,
    margin: float | F64 = 0.0,
    near: float | F64 = RELIABLE_RANGE[0],
    far: float | F64 = RELIABLE_RANGE[1],
) -> npt.NDArray[np.bool_]:
    """Which points lie in the camera's horizontal field of view, `margin` [rad] inside its
    edges, between `near` and `far` [m] from the camera (no occlusion test). Each bound is one
    number for all points or one per point."""
    dx, dy = x - cam[0], y - cam[1]
    d = np.hypot(dx, dy)
    rel = np.abs(wrap_array(np.arctan2(dy, dx) - cam[2]))
    return np.asarray((d >= near) & (d <= far) & (rel <= HALF_FOV - margin))


class Occlusion:
    """Line-of-sight tests against the static map (walls and obstacles, which are 0.5 m tall and
    hide items and the floor behind them)."""

    def __init__(self, with_obstacles: bool = True, step: float = 0.05) -> None:
        grid = world.occupancy_grid(with_obstacles)
        self.blocked = np.asarray(grid.data != world.FREE)
        self.origin = grid.origin
        self.resolution = grid.resolution
        self.step = step

    def visible(self, cam: tuple[float, float, float], x: F64, y: F64, stop_short: float = 0.05) -> npt.NDArray[np.bool_]:
        """For each point, whether the straight segment from the camera to it (ending
        `stop_short` [m] before it) crosses no occupied cell."""
        x = np.asarray(x, dtype=np.float64).ravel()
        y = np.asarray(y, dtype=np.float64).ravel()
        if len(x) == 0:
            return np.zeros(0, dtype=bool)
        dx, dy = x - cam[0], y - cam[1]
        d = np.hypot(dx, dy)
        n = max(2, math.ceil(float(d.max()) / self.step) + 1)
        t = np.linspace(0.0, 1.0, n)[None, :] * np.maximum(d - stop_short, 0.0)[:, None]
        ux, uy = dx / np.maximum(d, 1e-9), dy / np.maximum(d, 1e-9)
        px = cam[0] + ux[:, None] * t
        py = cam[1] + uy[:, None] * t
        cols = np.floor((px - self.origin[0]) / self.resolution).astype(np.intp)
        rows = np.floor((py - self.origin[1]) / self.resolution).astype(np.intp)
        h, w = self.blocked.shape
        off = (rows < 0) | (rows >= h) | (cols < 0) | (cols >= w)
        hit = off | self.blocked[np.clip(rows, 0, h - 1), np.clip(cols, 0, w - 1)]
        return np.asarray(~hit.any(axis=1))


def robot_blocks(cam: tuple[float, float], x: float, y: float, robots: list[tuple[float, float]], radius: float = 0.2) -> bool:
    """Whether any robot body (a disc of `radius` [m] about its centre) crosses the sight line
    from the camera to (x, y)."""
    ax, ay = cam
    vx, vy = x - ax, y - ay
    length2 = vx * vx + vy * vy
    for rx, ry in robots:
        t = 0.0 if length2 < 1e-12 else max(0.0, min(1.0, ((rx - ax) * vx + (ry - ay) * vy) / length2))
        if math.hypot(ax + t * vx - rx, ay + t * vy - ry) < radius and t > 0.02:
            return True
    return False
