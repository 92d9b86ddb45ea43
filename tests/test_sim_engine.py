"""The simulation core without the bus: motion limits, collisions, odometry, lidar, and the
pybullet world agreeing with the occupancy grid. The robots here have the default dynamics (the
wheel acceleration limit, the lidar noise) except where a test measures the exact geometry;
tests/test_sim_dynamics.py tests the two themselves."""

from __future__ import annotations

import math
import random
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from bus_schema import world
from simulator.engine import SimConfig, Simulation
from simulator.export_map import main as export_main
from simulator.kinematics import compose


@pytest.fixture
def sim1() -> Iterator[Simulation]:
    sim = Simulation(SimConfig(robots=1, seed=3))
    yield sim
    sim.close()


@pytest.fixture
def sim2() -> Iterator[Simulation]:
    sim = Simulation(SimConfig(robots=2, seed=3))
    yield sim
    sim.close()


@pytest.fixture
def exact1() -> Iterator[Simulation]:
    """One robot whose commands take effect at once and whose lidar ranges are exact."""
    sim = Simulation(SimConfig(robots=1, seed=3, wheel_accel=0.0, lidar_noise=0.0))
    yield sim
    sim.close()


@pytest.fixture
def exact2() -> Iterator[Simulation]:
    sim = Simulation(SimConfig(robots=2, seed=3, wheel_accel=0.0, lidar_noise=0.0))
    yield sim
    sim.close()


def drive(sim: Simulation, commands: dict[str, tuple[float, float]], seconds: float) -> None:
    """Re-send `commands` every 0.1 s (as a driver would) for `seconds` of sim time."""
    for k in range(round(seconds / sim.config.dt)):
        if k % 10 == 0:
            for rid, (v, w) in commands.items():
                sim.command(rid, v, w)
        sim.step()


def body_points(pose: tuple[float, float, float], n: int = 11) -> np.ndarray:
    """Sample points covering the robot's body box in the map frame."""
    bx, by = world.BODY_SIZE
    u = np.linspace(-bx / 2, bx / 2, n) + world.BODY_OFFSET_X
    v = np.linspace(-by / 2, by / 2, n)
    gu, gv = np.meshgrid(u, v)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return np.stack([pose[0] + c * gu - s * gv, pose[1] + s * gu + c * gv], axis=-1).reshape(-1, 2)


def inside_body(pose: tuple[float, float, float], points: np.ndarray) -> np.ndarray:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    dx, dy = points[:, 0] - pose[0], points[:, 1] - pose[1]
    u, v = c * dx + s * dy - world.BODY_OFFSET_X, -s * dx + c * dy
    bx, by = world.BODY_SIZE
    return (np.abs(u) < bx / 2 - 1e-4) & (np.abs(v) < by / 2 - 1e-4)


def static_penetration(pose: tuple[float, float, float], with_obstacles: bool = True) -> float:
    """Most negative signed distance of any body sample point to walls and obstacles."""
    pts = body_points(pose)
    return float(min(s.sdf(pts[:, 0], pts[:, 1]).min() for s in world.static_shapes(with_obstacles)))


