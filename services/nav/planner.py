"""Cost-aware global planner: Dijkstra over the costmap's 8-connected grid (scipy.sparse.csgraph,
so the search runs in C), then a constrained smoother.

Edge weight = length * (1 + cost_weight * cost / 252), so paths keep away from obstacles the way
NavFn's cost-biased potential does; inscribed and lethal cells are not in the graph. The search
runs from the goal, so one Dijkstra answers every start (the predecessor tree is kept while the
costmap does not change). A goal in an untraversable cell moves to the nearest traversable cell
within the goal's tolerance; a start inside the inscribed zone but outside any obstacle is
joined to the nearest traversable cell, so the robot can drive out of inflation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np
import numpy.typing as npt
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from services.nav.costmap import INSCRIBED, LETHAL, MAX_NON_LETHAL, Costmap

F64 = npt.NDArray[np.float64]


class PlanStatus(Enum):
    OK = "OK"
    START_OCCUPIED = "START_OCCUPIED"
    GOAL_OCCUPIED = "GOAL_OCCUPIED"
    NO_VALID_PATH = "NO_VALID_PATH"
    OUT_OF_MAP = "OUT_OF_MAP"


@dataclass(frozen=True)
class PlannerParams:
    cost_weight: float = 3.0  # how strongly cost lengthens an edge (NavFn's cost factor)
    start_escape_radius: float = 0.40  # how far to look for a traversable cell from an inscribed start [m]
    smooth_iterations: int = 30
    smooth_weight: float = 0.3  # Nav2 simple smoother's w_smooth
    data_weight: float = 0.2  # and w_data


@dataclass(frozen=True)
class Plan:
    status: PlanStatus
    points: F64  # (n, 2) map-frame path [m], start first; empty unless OK
    cost: float = math.inf  # weighted length of the path [m]
    goal: tuple[float, float] | None = None  # the goal actually planned to (moved when it was occupied)
    detail: str = ""

    @property
    def ok(self) -> bool:
        return self.status is PlanStatus.OK

    @property
    def length(self) -> float:
        if len(self.points) < 2:
            return 0.0
        return float(np.sum(np.hypot(*np.diff(self.points, axis=0).T)))


_EMPTY = np.zeros((0, 2), dtype=np.float64)
_OFFSETS = ((0, 1, 1.0), (1, 0, 1.0), (1, 1, math.sqrt(2.0)), (1, -1, math.sqrt(2.0)))


class Planner:
    """Plans on one Costmap; rebuilds its graph only when the costmap's version changes."""

    def __init__(self, costmap: Costmap, params: PlannerParams | None = None) -> None:
        self.costmap = costmap
        self.params = params or PlannerParams()
        self._graph_version = -1
        self._graph: object = None
        self._tree_key: tuple[int, int] | None = None
        self._dist: F64 = np.zeros(0)
        self._pred: npt.NDArray[np.int32] = np.zeros(0, dtype=np.int32)

    # --- graph ---------------------------------------------------------------------------

    def _weights(self) -> F64:
        cost = self.costmap.cost.astype(np.float64)
        return 1.0 + self.params.cost_weight * np.minimum(cost, MAX_NON_LETHAL) / MAX_NON_LETHAL

    def _build(self) -> None:
        cm = self.costmap
        h, w = cm.height, cm.width
        free = cm.cost < INSCRIBED
        weight = self._weights()
        idx = np.arange(h * w).reshape(h, w)
        rows: list[npt.NDArray[np.intp]] = []
        cols: list[npt.NDArray[np.intp]] = []
        vals: list[F64] = []
        for dr, dc, length in _OFFSETS:
            r0, r1 = 0, h - dr
            c0, c1 = max(0, -dc), w - max(0, dc)
            a = (slice(r0, r1), slice(c0, c1))
            b = (slice(r0 + dr, r1 + dr), slice(c0 + dc, c1 + dc))
            ok = free[a] & free[b]
            if dr and dc:  # no corner cutting past an untraversable cell
                ok &= free[r0 + dr : r1 + dr, c0:c1] & free[r0:r1, c0 + dc : c1 + dc]
            rows.append(idx[a][ok])
            cols.append(idx[b][ok])
            vals.append(length * cm.resolution * 0.5 * (weight[a][ok] + weight[b][ok]))
        n = h * w
        self._graph = coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()
        self._graph_version = cm.version
        self._tree_key = None

    def _tree(self, goal_cell: tuple[int, int]) -> None:
        if self._graph_version != self.costmap.version:
            self._build()
        key = (goal_cell[0] * self.costmap.width + goal_cell[1], self.costmap.version)
        if self._tree_key == key:
            return
        dist, pred = dijkstra(self._graph, directed=False, indices=key[0], return_predecessors=True)
        self._dist, self._pred = np.asarray(dist), np.asarray(pred)
        self._tree_key = key

    # --- cells ---------------------------------------------------------------------------

    def _nearest_traversable(self, x: float, y: float, radius: float) -> tuple[int, int] | None:
        cm = self.costmap
        r0, c0 = cm.cell_of(x, y)
        k = math.ceil(radius / cm.resolution) + 1
        rs = np.arange(max(0, r0 - k), min(cm.height, r0 + k + 1))
        cs = np.arange(max(0, c0 - k), min(cm.width, c0 + k + 1))
        if len(rs) == 0 or len(cs) == 0:
            return None
        rr, cc = np.meshgrid(rs, cs, indexing="ij")
        cx = cm.origin[0] + (cc + 0.5) * cm.resolution
        cy = cm.origin[1] + (rr + 0.5) * cm.resolution
        d = np.hypot(cx - x, cy - y)
        ok = (cm.cost[rr, cc] < INSCRIBED) & (d <= radius)
        if not ok.any():
            return None
        # Nearest first; among equals the lower cost (further from obstacles).
        score = np.where(ok, d + 1e-4 * cm.cost[rr, cc], np.inf)
        i = np.unravel_index(int(np.argmin(score)), score.shape)
        return int(rr[i]), int(cc[i])

    def resolve_goal(self, x: float, y: float, tolerance: float) -> tuple[PlanStatus, tuple[int, int] | None]:
        """The cell to plan to for goal (x, y), or why there is none."""
        cm = self.costmap
        row, col = cm.cell_of(x, y)
        if not cm.inside(row, col):
            return PlanStatus.OUT_OF_MAP, None
        if cm.cost[row, col] < INSCRIBED:
            return PlanStatus.OK, (row, col)
        cell = self._nearest_traversable(x, y, tolerance)
        return (PlanStatus.OK, cell) if cell is not None else (PlanStatus.GOAL_OCCUPIED, None)

    # --- plan ----------------------------------------------------------------------------

    def plan(self, start: tuple[float, float], goal: tuple[float, float], tolerance: float) -> Plan:
        """A path from start to goal (map frame [m]); an untraversable goal moves to the nearest
        traversable cell within `tolerance` [m] (the caller may pass more and check the rest)."""
        cm = self.costmap
        sr, sc = cm.cell_of(*start)
        if not cm.inside(sr, sc):
            return Plan(PlanStatus.OUT_OF_MAP, _EMPTY, detail=f"start ({start[0]:.2f}, {start[1]:.2f}) is off the map")
        status, goal_cell = self.resolve_goal(goal[0], goal[1], tolerance)
        if goal_cell is None:
            off = status is PlanStatus.OUT_OF_MAP
            detail = "goal is off the map" if off else "no traversable cell within tolerance of the goal"
            return Plan(status, _EMPTY, detail=detail)
        prefix: list[tuple[float, float]] = [start]
        if cm.cost[sr, sc] >= INSCRIBED:
            if cm.cost[sr, sc] == LETHAL:
                return Plan(PlanStatus.START_OCCUPIED, _EMPTY, detail="start is inside an obstacle")
            escape = self._nearest_traversable(start[0], start[1], self.params.start_escape_radius)
            if escape is None:
                return Plan(PlanStatus.START_OCCUPIED, _EMPTY, detail="no traversable cell near the start")
            sr, sc = escape
        self._tree(goal_cell)
        s_idx = sr * cm.width + sc
        if not math.isfinite(float(self._dist[s_idx])):
            return Plan(PlanStatus.NO_VALID_PATH, _EMPTY, detail="goal is not connected to the start")
        cells = [s_idx]
        g_idx = goal_cell[0] * cm.width + goal_cell[1]
        node = s_idx
        while node != g_idx:
            node = int(self._pred[node])
            cells.append(node)
        rows, cols = np.divmod(np.asarray(cells), cm.width)
        pts = np.stack([cm.origin[0] + (cols + 0.5) * cm.resolution, cm.origin[1] + (rows + 0.5) * cm.resolution], axis=-1)
        goal_xy = (float(pts[-1, 0]), float(pts[-1, 1]))
        if goal_cell == cm.cell_of(*goal):  # planning to the goal itself: end exactly on it
            pts[-1] = goal
            goal_xy = goal
        pts = np.concatenate([np.asarray(prefix, dtype=np.float64), pts[1:] if len(pts) > 1 else pts], axis=0)
        pts = self.smooth(pts)
        return Plan(PlanStatus.OK, pts, cost=self.path_cost(pts), goal=goal_xy)

    def smooth(self, pts: F64) -> F64:
        """Nav2 simple smoother: pull points towards their neighbours, keep the ends; the data term
        keeps them within about a cell of the search's path, and a point that ends up with less
        clearance than the inscribed radius (or than it had) is put back."""
        if len(pts) < 3:
            return pts
        p = self.params
        cm = self.costmap
        orig = pts.copy()
        out = pts.copy()
        for _ in range(p.smooth_iterations):
            mid = out[1:-1]
            out[1:-1] = mid + p.data_weight * (orig[1:-1] - mid) + p.smooth_weight * (out[:-2] + out[2:] - 2 * mid)
        floor = np.minimum(cm.params.inscribed_radius, cm.clearance_at(orig))
        bad = cm.clearance_at(out) < floor
        out[bad] = orig[bad]
        return out

    def path_cost(self, pts: F64) -> float:
        """Weighted length [m] of a polyline on the current costmap (inf if it crosses lethal cells)."""
        if len(pts) < 2:
            return 0.0
        cm = self.costmap
        mids = 0.5 * (pts[1:] + pts[:-1])
        seg = np.hypot(*np.diff(pts, axis=0).T)
        rows, cols = cm.cells_of(mids)
        rows = np.clip(rows, 0, cm.height - 1)
        cols = np.clip(cols, 0, cm.width - 1)
        cost = cm.cost[rows, cols]
        if np.any(cost == LETHAL):
            return math.inf
        weight = 1.0 + self.params.cost_weight * np.minimum(cost, MAX_NON_LETHAL) / MAX_NON_LETHAL
        return float(np.sum(seg * weight))

    def blocked(self, pts: F64) -> bool:
        """True when a polyline crosses a lethal cell, or an inscribed one away from its start."""
        if len(pts) == 0:
            return False
        cm = self.costmap
        rows, cols = cm.cells_of(pts)
        ok = (rows >= 0) & (rows < cm.height) & (cols >= 0) & (cols < cm.width)
        if not ok.all():
            return True
        cost = cm.cost[rows, cols]
        if np.any(cost == LETHAL):
            return True
        # The first stretch may lie in the inscribed zone (escaping from inflation).
        inscribed = np.nonzero(cost >= INSCRIBED)[0]
        if len(inscribed) == 0:
            return False
        free_seen = np.nonzero(cost < INSCRIBED)[0]
        return bool(len(free_seen) and inscribed[-1] > free_seen[0])
