"""Task choice of the `fleet` strategy as pure functions: travel-time estimates, the value of
every pickup / upgrade / swap / home option per expected round-trip time, home lanes, and the
exploration viewpoint with the most stale, item-bearing floor in view per travel time.

Not holding, every option is a whole cycle ending at home, so options compare by reward per
cycle time (the ratio a renewal process maximises). Holding, options are the rest of a cycle and
compare by reward minus the fleet's going rate times their duration (the opportunity cost).

An upgrade carries a cheap item to a dearer one of another colour and swaps them on the spot
(the arena's swap rule). The swap also exchanges cluster membership, so the dear item later
respawns in the cheap item's cluster: when that cluster is nearer home, every later trip to it
is shorter. That future saving is the upgrade's bonus, worth most while few dear items sit near
home and nothing once too little time is left to come back for it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
import numpy.typing as npt

from bus_schema import world
from bus_schema.angles import wrap, wrap_array
from bus_schema.messages import Colour
from services.mapping import camera
from services.mapping.camera import Occlusion

F64 = npt.NDArray[np.float64]

HOME_GOAL_X = -3.25  # origin strictly inside the zone (x < -3.0) with margin, body clear of the wall [m]
HOME_Y_LIMIT = 2.55  # home lanes stay this far from the side walls' centre line [m]
LANE_SEPARATION = 0.8  # between two robots' home drop points [m]


@dataclass(frozen=True)
class PlanParams:
    """speed: average driving speed [m/s]; detour: path length over straight distance; start_cost:
    acceleration, turning and goal settling per leg [s]; pickup_cost: final approach per item
    [s]; search_cost: extra time to find a predicted respawn [s]; sigma_cost: extra time per metre
    of position uncertainty [s/m]; upgrade_weight: share of the future saving counted as bonus;
    saturation: dear items already near home beyond which an upgrade's bonus shrinks; min_rate:
    below this rate [points/s] exploring beats every known option."""

    speed: float = 0.22
    detour: float = 1.12
    start_cost: float = 2.0
    pickup_cost: float = 2.0
    search_cost: float = 5.0
    sigma_cost: float = 12.0
    upgrade_weight: float = 1.0
    saturation: int = 2
    min_rate: float = 0.03


@dataclass(frozen=True)
class ItemView:
    """What the planner knows of one item."""

    item_id: int
    colour: Colour
    value: int
    x: float
    y: float
    sigma: float = 0.05
    cluster: tuple[float, float] = (0.0, 0.0)
    predicted: bool = False


class OptionKind(StrEnum):
    """What an `Option` does (str-valued, so logs read as before): PICKUP ids[0]; UPGRADE: pick
    ids[0], swap it for ids[1]; SWAP (holding): swap for ids[0]; HOME; PROSPECT (the fleet's own):
    a cheap pickup to carry while looking for the dearest colour."""

    PICKUP = "PICKUP"
    UPGRADE = "UPGRADE"
    SWAP = "SWAP"
    HOME = "HOME"
    PROSPECT = "PROSPECT"


@dataclass(frozen=True)
class Option:
    """kind: what it does; reward [points] (with any upgrade bonus); duration [s]; score: rate or
    profit."""

    kind: OptionKind
    ids: tuple[int, ...]
    reward: float
    duration: float
    score: float


def travel(ax: float, ay: float, bx: float, by: float, p: PlanParams) -> float:
    """Expected driving time [s] between two points."""
    return p.start_cost + p.detour * math.hypot(bx - ax, by - ay) / p.speed


def to_home(x: float, y: float, p: PlanParams) -> float:
    """Expected time [s] from (x, y) into the home zone (straight to the zone's lane line)."""
    return p.start_cost + p.detour * max(0.0, x - HOME_GOAL_X) / p.speed


def round_trip(cluster: tuple[float, float], p: PlanParams) -> float:
    """Home -> cluster -> home [s] with one pickup."""
    return 2 * to_home(*cluster, p) + p.pickup_cost


def _extra(item: ItemView, p: PlanParams) -> float:
    return p.pickup_cost + (p.search_cost if item.predicted else p.sigma_cost * max(0.0, item.sigma - 0.05))


def upgrade_bonus(
    cheap_cluster: tuple[float, float],
    dear: ItemView,
    cheap_value: int,
    items: Sequence[ItemView],
    *,
    remaining: float,
    duration: float,
    p: PlanParams,
    trips: Sequence[float] | None = None,
) -> float:
    """Future saving [points] of moving `dear`'s membership to `cheap_cluster` by a swap.
    `trips`: `round_trip` of each of `items`, in order, when the caller has them already."""
    near, far = round_trip(cheap_cluster, p), round_trip(dear.cluster, p)
    if near >= far or remaining < duration + near:
        return 0.0
    if trips is None:
        trips = [round_trip(i.cluster, p) for i in items]
    already = sum(1 for i, trip in zip(items, trips, strict=True) if i.value >= dear.value and trip <= near * 1.05)
    weight = p.upgrade_weight * (0.25 if already >= p.saturation else 1.0)
    return weight * (dear.value - cheap_value) * (1.0 - near / far)


def options_free(
    pose: tuple[float, float], items: Sequence[ItemView], remaining: float, p: PlanParams, *, upgrades: bool = True
) -> list[Option]:
    """Every cycle from `pose` when holding nothing, best rate first."""
    x, y = pose
    out: list[Option] = []
    legs = {i.item_id: travel(x, y, i.x, i.y, p) + _extra(i, p) for i in items}
    for i in items:
        t = legs[i.item_id] + to_home(i.x, i.y, p)
        if t < remaining:
            out.append(Option(OptionKind.PICKUP, (i.item_id,), float(i.value), t, i.value / t))
    if upgrades:
        trips = [round_trip(i.cluster, p) for i in items]
        for j in items:
            if j.predicted:
                continue
            for k in items:
                if k.value <= j.value or k.colour == j.colour:
                    continue
                t = legs[j.item_id] + travel(j.x, j.y, k.x, k.y, p) + _extra(k, p) + to_home(k.x, k.y, p)
                if t >= remaining:
                    continue
                bonus = upgrade_bonus(j.cluster, k, j.value, items, remaining=remaining, duration=t, p=p, trips=trips)
                reward = k.value + bonus
                out.append(Option(OptionKind.UPGRADE, (j.item_id, k.item_id), reward, t, reward / t))
    out.sort(key=lambda o: -o.score)
    return out


def options_holding(
    pose: tuple[float, float],
    held_value: int,
    held_colour: Colour,
    held_cluster: tuple[float, float] | None,
    items: Sequence[ItemView],
    *,
    remaining: float,
    rate: float,
    p: PlanParams,
) -> list[Option]:
    """Going home or swapping first, by reward minus `rate` [points/s] times duration, best first."""
    x, y = pose
    t_home = to_home(x, y, p)
    out = [Option(OptionKind.HOME, (), float(held_value), t_home, held_value - rate * t_home)]
    trips = [round_trip(i.cluster, p) for i in items] if held_cluster else None
    for k in items:
        if k.value <= held_value or k.colour == held_colour:
            continue
        t = travel(x, y, k.x, k.y, p) + _extra(k, p) + to_home(k.x, k.y, p)
        if t >= remaining:
            continue
        bonus = (
            upgrade_bonus(held_cluster, k, held_value, items, remaining=remaining, duration=t, p=p, trips=trips)
            if held_cluster
            else 0.0
        )
        reward = k.value + bonus
        out.append(Option(OptionKind.SWAP, (k.item_id,), reward, t, reward - rate * t))
    out.sort(key=lambda o: -o.score)
    return out


def predicted_viewpoint(cx: float, cy: float, x: float, y: float, distance: float) -> tuple[float, float]:
    """Where to look for a predicted respawn in the cluster at (cx, cy) from, coming from (x, y):
    `distance` [m] from the centre on the robot's side (the home side when the robot stands on
    the centre), turned by up to 90 degrees either way until clear of walls and obstacles."""
    ax, ay = x - cx, y - cy
    n = math.hypot(ax, ay)
    base = math.atan2(ay, ax) if n > 0.05 else math.pi
    (x0, x1), (y0, y1) = world.INTERIOR_X, world.INTERIOR_Y
    for k in (0, 1, -1, 2, -2, 3, -3):
        a = base + k * math.pi / 6
        vx, vy = cx + distance * math.cos(a), cy + distance * math.sin(a)
        if x0 + 0.3 <= vx <= x1 - 0.3 and y0 + 0.3 <= vy <= y1 - 0.3 and world.distance_to_static(vx, vy) >= 0.35:
            return vx, vy
    return cx + distance * math.cos(base), cy + distance * math.sin(base)


def drop_y(x: float, y: float, then: tuple[float, float] | None) -> float:
    """Where on the home lane line to drop an item carried from (x, y) [m] when the next trip
    will likely head for `then` (the held item's respawn cluster): the y that makes the way in
    plus the way back out shortest; the robot's own y when there is no such point."""
    if then is None:
        return min(max(y, -HOME_Y_LIMIT), HOME_Y_LIMIT)
    ys = np.linspace(-HOME_Y_LIMIT, HOME_Y_LIMIT, 52)
    cost = np.hypot(x - HOME_GOAL_X, y - ys) + np.hypot(then[0] - HOME_GOAL_X, then[1] - ys)
    return float(ys[int(np.argmin(cost))])


def home_lane(y: float, others: Sequence[float]) -> float:
    """This robot's home drop y [m]: its own y within the lanes, moved off the drop points of
    robots already heading home so that no two queue at one spot."""
    want = min(max(y, -HOME_Y_LIMIT), HOME_Y_LIMIT)
    if all(abs(want - o) >= LANE_SEPARATION for o in others):
        return want
    candidates = [want]
    for o in others:
        candidates += [o + LANE_SEPARATION, o - LANE_SEPARATION]
    ok = [
        c for c in candidates
        if -HOME_Y_LIMIT <= c <= HOME_Y_LIMIT and all(abs(c - o) >= LANE_SEPARATION - 1e-9 for o in others)
    ]  # fmt: skip
    return min(ok, key=lambda c: abs(c - want)) if ok else want


# --- exploration -------------------------------------------------------------------------------

ITEM_ZONE = 2.6  # cluster centres |x|, |y| <= 2 plus the 0.5 m cluster radius, plus a margin [m]
# Where each colour's clusters can lie (DESIGN section 2: centre x in the colour's integer range,
# items within 0.5 m of the centre), x range [m].
COLOUR_ZONE_X: dict[Colour, tuple[float, float]] = {
    Colour.RED: (-2.5, -0.5), Colour.GREEN: (-1.5, 1.5), Colour.BLUE: (0.5, 2.5),
}  # fmt: skip


def colour_focus(cells_x: F64, colour: Colour, outside: float = 0.05) -> F64:
    """Exploration weight per coverage cell when looking for `colour`: 1 where its clusters can
    lie, `outside` elsewhere."""
    lo, hi = COLOUR_ZONE_X[colour]
    return np.where((cells_x >= lo - 0.1) & (cells_x <= hi + 0.1), 1.0, outside)


@dataclass(frozen=True)
class Viewpoint:
    x: float
    y: float
    yaw: float


class Explorer:
    """Candidate viewpoints (0.5 m grid, 8 headings, clear of walls and obstacles) and which
    coverage cells each sees; the best one maximises the stale, item-bearing floor in view per
    travel time, away from the viewpoints other robots are heading for."""

    def __init__(
        self,
        cells_x: F64,
        cells_y: F64,
        *,
        with_obstacles: bool = True,
        spacing: float = 0.5,
        headings: int = 8,
        clearance: float = 0.35,
    ) -> None:
        self.cells_x, self.cells_y = cells_x, cells_y
        occ = Occlusion(with_obstacles, step=0.1)
        inside = (np.abs(cells_x) <= ITEM_ZONE) & (np.abs(cells_y) <= ITEM_ZONE)
        self.prior = np.where(inside, 1.0, 0.1)
        vps: list[Viewpoint] = []
        rows: list[npt.NDArray[np.bool_]] = []
        for x in np.arange(-3.5, 2.51, spacing):
            for y in np.arange(-2.5, 2.51, spacing):
                if world.distance_to_static(float(x), float(y), with_obstacles) < clearance:
                    continue
                for k in range(headings):
                    yaw = wrap(2 * math.pi * k / headings)
                    cam = camera.camera_pose(float(x), float(y), yaw)
                    view = camera.in_view(cam, cells_x, cells_y, margin=0.05, near=0.0, far=camera.RELIABLE_RANGE[1])
                    idx = np.flatnonzero(view)
                    if len(idx):
                        view[idx] = occ.visible(cam, cells_x[idx], cells_y[idx], stop_short=0.15)
                    vps.append(Viewpoint(float(x), float(y), yaw))
                    rows.append(view)
        self.viewpoints = vps
        self.visible = np.array(rows, dtype=np.float64)
        self._xy = np.array([(v.x, v.y) for v in vps])
        self._yaw = np.array([v.yaw for v in vps])

    def choose(
        self,
        pose: tuple[float, float, float],
        ages: F64,
        others: Sequence[tuple[float, float]] = (),
        p: PlanParams | None = None,
        *,
        horizon: float = 90.0,
        focus: F64 | None = None,
    ) -> Viewpoint | None:
        """The viewpoint with the most stale item-bearing cells in view per expected time;
        `focus` weighs the cells further (e.g. `colour_focus`)."""
        p = p or PlanParams()
        weight = self.prior * np.minimum(ages, horizon) / horizon
        if focus is not None:
            weight = weight * focus
        gain = self.visible @ weight
        d = np.hypot(self._xy[:, 0] - pose[0], self._xy[:, 1] - pose[1])
        turn = np.abs(wrap_array(self._yaw - pose[2]))
        cost = p.start_cost + 2.0 + p.detour * d / p.speed + turn / 1.5
        score = gain / cost
        score[d < 0.3] *= 0.2  # standing still sees nothing new
        for ox, oy in others:
            score[np.hypot(self._xy[:, 0] - ox, self._xy[:, 1] - oy) < 1.2] = 0.0
        if not np.any(score > 0):
            return None
        return self.viewpoints[int(np.argmax(score))]
