"""Unit tests of the random goal generator."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bus_schema import world
from services.random_goal.goal import GoalParams, RandomGoalGenerator, direction_range

GRID = world.occupancy_grid(True)
GRID_OPEN = world.occupancy_grid(False)
CLEARANCE = GoalParams().clearance


def clearance(x: float, y: float, with_obstacles: bool = True) -> float:
    return world.distance_to_static(x, y, with_obstacles)


def in_range(angle: float, low: float, high: float) -> bool:
    # Ranges may extend past pi (e.g. pi/2 .. 3pi/2); compare modulo 2pi.
    span = high - low
    return (angle - low) % (2 * math.pi) <= span + 1e-9


class TestDirectionRange:
    @pytest.mark.parametrize(
        ("x", "y", "heading"),
        [
            (2.5, 2.5, -3 * math.pi / 4),  # upper-right corner: toward south-west
            (2.5, -2.5, 3 * math.pi / 4),
            (-3.5, 2.5, -math.pi / 4),
            (-3.5, -2.5, math.pi / 4),
            (-3.5, 0.0, 0.0),  # by the home wall: east
            (2.5, 0.0, math.pi),
            (0.0, 2.5, -math.pi / 2),
            (0.0, -2.5, math.pi / 2),
        ],
    )
    def test_ranges_point_away_from_walls(self, x: float, y: float, heading: float) -> None:
        """Near walls and corners the range is centred on the inward direction."""
        low, high = direction_range(x, y)
        centre = (low + high) / 2
        assert math.cos(centre - heading) == pytest.approx(1.0)

    def test_centre_allows_every_direction(self) -> None:
        """In the open middle any heading is allowed."""
        assert direction_range(-0.5, 0.0) == (-math.pi, math.pi)


class TestGenerator:
    def test_goals_are_inside_and_free(self) -> None:
        """From many poses and seeds, goals are inside the arena, free, and clear of everything."""
        rng = np.random.default_rng(0)
        poses = [(float(x), float(y)) for x, y in zip(rng.uniform(-3.8, 2.8, 150), rng.uniform(-2.8, 2.8, 150), strict=True)]
        poses += [(2.8, 2.8), (-3.8, -2.8), (-3.5, 0.0), (0.0, 0.0), (-1.0, 1.3)]
        for seed in range(8):
            gen = RandomGoalGenerator(GRID, seed=seed)
            for x, y in poses:
                gx, gy, yaw = gen.goal(x, y)
                (x0, x1), (y0, y1) = world.INTERIOR_X, world.INTERIOR_Y
                assert x0 < gx < x1 and y0 < gy < y1
                assert GRID.is_free(gx, gy)
                assert clearance(gx, gy) >= CLEARANCE - world.MAP_RESOLUTION, (x, y, gx, gy)
                assert -math.pi < yaw <= math.pi

    def test_goals_are_one_to_one_and_a_half_metres_away(self) -> None:
        """A goal lies 1 to 1.5 m from the robot and its yaw is the direction of travel."""
        gen = RandomGoalGenerator(GRID_OPEN, seed=3)
        for _ in range(200):
            gx, gy, yaw = gen.goal(-0.5, 0.0)
            assert 1.0 - 1e-9 <= math.hypot(gx + 0.5, gy) <= 1.5 + 1e-9
            assert math.atan2(gy, gx + 0.5) == pytest.approx(yaw)
        assert gen.fallbacks == 0

    def test_goals_head_into_the_preferred_range(self) -> None:
        """From a corner, goals lie in the corner's inward quadrant."""
        gen = RandomGoalGenerator(GRID, seed=5)
        for _ in range(100):
            gx, gy, yaw = gen.goal(2.4, 2.4)
            assert in_range(yaw, -math.pi, -math.pi / 2)
            assert gx < 2.4 and gy < 2.4

    def test_same_seed_same_goals(self) -> None:
        """The generator is reproducible by seed."""
        a, b = RandomGoalGenerator(GRID, seed=11), RandomGoalGenerator(GRID, seed=11)
        assert [a.goal(0.0, 0.0) for _ in range(20)] == [b.goal(0.0, 0.0) for _ in range(20)]

    def test_each_requester_draws_from_its_own_stream(self) -> None:
        """Two robots asking in either order get the same goals: a lock-step run does not depend
        on which query reaches the service first. Different robots get different goals."""
        a, b = RandomGoalGenerator(GRID, seed=11), RandomGoalGenerator(GRID, seed=11)
        a_first = [(a.goal(0.0, 0.0, "robot1"), a.goal(1.0, 1.0, "robot2")) for _ in range(10)]
        b_first = [tuple(reversed((b.goal(1.0, 1.0, "robot2"), b.goal(0.0, 0.0, "robot1")))) for _ in range(10)]
        assert a_first == b_first
        c = RandomGoalGenerator(GRID, seed=11)
        assert [c.goal(0.0, 0.0, "robot1") for _ in range(5)] != [c.goal(0.0, 0.0, "robot2") for _ in range(5)]
        other_seed = RandomGoalGenerator(GRID, seed=12)
        assert other_seed.goal(0.0, 0.0, "robot1") != RandomGoalGenerator(GRID, seed=11).goal(0.0, 0.0, "robot1")

    def test_no_obstacles_map_allows_obstacle_spots(self) -> None:
        """Without obstacles their footprints are valid goal space."""
        assert not RandomGoalGenerator(GRID, seed=0).safe_map.is_safe(1.0, 1.0)
        assert RandomGoalGenerator(GRID_OPEN, seed=0).safe_map.is_safe(1.0, 1.0)

    def test_falls_back_to_a_safe_cell(self) -> None:
        """When no sample can be valid, the nearest safe cell is returned and counted."""
        gen = RandomGoalGenerator(GRID, GoalParams(min_distance=20.0, max_distance=30.0, tries=5), seed=0)
        gx, gy, _ = gen.goal(0.0, 0.0)
        assert gen.fallbacks == 1
        assert gen.safe_map.is_safe(gx, gy)

    def test_params_refuse_nonsense(self) -> None:
        """Inverted distance bounds are refused."""
        with pytest.raises(ValueError, match="min_distance"):
            GoalParams(min_distance=2.0, max_distance=1.0)
