"""Unit tests of the fleet strategy's planning: allocation by value per round-trip time, upgrades
through the swap rule, home lanes, exploration choice (pure)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bus_schema import world
from bus_schema.messages import Colour
from services.controller.fleet_plan import (
    Explorer,
    ItemView,
    OptionKind,
    PlanParams,
    drop_y,
    home_lane,
    options_free,
    options_holding,
    predicted_viewpoint,
    round_trip,
    upgrade_bonus,
)
from services.mapping.fusion import Coverage

P = PlanParams()


def item(item_id: int, colour: Colour, x: float, y: float, **kw: object) -> ItemView:
    value = {Colour.RED: 5, Colour.GREEN: 10, Colour.BLUE: 15}[colour]
    cluster = (float(round(x)), float(round(y)))
    return ItemView(item_id, colour, value, x, y, cluster=cluster, **kw)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def explorer() -> Explorer:
    return Explorer(*Coverage().centres())


class TestAllocation:
    def test_value_per_round_trip_not_distance_decides(self) -> None:
        """A blue twice as far beats a near red; a far blue loses to a near green."""
        red, blue = item(1, Colour.RED, -2.0, 0.0), item(2, Colour.BLUE, 0.0, 0.0)
        best = options_free((-3.3, 0.0), [red, blue], 300.0, P, upgrades=False)[0]
        assert best.ids == (2,)
        green, far_blue = item(3, Colour.GREEN, -2.0, 0.0), item(4, Colour.BLUE, 2.5, 2.5)
        best = options_free((-3.3, 0.0), [green, far_blue], 300.0, P, upgrades=False)[0]
        assert best.ids == (3,)

    def test_an_upgrade_carries_a_cheap_item_to_a_dear_one(self) -> None:
        """With a red near home and blues far, picking the red and swapping it for a blue wins:
        the blue then respawns in the red's cluster near home."""
        items = [item(1, Colour.RED, -2.0, 0.0), item(2, Colour.BLUE, 2.0, 0.0), item(3, Colour.BLUE, 2.0, 0.4)]
        best = options_free((-3.3, 0.0), items, 300.0, P)[0]
        assert best.kind is OptionKind.UPGRADE and best.ids[0] == 1 and best.ids[1] in {2, 3}
        assert best.reward > 15

    def test_the_upgrade_bonus_fades_with_time_and_saturation(self) -> None:
        """No bonus when too little time is left to come back; less once dear items sit near home."""
        blue = item(2, Colour.BLUE, 2.0, 0.0)
        near = (-2.0, 0.0)
        full = upgrade_bonus(near, blue, 5, [blue], remaining=300.0, duration=40.0, p=P)
        assert full > 0
        assert upgrade_bonus(near, blue, 5, [blue], remaining=45.0, duration=40.0, p=P) == 0.0
        crowded = [blue] + [item(10 + k, Colour.BLUE, -2.0, 0.1 * k) for k in range(3)]
        assert upgrade_bonus(near, blue, 5, crowded, remaining=300.0, duration=40.0, p=P) < full
        assert round_trip(near, P) < round_trip(blue.cluster, P)

    def test_holding_a_cheap_item_next_to_a_dear_one_swaps_first(self) -> None:
        """Holding a red beside a blue, swapping beats driving the red home."""
        blue = item(2, Colour.BLUE, 1.0, 0.0)
        best = options_holding((0.7, 0.0), 5, Colour.RED, (-2.0, 0.0), [blue], remaining=300.0, rate=0.3, p=P)[0]
        assert best.kind is OptionKind.SWAP and best.ids == (2,)

    def test_holding_the_dearest_colour_goes_home(self) -> None:
        """Nothing beats a held blue: no swap is ever proposed."""
        opts = options_holding((0.0, 0.0), 15, Colour.BLUE, None, [item(1, Colour.RED, 0.2, 0.0)], remaining=300.0, rate=0.3, p=P)
        assert [o.kind for o in opts] == [OptionKind.HOME]

    def test_nothing_is_planned_that_cannot_finish_in_time(self) -> None:
        """A trip longer than the time left is not an option."""
        assert options_free((-3.3, 0.0), [item(1, Colour.BLUE, 2.0, 2.0)], 20.0, P) == []


