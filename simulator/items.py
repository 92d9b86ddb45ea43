"""The original assessment's item manager as a pure module: the seeded cluster layout and the
pickup / swap / delivery rules of DESIGN section 2, checked every 0.1 s of sim time.

Everything random comes from one `random.Random(seed)`, so a seed and the sequence of robot
positions fix the layout, every respawn and the score.
"""

from __future__ import annotations

import math
import random
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from bus_schema import world
from bus_schema.messages import ITEM_VALUES, Colour

COLOUR_ORDER = (Colour.RED, Colour.GREEN, Colour.BLUE)
PLACEMENT_ATTEMPTS = 1000  # item spots tried before the most separated candidate is taken


@dataclass
class ItemState:
    item_id: int
    colour: Colour
    x: float  # map frame [m]
    y: float  # map frame [m]
    cluster: int
    held_by: str | None = None

    @property
    def value(self) -> int:
        return ITEM_VALUES[self.colour]


@dataclass(frozen=True)
class Cluster:
    index: int
    colour: Colour  # the colour it was seeded with; swaps may bring other colours in
    x: float  # centre [m]
    y: float  # centre [m]


@dataclass(frozen=True)
class ItemEvent:
    """Something the rules did at one check."""

    kind: str  # "pickup", "swap", "delivery"
    robot: str
    item_id: int
    stamp: float  # sim time [s]
    other_item: int | None = None  # the item dropped in a swap


@dataclass
class Tally:
    """Cumulative delivered counts and values per colour (the item_log)."""

    counts: dict[Colour, int] = field(default_factory=lambda: dict.fromkeys(COLOUR_ORDER, 0))
    values: dict[Colour, int] = field(default_factory=lambda: dict.fromkeys(COLOUR_ORDER, 0))

    @property
    def total_count(self) -> int:
        return sum(self.counts.values())

    @property
    def total_value(self) -> int:
        return sum(self.values.values())


def generate_centres(rng: random.Random) -> list[Cluster]:
    """Six cluster centres on the integer grid, two per colour, off the obstacle cells and at
    least CLUSTER_MIN_SEPARATION apart."""
    clusters: list[Cluster] = []
    for colour in COLOUR_ORDER:
        for _ in range(world.CLUSTERS_PER_COLOUR):
            while True:
                y = rng.randint(*world.CLUSTER_CENTRE_Y)
                x = rng.randint(*world.CLUSTER_CENTRE_X[colour])
                if (x, y) in world.CLUSTER_OBSTACLE_CELLS:
                    continue
                if any(math.hypot(x - c.x, y - c.y) < world.CLUSTER_MIN_SEPARATION for c in clusters):
                    continue
                clusters.append(Cluster(len(clusters), colour, float(x), float(y)))
                break
    return clusters


def place_in_cluster(rng: random.Random, cluster: Cluster, others: Sequence[tuple[float, float]]) -> tuple[float, float]:
    """A uniform-radius, uniform-angle spot within CLUSTER_RADIUS of the centre, at least
    ITEM_MIN_SEPARATION from every point in `others`. If no spot qualifies in PLACEMENT_ATTEMPTS
    draws (a crowded cluster), the draw farthest from its neighbours is taken."""
    best, best_gap = (cluster.x, cluster.y), -1.0
    for _ in range(PLACEMENT_ATTEMPTS):
        r = rng.uniform(0.0, world.CLUSTER_RADIUS)
        a = rng.uniform(0.0, 2.0 * math.pi)
        x, y = cluster.x + r * math.cos(a), cluster.y + r * math.sin(a)
        gap = min((math.hypot(x - ox, y - oy) for ox, oy in others), default=math.inf)
        if gap >= world.ITEM_MIN_SEPARATION:
            return x, y
        if gap > best_gap:
            best, best_gap = (x, y), gap
    return best


def generate_layout(rng: random.Random) -> tuple[list[Cluster], list[ItemState]]:
    """Clusters and their items: randint(3, 5) per cluster, items numbered from 0."""
    clusters = generate_centres(rng)
    items: list[ItemState] = []
    for cluster in clusters:
        for _ in range(rng.randint(*world.ITEMS_PER_CLUSTER)):
            x, y = place_in_cluster(rng, cluster, [(i.x, i.y) for i in items])
            items.append(ItemState(len(items), cluster.colour, x, y, cluster.index))
    return clusters, items


class ItemRules:
    """Item state plus the rules, advanced by `check(stamp, robot_positions)` every 0.1 s."""

    def __init__(self, seed: int, robots: Sequence[str]) -> None:
        self.rng = random.Random(seed)
        self.robots = list(robots)
        self.clusters, self.items = generate_layout(self.rng)
        self.held: dict[str, int | None] = dict.fromkeys(self.robots)
        self.last_swap: dict[str, float] = dict.fromkeys(self.robots, -math.inf)
        self.tally = Tally()

    @property
    def score(self) -> int:
        return self.tally.total_value

    def free_items(self) -> list[ItemState]:
        return [i for i in self.items if i.held_by is None]

    def _nearest_free(self, x: float, y: float, exclude_colour: Colour | None = None) -> ItemState | None:
        best: ItemState | None = None
        best_d = world.PICKUP_RADIUS
        for item in self.items:
            if item.held_by is not None or item.colour == exclude_colour:
                continue
            d = math.hypot(item.x - x, item.y - y)
            if d <= best_d:
                best, best_d = item, d
        return best

    def check(self, stamp: float, positions: Mapping[str, tuple[float, float]]) -> list[ItemEvent]:
        """Apply the rules once for robot origins `positions` (map frame [m]) at sim time `stamp`."""
        events: list[ItemEvent] = []
        for robot, held_id in self.held.items():
            if held_id is not None and robot in positions:
                self.items[held_id].x, self.items[held_id].y = positions[robot]
        for robot in self.robots:
            if robot not in positions:
                continue
            x, y = positions[robot]
            held_id = self.held[robot]
            if held_id is None:
                item = self._nearest_free(x, y)
                if item is not None:
                    item.held_by = robot
                    self.held[robot] = item.item_id
                    events.append(ItemEvent("pickup", robot, item.item_id, stamp))
                continue
            held = self.items[held_id]
            if world.in_home_zone(x, y):
                self.tally.counts[held.colour] += 1
                self.tally.values[held.colour] += held.value
                held.held_by = None
                self.held[robot] = None
                held.x, held.y = place_in_cluster(
                    self.rng, self.clusters[held.cluster], [(i.x, i.y) for i in self.free_items() if i is not held]
                )
                events.append(ItemEvent("delivery", robot, held.item_id, stamp))
                continue
            if stamp - self.last_swap[robot] < world.SWAP_COOLDOWN - 1e-9:
                continue
            other = self._nearest_free(x, y, exclude_colour=held.colour)
            if other is None:
                continue
            held.x, held.y, held.cluster, other.cluster = other.x, other.y, other.cluster, held.cluster
            held.held_by, other.held_by = None, robot
            self.held[robot] = other.item_id
            self.last_swap[robot] = stamp
            events.append(ItemEvent("swap", robot, other.item_id, stamp, other_item=held.item_id))
        return events
