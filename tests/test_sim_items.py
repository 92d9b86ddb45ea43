"""The item manager's rules and the seeded layout (DESIGN section 2), without pybullet."""

from __future__ import annotations

import math
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bus_schema import world
from bus_schema.messages import Colour
from simulator.items import COLOUR_ORDER, ItemRules, generate_layout

seeds = st.integers(min_value=0, max_value=2**31 - 1)


def rules_with_items(*items: tuple[Colour, float, float], robots: int = 1) -> ItemRules:
    """Rules whose items are replaced by the given (colour, x, y), one per cluster of that colour."""
    rules = ItemRules(0, world.robot_ids(robots))
    by_colour = {c: [k.index for k in rules.clusters if k.colour == c] for c in COLOUR_ORDER}
    rules.items = rules.items[: len(items)]
    for i, (colour, x, y) in enumerate(items):
        item = rules.items[i]
        item.item_id, item.colour, item.x, item.y, item.held_by = i, colour, x, y, None
        item.cluster = by_colour[colour][0]
    return rules


class TestLayout:
    @settings(max_examples=200, deadline=None)
    @given(seeds)
    def test_clusters_follow_the_placement_rules(self, seed: int) -> None:
        """Six integer-grid centres, two per colour, in the colour's x range, off obstacle cells,
        at least 1 m apart."""
        clusters, _ = generate_layout(random.Random(seed))
        assert len(clusters) == 6
        assert sorted(c.colour for c in clusters) == sorted([*COLOUR_ORDER, *COLOUR_ORDER])
        ranges = {Colour.RED: (-2, -1), Colour.GREEN: (-1, 1), Colour.BLUE: (1, 2)}
        for c in clusters:
            assert c.x == int(c.x) and c.y == int(c.y)
            assert ranges[c.colour][0] <= c.x <= ranges[c.colour][1]
            assert -2 <= c.y <= 2
            assert (int(c.x), int(c.y)) not in world.CLUSTER_OBSTACLE_CELLS
        for a in clusters:
            for b in clusters:
                if a is not b:
                    assert math.hypot(a.x - b.x, a.y - b.y) >= world.CLUSTER_MIN_SEPARATION

    @settings(max_examples=200, deadline=None)
    @given(seeds)
    def test_items_sit_in_their_cluster_apart_from_each_other(self, seed: int) -> None:
        """3..5 items per cluster within 0.5 m of its centre, every pair at least 0.3 m apart."""
        clusters, items = generate_layout(random.Random(seed))
        for c in clusters:
            members = [i for i in items if i.cluster == c.index]
            assert 3 <= len(members) <= 5
            for i in members:
                assert i.colour == c.colour
                assert math.hypot(i.x - c.x, i.y - c.y) <= world.CLUSTER_RADIUS + 1e-9
                assert world.distance_to_static(i.x, i.y) > world.ITEM_DIAMETER / 2
        for a in items:
            for b in items:
                if a is not b:
                    assert math.hypot(a.x - b.x, a.y - b.y) >= world.ITEM_MIN_SEPARATION - 1e-9
        assert [i.item_id for i in items] == list(range(len(items)))

    @settings(max_examples=50, deadline=None)
    @given(seeds)
    def test_same_seed_gives_the_same_layout(self, seed: int) -> None:
        """The layout is a function of the seed."""
        a, b = generate_layout(random.Random(seed)), generate_layout(random.Random(seed))
        assert a == b

    def test_different_seeds_give_different_layouts(self) -> None:
        """Seeds actually vary the layout."""
        layouts = {tuple((i.x, i.y) for i in generate_layout(random.Random(s))[1]) for s in range(10)}
        assert len(layouts) == 10


class TestPickup:
    def test_robot_within_pickup_radius_takes_the_item(self) -> None:
        """0.15 m from the origin picks up; 0.16 m does not."""
        rules = rules_with_items((Colour.RED, 0.0, 0.0))
        assert rules.check(0.1, {"robot1": (0.16, 0.0)}) == []
        events = rules.check(0.2, {"robot1": (0.149, 0.0)})
        assert [(e.kind, e.item_id) for e in events] == [("pickup", 0)]
        assert rules.held["robot1"] == 0
        assert rules.items[0].held_by == "robot1"

    def test_one_item_per_robot(self) -> None:
        """A holding robot over a same-colour item does not take a second one."""
        rules = rules_with_items((Colour.RED, 0.0, 0.0), (Colour.RED, 0.1, 0.0))
        rules.check(0.1, {"robot1": (0.05, 0.0)})
        rules.check(0.2, {"robot1": (0.1, 0.0)})
        assert sum(i.held_by == "robot1" for i in rules.items) == 1

    def test_two_robots_on_one_item_only_one_gets_it(self) -> None:
        """The item goes to one robot; the other stays empty."""
        rules = rules_with_items((Colour.GREEN, 0.0, 0.0), robots=2)
        rules.check(0.1, {"robot1": (0.05, 0.0), "robot2": (-0.05, 0.0)})
        assert rules.held == {"robot1": 0, "robot2": None}

    def test_held_item_follows_the_robot(self) -> None:
        """The held item's position is the robot's at each check."""
        rules = rules_with_items((Colour.GREEN, 0.0, 0.0))
        rules.check(0.1, {"robot1": (0.0, 0.0)})
        rules.check(0.2, {"robot1": (1.0, 2.0)})
        assert (rules.items[0].x, rules.items[0].y) == (1.0, 2.0)