class TestHomeLanes:
    def test_robots_get_distinct_drop_points(self) -> None:
        """A robot heading home next to another's drop point takes a lane at least 0.8 m away."""
        assert home_lane(0.3, []) == pytest.approx(0.3)
        lane = home_lane(0.3, [0.0])
        assert abs(lane - 0.0) >= 0.8 - 1e-9
        lane3 = home_lane(0.3, [0.0, lane])
        assert min(abs(lane3 - 0.0), abs(lane3 - lane)) >= 0.8 - 1e-9
        assert abs(home_lane(5.0, [])) <= 2.6


class TestExploration:
    def test_goes_to_look_at_the_least_recently_seen_area(self, explorer: Explorer) -> None:
        """With everything seen but the far corner, the chosen viewpoint looks at that corner."""
        xs, ys = explorer.cells_x, explorer.cells_y
        ages = np.zeros(len(xs))
        stale = (xs > 1.0) & (ys > 1.0)
        ages[stale] = 999.0
        vp = explorer.choose((-3.5, 0.0, 0.0), ages)
        assert vp is not None
        seen = explorer.visible[explorer.viewpoints.index(vp)] > 0
        assert (seen & stale).sum() >= 8

    def test_keeps_away_from_other_robots_viewpoints(self, explorer: Explorer) -> None:
        """A viewpoint another robot is heading for is not chosen again."""
        ages = np.full(len(explorer.cells_x), 999.0)
        first = explorer.choose((0.0, 0.0, 0.0), ages)
        assert first is not None
        second = explorer.choose((0.0, 0.0, 0.0), ages, others=[(first.x, first.y)])
        assert second is not None
        assert math.hypot(second.x - first.x, second.y - first.y) >= 1.2

    def test_nothing_stale_means_no_goal(self, explorer: Explorer) -> None:
        """When every cell was just seen there is nothing to explore."""
        assert explorer.choose((0.0, 0.0, 0.0), np.zeros(len(explorer.cells_x))) is None


class TestPredictedViewpoint:
    @pytest.mark.parametrize(
        ("cx", "cy", "x", "y"), [(-2.0, 0.0, -3.25, 0.3), (-2.0, 2.0, -3.25, 2.5), (1.0, 0.0, 1.0, 0.0), (2.0, -2.0, -3.0, -2.0)]
    )
    def test_the_whole_cluster_is_in_view_from_clear_floor(self, cx: float, cy: float, x: float, y: float) -> None:
        """From the viewpoint, facing the centre, the cluster's 0.5 m disc (plus an item's radius)
        fits inside the camera's field of view, and the robot stands clear of walls and obstacles."""
        vx, vy = predicted_viewpoint(cx, cy, x, y, 1.25)
        assert math.hypot(vx - cx, vy - cy) == pytest.approx(1.25)
        assert math.asin(0.575 / math.hypot(vx - cx, vy - cy)) < world.CAMERA_HFOV / 2 - 0.05
        assert world.distance_to_static(vx, vy) >= 0.35

    def test_it_is_on_the_side_the_robot_comes_from(self) -> None:
        """Coming from home, the viewpoint lies between home and the cluster."""
        vx, _ = predicted_viewpoint(-1.0, 0.0, -3.25, 0.0, 1.25)
        assert vx == pytest.approx(-2.25)


class TestDropPoint:
    def test_the_drop_point_leans_towards_the_next_trip(self) -> None:
        """Carrying from (1, 2) with the respawn due at (-2, -2), the drop y lies between the two,
        and the way in plus out is shorter than dropping at the robot's own y."""
        y = drop_y(1.0, 2.0, (-2.0, -2.0))
        assert -2.0 < y < 2.0
        hx = -3.25

        def way(ly: float) -> float:
            return math.hypot(1.0 - hx, 2.0 - ly) + math.hypot(-2.0 - hx, -2.0 - ly)

        assert way(y) < way(2.0) - 1.0

    def test_without_a_next_trip_it_is_the_robots_own_y(self) -> None:
        assert drop_y(0.0, 1.2, None) == 1.2
        assert drop_y(0.0, 2.9, None) == pytest.approx(2.55)
