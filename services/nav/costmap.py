"""A Nav2-style 2-D costmap: static layer from the map, obstacle layer from the lidar with
ray-traced clearing, exponential inflation, soft keep-out discs (Nav2's keepout filter) and the
other robots' layer (`robots_layer`: their footprints and the next metres of their plans).

Costs follow Nav2's convention: 254 lethal, 253 inscribed (the robot's centre there would put
its planning circle into an obstacle), 252 * exp(-k * (d - r)) decaying out to the inflation
radius, 0 beyond. Distances come from scipy's Euclidean distance transform; `clearance` is the
distance [m] from a cell centre to the nearest lethal cell's boundary (centre distance minus half
a cell), so it is comparable with true geometric clearance within about a quarter cell.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from bus_schema.world import FREE, OccupancyGrid

LETHAL = 254
INSCRIBED = 253
MAX_NON_LETHAL = 252
KEEP_OUT = MAX_NON_LETHAL  # cost of a free cell inside a keep-out disc

F64 = npt.NDArray[np.float64]
B = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class CostmapParams:
    """Nav2 TurtleBot3 defaults where Nav2 has them."""

    robot_radius: float = 0.22  # [m]
    planning_margin: float = 0.0  # [m] added to the radius for the inscribed zone (grid clearance already errs low by ~1/2 cell)
    inflation_radius: float = 0.55  # [m]
    cost_scaling_factor: float = 3.0  # [1/m]
    obstacle_max_range: float = 2.5  # marking range [m]
    raytrace_max_range: float = 3.0  # clearing range [m]
    static_margin: float = 0.10  # scan hits this close to the static map are the map itself [m]
    self_radius: float = 0.20  # returns closer to the lidar are the robot's own body [m]

    @property
    def inscribed_radius(self) -> float:
        return self.robot_radius + self.planning_margin


def inflation_cost(d: F64, p: CostmapParams) -> F64:
    """Nav2's inflation cost of cells at distance `d` [m] from an obstacle (elementwise, float):
    INSCRIBED within the inscribed radius, 252 * exp(-k * (d - r)) out to the inflation radius,
    0 beyond."""
    decay = MAX_NON_LETHAL * np.exp(-p.cost_scaling_factor * np.maximum(d - p.inscribed_radius, 0.0))
    cost = np.where(d <= p.inflation_radius, decay, 0.0)
    return np.asarray(np.where(d < p.inscribed_radius, INSCRIBED, cost))


class Costmap:
    """Layered costmap over an occupancy grid (unknown cells count as lethal)."""

    def __init__(self, grid: OccupancyGrid, params: CostmapParams | None = None) -> None:
        self.grid = grid
        self.params = params or CostmapParams()
        self.resolution = grid.resolution
        self.origin = grid.origin
        self.height, self.width = int(grid.data.shape[0]), int(grid.data.shape[1])
        self.static_lethal: B = np.asarray(grid.data != FREE)
        self.obstacles: B = np.zeros_like(self.static_lethal)
        self._static_clearance = self._clearance_of(self.static_lethal)
        # Centre distances [cells] to the static map's lethal cells, and the largest of them: an
        # obstacle farther than that from a cell cannot be its nearest lethal cell.
        self._static_distance: F64 = np.asarray(ndimage.distance_transform_edt(~self.static_lethal), dtype=np.float64)
        self._reach = math.ceil(float(self._static_distance.max())) + 1
        self.version = 0  # bumped whenever the costs change
        self.lethal: B = self.static_lethal
        self.clearance: F64 = self._static_clearance
        self.cost: npt.NDArray[np.uint8] = np.zeros(self.static_lethal.shape, dtype=np.uint8)
        self.keep_out: tuple[tuple[float, float, float], ...] = ()
        self._keep_out_mask: B = np.zeros_like(self.static_lethal)
        self.robots: npt.NDArray[np.uint8] = np.zeros(self.static_lethal.shape, dtype=np.uint8)
        self._recompute()

    # --- coordinates -------------------------------------------------------------------------

    def cells_of(self, xy: F64) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
        """(rows, cols) of map points xy [m] (shape (n, 2)); may lie outside the grid."""
        cols = np.floor((xy[..., 0] - self.origin[0]) / self.resolution).astype(np.intp)
        rows = np.floor((xy[..., 1] - self.origin[1]) / self.resolution).astype(np.intp)
        return rows, cols

    def cell_of(self, x: float, y: float) -> tuple[int, int]:
        return (math.floor((y - self.origin[1]) / self.resolution), math.floor((x - self.origin[0]) / self.resolution))

    def centre_of(self, row: int, col: int) -> tuple[float, float]:
        return (self.origin[0] + (col + 0.5) * self.resolution, self.origin[1] + (row + 0.5) * self.resolution)

    def inside(self, row: int, col: int) -> bool:
        return 0 <= row < self.height and 0 <= col < self.width

    def in_bounds(self, x: float, y: float) -> bool:
        return self.inside(*self.cell_of(x, y))

    # --- queries -------------------------------------------------------------------------------

    def static_free_near(self, x: float, y: float, radius: float) -> bool:
        """Whether the centre of a cell free in the static map lies within `radius` [m] (at least
        half a cell) of (x, y): false for a point deep inside a wall or obstacle, or off the arena."""
        r = max(radius, 0.5 * self.resolution)
        row, col = self.cell_of(x, y)
        n = math.ceil(r / self.resolution) + 1
        r0, r1 = max(row - n, 0), min(row + n + 1, self.height)
        c0, c1 = max(col - n, 0), min(col + n + 1, self.width)
        if r0 >= r1 or c0 >= c1:
            return False
        rows, cols = np.nonzero(~self.static_lethal[r0:r1, c0:c1])
        cx = self.origin[0] + (cols + c0 + 0.5) * self.resolution
        cy = self.origin[1] + (rows + r0 + 0.5) * self.resolution
        return bool(np.any((cx - x) ** 2 + (cy - y) ** 2 <= r * r))

    def cost_at(self, x: float, y: float) -> int:
        """Cost of the cell holding (x, y); lethal outside the grid."""
        row, col = self.cell_of(x, y)
        return int(self.cost[row, col]) if self.inside(row, col) else LETHAL

    def clearance_at(self, xy: F64) -> F64:
        """Bilinearly interpolated clearance [m] at map points xy (shape (..., 2)); negative off-grid."""
        inv = 1.0 / self.resolution
        fx = (xy[..., 0] - self.origin[0]) * inv - 0.5
        fy = (xy[..., 1] - self.origin[1]) * inv - 0.5
        # Off-grid points clamp onto the border cells, which are lethal (unknown) on this map.
        fx = np.minimum(np.maximum(fx, 0.0), self.width - 1.000001)
        fy = np.minimum(np.maximum(fy, 0.0), self.height - 1.000001)
        c0 = fx.astype(np.intp)
        r0 = fy.astype(np.intp)
        tx, ty = fx - c0, fy - r0
        g = self.clearance
        top = g[r0, c0] + tx * (g[r0, c0 + 1] - g[r0, c0])
        bottom = g[r0 + 1, c0] + tx * (g[r0 + 1, c0 + 1] - g[r0 + 1, c0])
        return np.asarray(top + ty * (bottom - top))

    # --- layers ----------------------------------------------------------------------------------

    def update_scan(
        self, lidar_pose: tuple[float, float, float], angles: F64, ranges: F64, range_min: float, range_max: float
    ) -> None:
        """Mark returns and clear along every ray. `ranges` holds NaN where a ray saw nothing.

        lidar_pose: the lidar's map-frame pose (x [m], y [m], yaw [rad]) when the scan was taken.
        """
        p = self.params
        lx, ly, lyaw = lidar_pose
        valid = np.isfinite(ranges) & (ranges >= max(range_min, p.self_radius))
        # Clear up to each return (short of its cell) or to the clearing range for open rays.
        open_reach = min(range_max, p.raytrace_max_range)
        reach = np.where(valid, ranges - self.resolution, np.where(np.isfinite(ranges), 0.0, open_reach))
        reach = np.clip(reach, 0.0, p.raytrace_max_range)
        step = self.resolution * 0.5
        n_steps = int(p.raytrace_max_range / step) + 1
        t = np.arange(n_steps, dtype=np.float64) * step
        mask = t[None, :] <= reach[:, None]
        ca, sa = np.cos(angles + lyaw), np.sin(angles + lyaw)
        px = (lx + ca[:, None] * t[None, :])[mask]
        py = (ly + sa[:, None] * t[None, :])[mask]
        rows, cols = self.cells_of(np.stack([px, py], axis=-1))
        ok = (rows >= 0) & (rows < self.height) & (cols >= 0) & (cols < self.width)
        cleared = self.obstacles.copy()
        cleared[rows[ok], cols[ok]] = False
        # Mark returns within the marking range that are not the static map itself.
        hit = valid & (ranges <= p.obstacle_max_range)
        hx, hy = lx + ca[hit] * ranges[hit], ly + sa[hit] * ranges[hit]
        hr, hc = self.cells_of(np.stack([hx, hy], axis=-1))
        ok = (hr >= 0) & (hr < self.height) & (hc >= 0) & (hc < self.width)
        hr, hc = hr[ok], hc[ok]
        keep = self._static_clearance[hr, hc] > p.static_margin
        cleared[hr[keep], hc[keep]] = True
        if not np.array_equal(cleared, self.obstacles):
            changed = cleared != self.obstacles
            self.obstacles = cleared
            self._recompute(changed)

    def set_keep_out(self, discs: Sequence[tuple[float, float, float]]) -> None:
        """Soft keep-out discs (x, y, radius [m]): free cells inside cost KEEP_OUT, so plans go
        around them when they can; collision checks (clearance) are not affected."""
        discs = tuple((float(x), float(y), float(r)) for x, y, r in discs)
        if discs == self.keep_out:
            return
        self.keep_out = discs
        mask = np.zeros_like(self.static_lethal)
        for x, y, r in discs:
            r0, c0 = self.cell_of(x - r, y - r)
            r1, c1 = self.cell_of(x + r, y + r)
            r0, c0 = max(r0, 0), max(c0, 0)
            r1, c1 = min(r1, self.height - 1), min(c1, self.width - 1)
            if r0 > r1 or c0 > c1:
                continue
            rows, cols = np.mgrid[r0 : r1 + 1, c0 : c1 + 1]
            cx = self.origin[0] + (cols + 0.5) * self.resolution
            cy = self.origin[1] + (rows + 0.5) * self.resolution
            mask[rows, cols] |= np.hypot(cx - x, cy - y) <= r
        self._keep_out_mask = mask
        self._recompute()

    def set_robots(self, layer: npt.NDArray[np.uint8]) -> None:
        """The other robots' layer (`robots_layer.RobotsLayer.costs`: a cost per cell, never
        lethal): a cell costs at least its value there. Collision checks (clearance) are not
        affected. Only the cells whose layer value changed are recomputed."""
        changed = layer != self.robots
        if not changed.any():
            return
        self.robots = layer
        self._recost(changed, 0)
        self.version += 1

    def clear_obstacles(self) -> None:
        """Forget the obstacle layer (Nav2's clear-costmap recovery)."""
        if self.obstacles.any():
            self.obstacles = np.zeros_like(self.static_lethal)
            self._recompute()

    def _clearance_of(self, lethal: B) -> F64:
        if not lethal.any():
            return np.full(lethal.shape, 1e3, dtype=np.float64)
        d = ndimage.distance_transform_edt(~lethal) * self.resolution
        return np.asarray(np.where(lethal, -self.resolution / 2, d - self.resolution / 2), dtype=np.float64)

    def _obstacle_clearance(self) -> F64:
        """`_clearance_of(self.lethal)`, computed near the obstacles only. A cell's distance to
        the nearest lethal cell is the smaller of its distance to the static map's and to the
        obstacle layer's; the latter needs computing only within `_reach` cells of the obstacles
        (the distance transform is exact, so the minimum is bit for bit the transform of both)."""
        rows, cols = np.nonzero(self.obstacles)
        m = self._reach
        r0, r1 = max(int(rows.min()) - m, 0), min(int(rows.max()) + m + 1, self.height)
        c0, c1 = max(int(cols.min()) - m, 0), min(int(cols.max()) + m + 1, self.width)
        w = (slice(r0, r1), slice(c0, c1))
        d = self._static_distance.copy()
        d[w] = np.minimum(d[w], ndimage.distance_transform_edt(~self.obstacles[w]))
        d *= self.resolution
        return np.asarray(np.where(self.lethal, -self.resolution / 2, d - self.resolution / 2), dtype=np.float64)

    def _recompute(self, changed: B | None = None) -> None:
        """Lethal cells, clearance and costs from the layers. `changed`: the obstacle cells that
        flipped since the last call, when nothing else changed; the costs are then recomputed
        only within the inflation radius of them (beyond it a cell's cost was, and stays, the
        same function of a clearance that is unchanged or beyond the inflation radius both
        before and after), with the same values as a full recompute."""
        p = self.params
        self.lethal = self.static_lethal | self.obstacles
        self.clearance = self._static_clearance if not self.obstacles.any() else self._obstacle_clearance()
        if changed is None:
            self.cost = self._costs(self.clearance, self.lethal, self._keep_out_mask, self.robots)
        else:
            self._recost(changed, math.ceil(p.inflation_radius / self.resolution) + 2)
        self.version += 1

    def _recost(self, changed: B, margin: int) -> None:
        """Recompute the costs within `margin` cells of the bounding box of the `changed` cells."""
        rows, cols = np.nonzero(changed)
        r0, r1 = max(int(rows.min()) - margin, 0), min(int(rows.max()) + margin + 1, self.height)
        c0, c1 = max(int(cols.min()) - margin, 0), min(int(cols.max()) + margin + 1, self.width)
        cost = self.cost.copy()
        w = (slice(r0, r1), slice(c0, c1))
        cost[w] = self._costs(self.clearance[w], self.lethal[w], self._keep_out_mask[w], self.robots[w])
        self.cost = cost

    def _costs(self, d: F64, lethal: B, keep_out: B, robots: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
        """Nav2's costs of cells with clearance `d` [m] (elementwise), raised to the robots layer's."""
        cost = inflation_cost(d, self.params)
        cost = np.where(keep_out & (cost < KEEP_OUT), KEEP_OUT, cost)
        cost = np.maximum(cost, robots)
        cost = np.where(lethal, LETHAL, cost)
        return cost.astype(np.uint8)