class TestSwap:
    def test_driving_over_another_colour_swaps_and_exchanges_clusters(self) -> None:
        """The held item drops at the other's spot joining its cluster; the other is taken."""
        rules = rules_with_items((Colour.RED, 0.0, 0.0), (Colour.BLUE, 1.0, 0.0))
        red_cluster, blue_cluster = rules.items[0].cluster, rules.items[1].cluster
        rules.check(0.1, {"robot1": (0.0, 0.0)})
        events = rules.check(0.2, {"robot1": (1.05, 0.0)})
        assert [(e.kind, e.item_id, e.other_item) for e in events] == [("swap", 1, 0)]
        red, blue = rules.items
        assert rules.held["robot1"] == 1 and blue.held_by == "robot1" and red.held_by is None
        assert (red.x, red.y) == (1.0, 0.0)
        assert red.cluster == blue_cluster and blue.cluster == red_cluster

    def test_same_colour_does_not_swap(self) -> None:
        """Driving over an item of the held colour changes nothing."""
        rules = rules_with_items((Colour.RED, 0.0, 0.0), (Colour.RED, 1.0, 0.0))
        rules.check(0.1, {"robot1": (0.0, 0.0)})
        assert rules.check(0.2, {"robot1": (1.0, 0.0)}) == []
        assert rules.held["robot1"] == 0

    def test_swapping_back_waits_five_seconds(self) -> None:
        """Standing on the dropped item swaps back only 5 s after the last swap."""
        rules = rules_with_items((Colour.RED, 0.0, 0.0), (Colour.BLUE, 1.0, 0.0))
        rules.check(0.1, {"robot1": (0.0, 0.0)})
        rules.check(1.0, {"robot1": (1.0, 0.0)})
        assert rules.held["robot1"] == 1
        for k in range(1, 50):
            assert rules.check(1.0 + 0.1 * k, {"robot1": (1.0, 0.0)}) == []
        events = rules.check(6.0, {"robot1": (1.0, 0.0)})
        assert [(e.kind, e.item_id) for e in events] == [("swap", 0)]


class TestDelivery:
    @pytest.mark.parametrize(
        ("x", "y", "delivered"),
        [(-3.5, 0.0, True), (-3.01, 2.99, True), (-3.0, 0.0, False), (-2.99, 0.0, False), (-3.5, 3.0, False)],
    )
    def test_delivery_only_strictly_inside_the_home_zone(self, x: float, y: float, delivered: bool) -> None:
        """-4 < x < -3 and -3 < y < 3, strict."""
        rules = rules_with_items((Colour.BLUE, 0.0, 0.0))
        rules.check(0.1, {"robot1": (0.0, 0.0)})
        events = rules.check(0.2, {"robot1": (x, y)})
        assert bool(events) is delivered
        assert rules.score == (15 if delivered else 0)

    def test_delivery_scores_and_respawns_in_the_cluster(self) -> None:
        """The value is scored, the item is free again inside its cluster, the count stays."""
        rules = ItemRules(42, ["robot1"])
        count = len(rules.items)
        item = rules.items[0]
        cluster = rules.clusters[item.cluster]
        rules.check(0.1, {"robot1": (item.x, item.y)})
        rules.check(0.2, {"robot1": (-3.5, 0.0)})
        assert rules.score == item.value
        assert rules.tally.counts[item.colour] == 1 and rules.tally.total_count == 1
        assert item.held_by is None and rules.held["robot1"] is None
        assert math.hypot(item.x - cluster.x, item.y - cluster.y) <= world.CLUSTER_RADIUS + 1e-9
        assert len(rules.items) == count

    @settings(max_examples=30, deadline=None)
    @given(seeds, st.integers(min_value=1, max_value=3))
    def test_repeated_deliveries_keep_count_and_clusters(self, seed: int, robots: int) -> None:
        """Many pickup-deliver rounds keep the item count, values and cluster radius."""
        ids = world.robot_ids(robots)
        rules = ItemRules(seed, ids)
        count, t = len(rules.items), 0.0
        for k in range(40):
            rid = ids[k % robots]
            free = rules.free_items()
            target = free[k % len(free)]
            t += 0.1
            rules.check(t, {rid: (target.x, target.y)})
            t += 0.1
            rules.check(t, {rid: (-3.5, 0.0)})
        assert len(rules.items) == count
        assert rules.tally.total_count == 40
        assert rules.score == sum(rules.tally.values.values())
        for item in rules.items:
            c = rules.clusters[item.cluster]
            assert math.hypot(item.x - c.x, item.y - c.y) <= world.CLUSTER_RADIUS + 1e-9

    def test_rules_are_reproducible(self) -> None:
        """Same seed and robot path give the same events and final state."""

        def play() -> list[tuple[str, int, float, float]]:
            rules = ItemRules(9, ["robot1"])
            out = []
            for k in range(20):
                item = rules.free_items()[0]
                for ev in rules.check(0.2 * k, {"robot1": (item.x, item.y)}) + rules.check(0.2 * k + 0.1, {"robot1": (-3.5, 0)}):
                    out.append((ev.kind, ev.item_id, rules.items[ev.item_id].x, rules.items[ev.item_id].y))
            return out

        assert play() == play()
