"""Pure rules of the fleet strategy, unit-testable without a belief: where a missed item is swept
for and looked at again, where a predicted respawn is looked for next, and who may prospect."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from bus_schema.messages import FleetState
from services.controller.fleet_plan import predicted_viewpoint
from services.controller.fleet_types import FleetParams, Task

Point = tuple[float, float]


def robot_number(robot_id: str) -> int:
    """N of `robotN` (the fleet's rank order: the lower number goes first)."""
    return int(robot_id.removeprefix("robot"))


def sweep_points(x: float, y: float, yaw: float, step: float) -> list[Point]:
    """Where to sweep for an item missed at (x, y) [m] arriving with heading `yaw` [rad]: a step
    further on, then to either side (an estimate from two blobs merged in the image lies short of
    and between the items)."""
    return [(x + dx * step, y + dy * step) for dx, dy in (
        (math.cos(yaw), math.sin(yaw)), (-math.sin(yaw), math.cos(yaw)), (math.sin(yaw), -math.cos(yaw)))]  # fmt: skip


def look_again(x: float, y: float, yaw: float, left: int, p: FleetParams) -> tuple[float, float, float]:
    """The pose (x, y [m], yaw [rad]) to look at a missed item at (x, y) from, backed off from
    heading `yaw` (the camera cannot see what is under the robot), with `left` looks to go."""
    back = p.search_back_odd if left % 2 else p.search_back_even
    a = yaw + (0.0 if left % 2 else p.search_turn)
    bx, by = x - back * math.cos(a), y - back * math.sin(a)
    return bx, by, math.atan2(y - by, x - bx)


def further_look(cx: float, cy: float, x: float, y: float, *, left: int, p: FleetParams) -> tuple[float, float, float]:
    """The next viewpoint (x, y [m], yaw [rad]) on a predicted respawn's cluster at (cx, cy),
    further round it from the robot at (x, y), with `left` looks to go."""
    a = math.atan2(y - cy, x - cx) + (p.look_turn if left % 2 else -p.look_turn)
    vx, vy = predicted_viewpoint(cx, cy, cx + math.cos(a), cy + math.sin(a), p.view_distance)
    return vx, vy, math.atan2(cy - vy, cx - vx)


def first_prospector(me: str, peers: Sequence[FleetState]) -> bool:
    """One prospector at a time: none of the (fresh) peers prospects, and none with a lower
    number is free (robot1 at the start)."""
    if any(s.task == Task.PROSPECT for s in peers):
        return False
    mine = robot_number(me)
    return not any(s.holding is None and robot_number(s.robot_id) < mine for s in peers)


def stale_share(zone: np.ndarray, ages: np.ndarray, stale_age: float) -> float:
    """The share of the 0/1 `zone` of coverage cells not seen for `stale_age` [s]."""
    return float(np.sum(zone * (ages > stale_age)) / max(1.0, float(np.sum(zone))))
