"""A conservative broad phase for the robots' contact queries. It finds the bodies that may lie
within a distance of a robot's body, so the exact (and costly) pybullet query runs only for them.

A robot's body box lies in the disc of its circumradius about the box centre. For the static
shapes, a grid over the map holds per cell a lower bound on the distance from any point of the
cell to each shape's footprint: the signed distance at the cell centre less half the cell
diagonal (a signed distance changes by at most the distance moved). For another robot, the
bound is the distance between the box centres less its circumradius. A body whose bound is
more than reach + circumradius + SLACK away cannot come within reach.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from bus_schema import world

BODY_RADIUS = math.hypot(world.BODY_SIZE[0] / 2, world.BODY_SIZE[1] / 2)  # body box circumradius [m]
SLACK = 0.01  # [m] far above the error of Bullet's distances (sub-millimetre), so skips are safe
CELL = 0.05  # grid cell size [m]
GRID_X = (-4.5, 3.5)  # grid extent [m]; outside it bounds are computed directly
GRID_Y = (-3.5, 3.5)


def body_centre(x: float, y: float, yaw: float) -> tuple[float, float]:
    """Map position [m] of the body box centre of a robot at pose (x, y, yaw)."""
    return (x + math.cos(yaw) * world.BODY_OFFSET_X, y + math.sin(yaw) * world.BODY_OFFSET_X)


class StaticBounds:
    """Lower bounds [m] on the distance from a point to each static shape, in
    `world.static_shapes` order, from a precomputed grid."""

    def __init__(self, with_obstacles: bool) -> None:
        self.shapes = world.static_shapes(with_obstacles)
        self._cols = round((GRID_X[1] - GRID_X[0]) / CELL)
        self._rows = round((GRID_Y[1] - GRID_Y[0]) / CELL)
        xs = GRID_X[0] + (np.arange(self._cols) + 0.5) * CELL
        ys = GRID_Y[0] + (np.arange(self._rows) + 0.5) * CELL
        gx, gy = np.meshgrid(xs, ys)
        bounds = np.stack([s.sdf(gx, gy) for s in self.shapes], axis=-1) - CELL * math.sqrt(0.5)
        self._bounds: npt.NDArray[np.float64] = bounds  # (rows, cols, shapes)
        self._nearest: npt.NDArray[np.float64] = bounds.min(axis=-1)

    def within(self, x: float, y: float, limit: float) -> list[tuple[float, int]]:
        """(bound [m], shape index) of the shapes whose bound from point (x, y) is <= limit."""
        col = math.floor((x - GRID_X[0]) / CELL)
        row = math.floor((y - GRID_Y[0]) / CELL)
        if 0 <= row < self._rows and 0 <= col < self._cols:
            if self._nearest.item(row, col) > limit:
                return []
            bounds: list[float] = self._bounds[row, col].tolist()
        else:
            px, py = np.array([x]), np.array([y])
            bounds = [float(s.sdf(px, py)[0]) for s in self.shapes]
        return [(b, k) for k, b in enumerate(bounds) if b <= limit]
