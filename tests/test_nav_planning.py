"""Costmap and global planner units on the real arena map."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from bus_schema import world
from services.nav.costmap import INSCRIBED, LETHAL, Costmap
from services.nav.planner import Planner, PlanStatus
from services.nav.raycast import raycast, scan_angles

HOMES = [(-3.5, float(y)) for y in range(-2, 3)]
CLUSTER_CENTRES = [(float(x), float(y)) for x in range(-2, 3) for y in range(-2, 3) if not (abs(x) == 1 and abs(y) == 1)]


def true_clearance(points: np.ndarray) -> np.ndarray:
    """Distance [m] from points to the real walls and obstacles (not the grid)."""
    return np.min(np.stack([s.sdf(points[:, 0], points[:, 1]) for s in world.static_shapes(True)]), axis=0)


@pytest.fixture(scope="module")
def costmap() -> Costmap:
    return Costmap(world.occupancy_grid())


@pytest.fixture(scope="module")
def planner(costmap: Costmap) -> Planner:
    return Planner(costmap)


class TestCostmap:
    def test_grid_clearance_never_exceeds_true_clearance(self, costmap: Costmap) -> None:
        """The grid's clearance errs on the safe side of the real geometry everywhere in free space."""
        gx, gy = world.cell_centres()
        pts = np.stack([gx.ravel(), gy.ravel()], -1)
        free = ~costmap.lethal.ravel()
        assert np.all(costmap.clearance.ravel()[free] <= true_clearance(pts)[free] + 1e-9)

    def test_costs_follow_nav2_conventions(self, costmap: Costmap) -> None:
        """Walls are lethal, the inscribed zone is 253, cost decays with distance and is 0 far away."""
        assert costmap.cost_at(-4.0, 0.0) == LETHAL
        assert costmap.cost_at(1.0, 1.0) == LETHAL
        assert costmap.cost_at(-3.975 + 0.15, 0.0) == INSCRIBED
        line = [costmap.cost_at(-3.975 + d, 0.5) for d in np.arange(0.25, 0.6, 0.05)]
        assert all(a >= b for a, b in itertools.pairwise(line))
        assert 0 < line[0] < INSCRIBED
        assert costmap.cost_at(0.0, 0.0) == 0

    def test_scan_marks_a_new_obstacle_and_clears_it_when_it_leaves(self) -> None:
        """A box seen by the lidar is marked; once it moves away, ray tracing clears the stale marks."""
        grid = world.occupancy_grid()
        cm = Costmap(grid)
        blocked = np.asarray(grid.data != 0).copy()
        r0, c0 = grid.cell_of(-2.0, 0.0)
        blocked[r0 - 2 : r0 + 3, c0 - 2 : c0 + 3] = True
        angles = scan_angles()
        lidar = (-3.0, 0.0, 0.0)
        cm.update_scan(lidar, angles, raycast(grid, lidar, angles, blocked=blocked), 0.12, 3.5)
        assert cm.cost_at(-2.1, 0.0) == LETHAL
        assert cm.obstacles.sum() >= 3
        cm.update_scan(lidar, angles, raycast(grid, lidar, angles), 0.12, 3.5)
        assert cm.cost_at(-2.1, 0.0) == 0
        assert not cm.obstacles.any()

    def test_wall_returns_do_not_thicken_the_walls(self) -> None:
        """Returns from the static map (even a couple of cm off) leave the obstacle layer empty."""
        grid = world.occupancy_grid()
        cm = Costmap(grid)
        angles = scan_angles()
        for dx in (-0.03, 0.0, 0.03):
            lidar = (-2.0 + dx, 0.5, 0.1)
            cm.update_scan((lidar[0] - dx, lidar[1], lidar[2]), angles, raycast(grid, lidar, angles), 0.12, 3.5)
        assert not cm.obstacles.any()

    def test_scan_updates_give_the_costs_of_a_full_recompute(self) -> None:
        """A scan recomputes the costs only near the cells that flipped: over moving boxes, seen
        from moving poses, with keep-out discs, the costs equal those computed over the whole grid."""
        grid = world.occupancy_grid()
        cm = Costmap(grid)
        cm.set_keep_out([(-1.0, 0.5, 0.4)])
        angles = scan_angles()
        rng = np.random.default_rng(7)
        for _ in range(40):
            blocked = np.asarray(grid.data != 0).copy()
            for _box in range(rng.integers(0, 3)):
                r0, c0 = grid.cell_of(float(rng.uniform(-3.5, 2.5)), float(rng.uniform(-2.5, 2.5)))
                blocked[max(r0 - 2, 0) : r0 + 3, max(c0 - 2, 0) : c0 + 3] = True
            lidar = (float(rng.uniform(-3.5, 2.5)), float(rng.uniform(-2.5, 2.5)), float(rng.uniform(-3.1, 3.1)))
            version = cm.version
            cm.update_scan(lidar, angles, raycast(grid, lidar, angles, blocked=blocked), 0.12, 3.5)
            full = cm._costs(cm.clearance, cm.lethal, cm._keep_out_mask, cm.robots)
            assert np.array_equal(cm.cost, full)
            if cm.version != version:
                assert np.array_equal(cm.clearance, Costmap(grid)._clearance_of(cm.lethal))
        assert cm.version > 20  # the obstacle layer did change, most of the time

    def test_clear_obstacles_forgets_the_obstacle_layer(self) -> None:
        """The clear-costmap recovery drops every mark."""
        cm = Costmap(world.occupancy_grid())
        cm.obstacles[60, 60] = True
        cm._recompute()
        assert cm.cost[60, 60] == LETHAL
        cm.clear_obstacles()
        assert cm.cost[60, 60] != LETHAL


