"""Synthetic lidar: rays marched through an occupancy grid (tests, benchmarks, the localiser's
own self-checks). Pure numpy."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from bus_schema.world import FREE, OccupancyGrid

F64 = npt.NDArray[np.float64]


def scan_angles(samples: int = 360) -> F64:
    """Ray angles [rad] of a 360-sample lidar starting at 0, counter-clockwise."""
    return np.arange(samples, dtype=np.float64) * (2.0 * math.pi / samples)


def raycast(
    grid: OccupancyGrid,
    lidar_pose: tuple[float, float, float],
    angles: F64,
    *,
    range_max: float = 3.5,
    step: float | None = None,
    blocked: npt.NDArray[np.bool_] | None = None,
) -> F64:
    """Range [m] to the first non-free cell along each ray from `lidar_pose` (map frame); NaN when
    nothing is hit within `range_max`. `blocked` overrides the grid's non-free mask."""
    mask = np.asarray(grid.data != FREE) if blocked is None else blocked
    step = step or grid.resolution / 4
    t = np.arange(0.0, range_max + 1e-9, step)
    x0, y0, yaw = lidar_pose
    ca, sa = np.cos(angles + yaw), np.sin(angles + yaw)
    px = x0 + ca[:, None] * t[None, :]
    py = y0 + sa[:, None] * t[None, :]
    cols = np.floor((px - grid.origin[0]) / grid.resolution).astype(np.intp)
    rows = np.floor((py - grid.origin[1]) / grid.resolution).astype(np.intp)
    h, w = mask.shape
    off = (rows < 0) | (rows >= h) | (cols < 0) | (cols >= w)
    hit = off | mask[np.clip(rows, 0, h - 1), np.clip(cols, 0, w - 1)]
    first = np.argmax(hit, axis=1)
    any_hit = hit[np.arange(len(angles)), first]
    return np.where(any_hit, t[first], np.nan)
