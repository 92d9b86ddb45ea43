"""Random search goals as a pure module: a direction range from where the robot is, a random
distance, and a check against the occupancy map.

As the report's Random Goal service: conditional statements on the robot's position in the arena
choose a range of headings that points away from the nearest walls (a robot in the upper-right
corner, high x and high y, heads between west and south, into the arena), then a random heading
in that range and a random distance of 1 to 1.5 m give the goal by Cartesian conversion. Unlike
the original, the goal is checked: it must lie inside the arena and in free space at least a
robot radius (plus a margin) from any wall or obstacle; otherwise it is resampled a bounded
number of times, first in the preferred range, then in every direction, and finally the nearest
safe map cell to the first sample is returned so that a goal always exists.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from bus_schema import world
from bus_schema.angles import wrap

# A robot this close [m] to a wall counts as "at" it for the choice of directions.
WALL_BAND = 1.5


@dataclass(frozen=True)
class GoalParams:
    """min_distance / max_distance: goal range [m]; clearance: free radius around the goal [m];
    tries: samples per stage before falling back."""

    min_distance: float = 1.0
    max_distance: float = 1.5
    clearance: float = world.PLANNING_RADIUS + 0.08
    tries: int = 40

    def __post_init__(self) -> None:
        if not 0 < self.min_distance <= self.max_distance:
            raise ValueError(f"need 0 < min_distance <= max_distance, got {self.min_distance}, {self.max_distance}")
        if self.clearance < 0 or self.tries < 1:
            raise ValueError("clearance must be >= 0 and tries >= 1")


def direction_range(x: float, y: float) -> tuple[float, float]:
    """The (low, high) heading range [rad] to sample from at map position (x, y).

    The arena is split by bands of WALL_BAND along each wall; in a corner the robot heads into
    the quadrant that points diagonally inward, along one wall into the inward half-plane, and in
    the middle anywhere.
    """
    (x0, x1), (y0, y1) = world.INTERIOR_X, world.INTERIOR_Y
    near_low_x = x < x0 + WALL_BAND  # by the home wall (west)
    near_high_x = x > x1 - WALL_BAND  # by the far wall (east)
    near_low_y = y < y0 + WALL_BAND  # by the south wall
    near_high_y = y > y1 - WALL_BAND  # by the north wall
    pi = math.pi
    if near_high_x and near_high_y:  # upper-right corner: between west and south
        return (-pi, -pi / 2)
    if near_high_x and near_low_y:  # lower-right corner: between north and west
        return (pi / 2, pi)
    if near_low_x and near_high_y:  # upper-left corner: between south and east
        return (-pi / 2, 0.0)
    if near_low_x and near_low_y:  # lower-left corner: between east and north
        return (0.0, pi / 2)
    if near_high_x:  # far wall: the western half-plane
        return (pi / 2, 3 * pi / 2)
    if near_low_x:  # home wall: the eastern half-plane
        return (-pi / 2, pi / 2)
    if near_high_y:  # north wall: the southern half-plane
        return (-pi, 0.0)
    if near_low_y:  # south wall: the northern half-plane
        return (0.0, pi)
    return (-pi, pi)


@dataclass
class SafeMap:
    """Cells where a goal may lie: free on the occupancy map and `clearance` [m] from anything
    that is not free, and inside the arena interior by the same margin."""

    grid: world.OccupancyGrid
    clearance: float
    safe: npt.NDArray[np.bool_] = field(init=False)

    def __post_init__(self) -> None:
        free = self.grid.data == world.FREE
        # Distance from each free cell centre to the nearest non-free cell centre [m]; the nearer
        # cell's edge is half a cell closer than its centre.
        dist = ndimage.distance_transform_edt(free) * self.grid.resolution - self.grid.resolution / 2
        self.safe = free & (dist >= self.clearance)

    def is_safe(self, x: float, y: float) -> bool:
        (x0, x1), (y0, y1) = world.INTERIOR_X, world.INTERIOR_Y
        c = self.clearance
        if not (x0 + c < x < x1 - c and y0 + c < y < y1 - c):
            return False
        row, col = self.grid.cell_of(x, y)
        return self.grid.inside(row, col) and bool(self.safe[row, col])

    def nearest_safe(self, x: float, y: float) -> tuple[float, float] | None:
        """Centre of the safe cell nearest to (x, y), or None if no cell is safe."""
        rows, cols = np.nonzero(self.safe)
        if rows.size == 0:
            return None
        gx = self.grid.origin[0] + (cols + 0.5) * self.grid.resolution
        gy = self.grid.origin[1] + (rows + 0.5) * self.grid.resolution
        order = np.argsort((gx - x) ** 2 + (gy - y) ** 2)
        for i in order[:2000]:
            px, py = float(gx[i]), float(gy[i])
            if self.is_safe(px, py):
                return px, py
        return None


class RandomGoalGenerator:
    """Seeded generator of search goals on one map.

    Each requester (a robot id, or None) draws from its own stream, seeded by the generator's
    seed and its name: robots that ask at the same sim time get the same goals whichever query
    arrives first, so a seeded lock-step run repeats.
    """

    def __init__(self, grid: world.OccupancyGrid, params: GoalParams | None = None, seed: int | None = None) -> None:
        self.params = params or GoalParams()
        self.safe_map = SafeMap(grid, self.params.clearance)
        self.seed = seed if seed is not None else random.SystemRandom().randrange(2**63)
        self._streams: dict[str | None, random.Random] = {}
        self.fallbacks = 0

    def _stream(self, requester: str | None) -> random.Random:
        rng = self._streams.get(requester)
        if rng is None:
            rng = self._streams[requester] = random.Random(f"{self.seed}/{requester or ''}")
        return rng

    def _sample(self, rng: random.Random, x: float, y: float, low: float, high: float) -> tuple[float, float, float]:
        theta = rng.uniform(low, high)
        r = rng.uniform(self.params.min_distance, self.params.max_distance)
        return x + r * math.cos(theta), y + r * math.sin(theta), wrap(theta)

    def goal(self, x: float, y: float, requester: str | None = None) -> tuple[float, float, float]:
        """A goal (x [m], y [m], yaw [rad]) from the robot at map position (x, y), drawn from
        `requester`'s stream.

        The yaw is the direction of travel, so the camera looks on into the open space.
        """
        rng = self._stream(requester)
        low, high = direction_range(x, y)
        first: tuple[float, float, float] | None = None
        for stage_low, stage_high in ((low, high), (-math.pi, math.pi)):
            for _ in range(self.params.tries):
                gx, gy, yaw = self._sample(rng, x, y, stage_low, stage_high)
                if first is None:
                    first = (gx, gy, yaw)
                if self.safe_map.is_safe(gx, gy):
                    return gx, gy, yaw
        assert first is not None
        self.fallbacks += 1
        near = self.safe_map.nearest_safe(first[0], first[1]) or (-0.5, 0.0)
        yaw = wrap(math.atan2(near[1] - y, near[0] - x)) if (near[0], near[1]) != (x, y) else first[2]
        return near[0], near[1], yaw