class TestMotion:
    def test_commands_are_clamped_to_the_robot_limits(self, exact1: Simulation, sim1: Simulation) -> None:
        """A command above 0.26 m/s and 1.82 rad/s drives at the limits (the distances with
        instant wheels; with the acceleration limit, the twist it ends at)."""
        exact1.teleport("robot1", (0.0, 0.0, 0.0))
        drive(exact1, {"robot1": (1.0, 0.0)}, 1.0)
        assert exact1.robots[0].pose[0] == pytest.approx(world.MAX_LINEAR, abs=1e-6)
        drive(exact1, {"robot1": (0.0, -5.0)}, 0.5)
        assert exact1.robots[0].pose[2] == pytest.approx(-world.MAX_ANGULAR * 0.5, abs=1e-6)
        sim1.teleport("robot1", (0.0, 0.0, 0.0))
        drive(sim1, {"robot1": (1.0, 0.0)}, 1.0)
        assert sim1.robots[0].twist == pytest.approx((world.MAX_LINEAR, 0.0), abs=1e-9)
        drive(sim1, {"robot1": (0.0, -5.0)}, 1.0)
        assert sim1.robots[0].twist == pytest.approx((0.0, -world.MAX_ANGULAR), abs=1e-9)

    def test_robot_stops_when_commands_stop_arriving(self, sim1: Simulation) -> None:
        """Half a second of sim time without cmd_vel stops the robot."""
        sim1.teleport("robot1", (0.0, 0.0, 0.0))
        sim1.command("robot1", 0.2, 0.0)
        for _ in range(200):
            sim1.step()
        assert sim1.robots[0].pose[0] == pytest.approx(0.2 * 0.5, abs=0.011)
        assert sim1.robots[0].timed_out

    def test_estop_holds_every_robot(self, sim2: Simulation) -> None:
        """While the e-stop is engaged commands are ignored; releasing it resumes motion."""
        before = [r.pose for r in sim2.robots]
        sim2.estop = True
        drive(sim2, {"robot1": (0.2, 0.0), "robot2": (0.2, 0.5)}, 1.0)
        assert [r.pose for r in sim2.robots] == before
        sim2.estop = False
        drive(sim2, {"robot1": (0.2, 0.0)}, 0.5)
        # 0.5 s at 0.2 m/s, less the 0.02 m the ramp up to it (1 m/s², 0.2 s) costs.
        assert sim2.robots[0].pose[0] > before[0][0] + 0.075
        assert sim2.robots[0].twist == pytest.approx((0.2, 0.0), abs=1e-9)

    def test_exact_odometry_composes_with_the_start_pose(self, sim1: Simulation) -> None:
        """With no noise, start ∘ odom is the map pose and odom starts at the origin."""
        assert sim1.robots[0].odom_pose == (0.0, 0.0, 0.0)
        drive(sim1, {"robot1": (0.2, 0.4)}, 3.0)
        robot = sim1.robots[0]
        mx, my, myaw = compose(robot.start, robot.odom_pose)
        assert (mx, my) == pytest.approx(robot.pose[:2], abs=1e-9)
        assert math.cos(myaw - robot.pose[2]) == pytest.approx(1.0)
        assert robot.twist == pytest.approx((0.2, 0.4), abs=1e-6)

    def test_noisy_odometry_drifts_reproducibly(self) -> None:
        """Odometry noise moves the odom estimate off the truth, the same way for the same seed."""
        ends = []
        for _ in range(2):
            sim = Simulation(SimConfig(robots=1, seed=5, odom_noise=0.05))
            drive(sim, {"robot1": (0.2, 0.3)}, 4.0)
            robot = sim.robots[0]
            ends.append((compose(robot.start, robot.odom_pose), robot.pose))
            sim.close()
        (est, truth), (est2, _) = ends
        assert est == est2
        assert math.hypot(est[0] - truth[0], est[1] - truth[1]) > 0.01


class TestCollisions:
    def test_robot_driven_into_a_wall_stops_at_it(self, sim1: Simulation) -> None:
        """Driving backwards-facing into the home wall ends touching it, never through it."""
        sim1.teleport("robot1", (-3.5, 0.0, math.pi))
        drive(sim1, {"robot1": (0.26, 0.0)}, 3.0)
        x = sim1.robots[0].pose[0]
        front = x - (world.BODY_SIZE[0] / 2 + world.BODY_OFFSET_X)  # body front edge facing -x
        assert world.INTERIOR_X[0] <= front < world.INTERIOR_X[0] + 0.003
        assert sim1.robots[0].blocked
        clearance = sim1.clearance("robot1")
        assert 0.0 < clearance < 0.003
        assert sim1.in_collision("robot1", clearance)

    def test_robot_slides_along_a_wall_at_a_glancing_angle(self, sim1: Simulation) -> None:
        """Driving at 30 degrees into a side wall keeps moving along it."""
        sim1.teleport("robot1", (0.0, 2.6, math.radians(30)))
        drive(sim1, {"robot1": (0.26, 0.0)}, 4.0)
        x = sim1.robots[0].pose[0]
        assert x > 0.6
        assert static_penetration(sim1.robots[0].pose) > -1e-3

    def test_two_robots_driven_into_each_other_do_not_overlap(self, sim2: Simulation) -> None:
        """Head-on robots stop at contact; neither body enters the other."""
        sim2.teleport("robot1", (0.0, 0.6, -math.pi / 2))
        sim2.teleport("robot2", (0.0, -0.6, math.pi / 2 + 0.3))
        drive(sim2, {"robot1": (0.26, 0.0), "robot2": (0.26, 0.1)}, 6.0)
        a, b = sim2.robots[0].pose, sim2.robots[1].pose
        assert not inside_body(a, body_points(b)).any()
        assert not inside_body(b, body_points(a)).any()
        assert math.hypot(a[0] - b[0], a[1] - b[1]) < 0.4  # they did meet

    def test_random_driving_never_penetrates_anything(self) -> None:
        """Three robots under random commands never overlap walls, obstacles or each other."""
        sim = Simulation(SimConfig(robots=3, seed=11))
        rng = random.Random(7)
        try:
            for k in range(4000):
                if k % 50 == 0:
                    for rid in sim.robot_ids:
                        sim.command(rid, rng.uniform(-0.26, 0.26), rng.uniform(-1.82, 1.82))
                sim.step()
                if k % 20 == 0:
                    poses = [r.pose for r in sim.robots]
                    for i, p in enumerate(poses):
                        assert static_penetration(p) > -2e-3, (k, i, p)
                        for j, q in enumerate(poses):
                            if i != j:
                                assert not inside_body(p, body_points(q)).any(), (k, i, j)
        finally:
            sim.close()


