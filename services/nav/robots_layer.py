"""A costmap layer of the other robots, from the bus: where each one is, and where it will drive.

Nav2 users have long asked for this (Nav2 issues #1318 and #1245). Each nav planner otherwise sees
another robot only as lidar hits: not at all when it is occluded or out of marking range, and not
where it is about to go. Here every robot's pose (`{robot}/pose_10hz`) and plan (`{robot}/nav/plan`)
are already on the bus, so the layer holds:

- each other robot's footprint, a disc of `footprint_radius`, as an obstacle: the cells where this
  robot's centre would put the two bodies within this robot's inscribed radius cost INSCRIBED
  (not traversable), with Nav2's exponential inflation beyond out to the inflation radius;
- the next `plan_horizon` metres of each other robot's active plan, from where it is now: the
  cells within two body radii of that stretch cost `plan_cost` where the stretch begins, falling
  linearly to zero at its far end (the near future matters most). It is a soft cost: a plan may
  cross another robot's path, but prefers not to run along it or across it right in front of it.

The layer never holds LETHAL cells and never touches the clearance, so the collision checks stay
those of the lidar: it steers the planner, and a robot parked inside another's zone can still
plan out of it (the planner's start escape). Pure: no bus.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from services.nav.costmap import INSCRIBED, MAX_NON_LETHAL, Costmap, inflation_cost

F64 = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]


@dataclass(frozen=True)
class RobotsLayerParams:
    enabled: bool = True
    footprint_radius: float = 0.22  # [m] another robot's body, as a disc (the planning radius)
    plan_horizon: float = 1.0  # [m] of another robot's plan, ahead of where it is
    plan_cost: int = 120  # cost at the near end of that stretch (0-252), falling to 0 at its far end
    plan_max_offset: float = 0.5  # a plan farther than this from its robot is stale: ignored [m]
    pose_max_age: float = 1.0  # a robot whose newest pose is older than this is left out [s]


@dataclass(frozen=True)
class OtherRobot:
    """Another robot as the bus shows it: its map pose and, while it has an active goal, its plan."""

    name: str
    x: float  # [m]
    y: float  # [m]
    plan: F64 | None = None  # (n, 2) map-frame path [m], start first


def plan_ahead(
    plan: F64 | None, at: tuple[float, float], *, horizon: float, max_offset: float, step: float
) -> tuple[F64, F64]:
    """The stretch of `plan` ahead of `at` = (x, y), `horizon` [m] long, resampled every `step` [m]:
    (points (n, 2), their distance along the stretch [m]). Empty when (x, y) is farther than
    `max_offset` from every plan point (a stale plan) or the plan has fewer than two points."""
    x, y = at
    empty = (np.zeros((0, 2)), np.zeros(0))
    if plan is None or len(plan) < 2 or horizon <= 0.0:
        return empty
    d = np.hypot(plan[:, 0] - x, plan[:, 1] - y)
    i = int(np.argmin(d))
    if d[i] > max_offset:
        return empty
    rest = np.concatenate([[(x, y)], plan[i + 1 :]]) if i + 1 < len(plan) else np.asarray([(x, y), plan[i]], dtype=np.float64)
    seg = np.hypot(*np.diff(rest, axis=0).T)
    along = np.concatenate([[0.0], np.cumsum(seg)])
    if along[-1] <= 0.0:
        return empty
    s = np.arange(0.0, min(horizon, float(along[-1])) + 1e-9, step)
    pts = np.column_stack([np.interp(s, along, rest[:, 0]), np.interp(s, along, rest[:, 1])])
    return pts, s


class RobotsLayer:
    """Rasterises the other robots onto a costmap's grid (`costs`), for `Costmap.set_robots`."""

    def __init__(self, costmap: Costmap, params: RobotsLayerParams | None = None) -> None:
        self.costmap = costmap
        self.params = params or RobotsLayerParams()

    def costs(self, others: Sequence[OtherRobot]) -> U8:
        cm = self.costmap
        p = self.params
        out = np.zeros((cm.height, cm.width), dtype=np.uint8)
        if not p.enabled:
            return out
        cp = cm.params
        r = p.footprint_radius
        reach = r + cp.inflation_radius  # farther than this from a robot's centre: no footprint cost
        band = r + cp.inscribed_radius  # the two bodies overlap when the centres are closer than this
        plan_cost = float(min(max(p.plan_cost, 0), MAX_NON_LETHAL))
        for other in others:
            self._stamp_footprint(out, np.asarray([(other.x, other.y)]), reach)
            pts, s = plan_ahead(other.plan, (other.x, other.y), horizon=p.plan_horizon, max_offset=p.plan_max_offset,
                                step=cm.resolution)  # fmt: skip
            if len(pts) and plan_cost > 0.0:
                self._stamp_band(out, pts, band, plan_cost * (1.0 - s / p.plan_horizon))
        return out

    def _window(self, xy: F64, reach: float) -> tuple[tuple[slice, slice], F64, F64] | None:
        """The cells within `reach` [m] of the bounding box of the points `xy` (n, 2), clipped to
        the grid: (its row and column slices, the x of its columns' centres, the y of its rows'
        centres) [m]; None when it lies off the grid."""
        cm = self.costmap
        n = math.ceil(reach / cm.resolution) + 1
        rows, cols = cm.cells_of(xy)
        r0, r1 = max(int(rows.min()) - n, 0), min(int(rows.max()) + n, cm.height - 1)
        c0, c1 = max(int(cols.min()) - n, 0), min(int(cols.max()) + n, cm.width - 1)
        if r0 > r1 or c0 > c1:
            return None
        cx = cm.origin[0] + (np.arange(c0, c1 + 1) + 0.5) * cm.resolution
        cy = cm.origin[1] + (np.arange(r0, r1 + 1) + 0.5) * cm.resolution
        return (slice(r0, r1 + 1), slice(c0, c1 + 1)), cx, cy

    def _stamp_footprint(self, out: U8, xy: F64, reach: float) -> None:
        """out = max(out, cost) over the cells within `reach` [m] of the points `xy` (n, 2), the
        cost being a footprint's inflation (Nav2's, from the disc's edge): every cell of the window
        around the points against every point."""
        window = self._window(xy, reach)
        if window is None:
            return
        w, cx, cy = window
        # Cell centres by row and by column, against every point: (rows, cols, points).
        d = np.hypot(cx[None, :, None] - xy[None, None, :, 0], cy[:, None, None] - xy[None, None, :, 1])
        best = np.where(d <= reach, inflation_cost(d - self.params.footprint_radius, self.costmap.params), 0.0).max(axis=2)
        view = out[w]
        np.maximum(view, np.minimum(best, float(INSCRIBED)).astype(np.uint8), out=view)

    def _stamp_band(self, out: U8, xy: F64, reach: float, weights: F64) -> None:
        """out = max(out, weight) over the cells within `reach` [m] of the points `xy` (n, 2), each
        point with its weight (the plan band): every cell of the window round the points against
        every point, the weights going in truncated, which keeps the maximum's order. Distances are
        compared squared, from the per-row and per-column offsets (no square root per pair); a pair
        within a relative 1e-9 of `reach` is decided by `hypot` as the plain rule does, so the cells
        and values are those of `hypot(dx, dy) < reach` exactly."""
        window = self._window(xy, reach)
        if window is None:
            return
        w, cx, cy = window
        dx = cx - xy[:, 0, None]  # (points, cols)
        dy = cy - xy[:, 1, None]  # (points, rows)
        d2 = dy[:, :, None] ** 2 + dx[:, None, :] ** 2  # (points, rows, cols)
        r2 = reach * reach
        near = d2 < r2 * (1.0 - 1e-9)
        edge = np.abs(d2 - r2) <= r2 * 1e-9
        if edge.any():  # rare: a cell centre within rounding of the reach
            p, i, j = np.nonzero(edge)
            near[p, i, j] = np.hypot(dx[p, j], dy[p, i]) < reach
        cap = np.minimum(weights, float(INSCRIBED)).astype(np.uint8)
        best = np.where(near, cap[:, None, None], np.uint8(0)).max(axis=0)
        view = out[w]
        np.maximum(view, best, out=view)