class TestPlanner:
    @pytest.mark.parametrize("home", HOMES)
    def test_every_cluster_centre_is_reachable_from_home_with_clearance(
        self, planner: Planner, home: tuple[float, float]
    ) -> None:
        """From each home spot a path reaches every possible cluster centre keeping the robot radius."""
        for goal in CLUSTER_CENTRES:
            plan = planner.plan(home, goal, 0.1)
            assert plan.ok, (home, goal, plan.detail)
            assert np.allclose(plan.points[0], home) and np.allclose(plan.points[-1], goal)
            assert true_clearance(plan.points).min() >= world.PLANNING_RADIUS, (home, goal)
            steps = np.hypot(*np.diff(plan.points, axis=0).T)
            assert steps.max() < 0.1  # no jumps through walls
            assert plan.length < 1.6 * math.dist(home, goal) + 0.5

    def test_paths_keep_away_from_obstacles_when_there_is_room(self, planner: Planner) -> None:
        """Cost-aware search passes between the obstacles near the middle rather than grazing one."""
        plan = planner.plan((-2.0, 0.0), (2.0, 0.0), 0.1)
        assert plan.ok
        assert true_clearance(plan.points[5:-5]).min() > 0.4

    def test_goal_inside_an_obstacle_with_tiny_tolerance_is_goal_occupied(self, planner: Planner) -> None:
        """A goal on the cylinder centre with 5 cm tolerance has no traversable cell to plan to."""
        plan = planner.plan((-3.5, 0.0), (1.0, 1.0), 0.05)
        assert plan.status is PlanStatus.GOAL_OCCUPIED

    def test_goal_next_to_an_obstacle_moves_within_tolerance(self, planner: Planner) -> None:
        """A goal in the inscribed zone is replaced by the nearest traversable cell within tolerance."""
        plan = planner.plan((-3.5, 0.0), (1.0, -0.6), 0.3)
        assert plan.ok and plan.goal is not None
        assert math.dist(plan.goal, (1.0, -0.6)) <= 0.3
        assert planner.costmap.cost_at(*plan.goal) < INSCRIBED

    def test_goal_off_the_map_is_out_of_map(self, planner: Planner) -> None:
        """A goal beyond the grid is refused."""
        assert planner.plan((-3.5, 0.0), (5.0, 0.0), 0.25).status is PlanStatus.OUT_OF_MAP

    def test_goal_behind_the_walls_has_no_path(self, planner: Planner) -> None:
        """A goal on the map but outside the walls cannot be reached."""
        status = planner.plan((-3.5, 0.0), (-4.25, 0.0), 0.05).status
        assert status in (PlanStatus.GOAL_OCCUPIED, PlanStatus.NO_VALID_PATH)

    def test_start_in_inflation_gets_out(self, planner: Planner) -> None:
        """A start 12 cm from a wall (inside the inscribed zone) still gets a path that begins at it."""
        start = (-3.975 + 0.12, 0.0)
        assert planner.costmap.cost_at(*start) == INSCRIBED
        plan = planner.plan(start, (0.0, 0.0), 0.1)
        assert plan.ok and np.allclose(plan.points[0], start)

    def test_start_inside_an_obstacle_is_start_occupied(self, planner: Planner) -> None:
        """A start on the cube itself is refused."""
        assert planner.plan((1.0, -1.0), (0.0, 0.0), 0.1).status is PlanStatus.START_OCCUPIED

    def test_obstacle_layer_blocks_a_path_and_forces_a_detour(self) -> None:
        """A wall of marks across the direct route makes blocked() true and the new plan go around."""
        cm = Costmap(world.occupancy_grid())
        planner = Planner(cm)
        direct = planner.plan((-3.0, 0.0), (-1.0, 0.0), 0.1)
        assert direct.ok
        r, c = cm.cell_of(-2.0, 0.0)
        cm.obstacles[r - 10 : r + 11, c] = True
        cm._recompute()
        assert planner.blocked(direct.points)
        detour = planner.plan((-3.0, 0.0), (-1.0, 0.0), 0.1)
        assert detour.ok and not planner.blocked(detour.points)
        assert detour.length > direct.length + 0.3

    def test_a_keep_out_disc_on_the_route_is_passed_around(self) -> None:
        """A plan straight over a keep-out disc goes around it, the detour is short, and the
        disc neither blocks the path nor changes the clearance that collision checks use."""
        cm = Costmap(world.occupancy_grid())
        planner = Planner(cm)
        clearance = cm.clearance.copy()
        cm.set_keep_out([(-2.0, 0.0, 0.24)])
        plan = planner.plan((-3.0, 0.0), (-1.0, 0.0), 0.1)
        assert plan.ok and not planner.blocked(plan.points)
        assert float(np.min(np.hypot(plan.points[:, 0] + 2.0, plan.points[:, 1]))) >= 0.24
        assert plan.length < 2.0 + 0.6
        assert np.array_equal(cm.clearance, clearance)
        cm.set_keep_out([])
        straight = planner.plan((-3.0, 0.0), (-1.0, 0.0), 0.1)
        assert float(np.min(np.hypot(straight.points[:, 0] + 2.0, straight.points[:, 1]))) < 0.05

    def test_a_goal_behind_a_ring_of_keep_outs_is_still_reached(self) -> None:
        """Keep-outs are soft: when the goal can only be reached through one, the plan crosses it."""
        cm = Costmap(world.occupancy_grid())
        ring = [(0.5 * math.cos(a), 0.5 * math.sin(a), 0.24) for a in np.linspace(0, 2 * math.pi, 12, endpoint=False)]
        cm.set_keep_out(ring)
        plan = Planner(cm).plan((-3.0, 0.0), (0.0, 0.0), 0.05)
        assert plan.ok and np.allclose(plan.points[-1], (0.0, 0.0))

    def test_plan_cost_is_infinite_through_lethal_cells(self, planner: Planner) -> None:
        """The weighted length of a segment through the cube is infinite."""
        assert planner.path_cost(np.array([[0.0, -1.0], [2.0, -1.0]])) == math.inf
        assert math.isfinite(planner.path_cost(np.array([[0.0, 0.0], [0.5, 0.0]])))