class TestLidar:
    def test_ranges_follow_the_lds_angle_convention(self, exact1: Simulation) -> None:
        """Index 0 looks ahead, indices grow counter-clockwise, obstacles are where the map says
        (to 5 mm: the exact ranges, without the 0.01 m noise)."""
        exact1.teleport("robot1", (-1.0, 0.0, 0.0))
        ranges = exact1.scan("robot1")
        assert len(ranges) == world.LIDAR_SAMPLES
        lx = -1.0 + world.LIDAR_POSITION[0]
        # Left (index 90): the rotated cube at (-1, 1), its lower corner edge at |dx| + |dy| = 0.3536.
        assert ranges[90] == pytest.approx(1.0 - (0.25 * math.sqrt(2) - abs(lx + 1.0)), abs=0.005)
        # Right (index 270): the cylinder at (-1, -1), met 0.064 m off its axis.
        assert ranges[270] == pytest.approx(1.0 - math.sqrt(0.25**2 - (lx + 1.0) ** 2), abs=0.005)
        # Ahead: nothing within 3.5 m along y = 0.
        assert ranges[0] is None

    def test_lidar_sees_other_robots_but_not_items(self, exact2: Simulation) -> None:
        """Another robot's body returns; an item straight ahead does not (exact ranges)."""
        exact2.teleport("robot1", (0.0, 2.0, 0.0))
        exact2.teleport("robot2", (1.0, 2.0, 0.0))
        item = exact2.rules.items[0]
        exact2.arena.place_item(item.item_id, 0.5, 2.0, visible=True)
        ranges = exact2.scan("robot1")
        expected = 1.0 + world.BODY_OFFSET_X - world.BODY_SIZE[0] / 2 - world.LIDAR_POSITION[0]
        assert ranges[0] == pytest.approx(expected, abs=0.005)


class TestWorldAgreesWithGrid:
    @pytest.mark.parametrize("with_obstacles", [True, False])
    def test_vertical_rays_hit_exactly_where_the_grid_is_occupied(self, with_obstacles: bool) -> None:
        """A ray down through each cell centre hits pybullet geometry iff the shapes cover it,
        and the grid marks every such cell occupied and every clear interior cell free."""
        sim = Simulation(SimConfig(robots=1, with_obstacles=with_obstacles))
        try:
            sim.teleport("robot1", (-9.0, -9.0, 0.0))  # out of the way of the rays
            grid = world.occupancy_grid(with_obstacles)
            gx, gy = world.cell_centres()
            starts = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, 1.0)], axis=1)
            ends = starts.copy()
            ends[:, 2] = 0.01
            hit = sim.arena.ray_fractions(starts, ends) < 1.0
            sdf = np.min(np.stack([s.sdf(gx, gy) for s in world.static_shapes(with_obstacles)]), axis=0).ravel()
            data = grid.data.ravel()
            assert np.all(data[hit] == world.OCCUPIED)
            assert np.all(hit[sdf < -1e-3])
            assert not np.any(hit[sdf > 1e-3])
            assert np.all(data[(sdf > world.MAP_RESOLUTION) & (data != world.UNKNOWN)] == world.FREE)
        finally:
            sim.close()


class TestMapExport:
    def test_export_writes_a_map_server_pair(self, tmp_path: Path) -> None:
        """The CLI writes map.pgm (153 x 134, P5) and map.yaml with the grid's resolution and origin."""
        assert export_main([str(tmp_path / "maps")]) == 0
        pgm = (tmp_path / "maps" / "map.pgm").read_bytes()
        assert pgm.startswith(b"P5\n153 134\n255\n")
        assert len(pgm) == len(b"P5\n153 134\n255\n") + 153 * 134
        yaml = (tmp_path / "maps" / "map.yaml").read_text()
        assert "resolution: 0.05" in yaml and "origin: [-4.33, -3.37, 0.0]" in yaml

    def test_obstacle_free_map_has_fewer_occupied_cells(self, tmp_path: Path) -> None:
        """--no-obstacles exports the arena without its four obstacles."""
        export_main([str(tmp_path), "--name", "full"])
        export_main([str(tmp_path), "--name", "empty", "--no-obstacles"])
        header = len(b"P5\n153 134\n255\n")
        full = np.frombuffer((tmp_path / "full.pgm").read_bytes()[header:], dtype=np.uint8)
        empty = np.frombuffer((tmp_path / "empty.pgm").read_bytes()[header:], dtype=np.uint8)
        assert (full == 0).sum() > (empty == 0).sum() + 4 * 50
