"""The report's robot (issue 16): the Gazebo TurtleBot3 Waffle Pi's wheel acceleration limit
(`kinematics.WheelDrive`, max_wheel_acceleration 1.0 m/s² at the rim) and its lidar's Gaussian
range noise (stddev 0.01 m), both on by default."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest

from bus_schema import world
from simulator.engine import SimConfig, Simulation
from simulator.kinematics import WheelDrive, body_twist, wheel_speeds


def exact_sim() -> Simulation:
    """One robot with exact kinematics and a noiseless lidar."""
    return Simulation(SimConfig(robots=1, seed=3, wheel_accel=0.0, lidar_noise=0.0))


class TestDefaults:
    def test_both_are_on_by_default_with_the_gazebo_models_values(self) -> None:
        """SimConfig, unless told otherwise, is the Gazebo model's robot: 1.0 m/s², 0.01 m."""
        assert world.MAX_WHEEL_ACCELERATION == 1.0 and world.LIDAR_NOISE == 0.01
        cfg = SimConfig()
        assert (cfg.wheel_accel, cfg.lidar_noise) == (world.MAX_WHEEL_ACCELERATION, world.LIDAR_NOISE)


class TestWheelDrive:
    def test_wheel_speeds_and_body_twist_are_inverse(self) -> None:
        left, right = wheel_speeds(0.2, 1.0)
        assert (left, right) == pytest.approx((0.2 - 0.1435, 0.2 + 0.1435))
        assert body_twist(left, right) == pytest.approx((0.2, 1.0))

    @pytest.mark.parametrize(("linear", "angular"), [(0.26, 0.0), (0.0, 1.82), (0.2, -1.0), (-0.26, 1.82)])
    def test_each_wheel_changes_by_at_most_accel_dt_per_step(self, linear: float, angular: float) -> None:
        """From rest, no wheel's rim speed changes by more than accel * dt in a step, and the
        commanded twist is reached exactly, at the time the faster-changing wheel needs."""
        accel, dt = 1.0, 0.01
        drive = WheelDrive(accel)
        target = wheel_speeds(linear, angular)
        previous = (0.0, 0.0)
        twist = (0.0, 0.0)
        steps = 0
        while twist != (linear, angular):
            twist = drive.update(linear, angular, dt)
            steps += 1
            for before, now in zip(previous, (drive.left, drive.right), strict=True):
                assert abs(now - before) <= accel * dt + 1e-12
            previous = (drive.left, drive.right)
            assert steps < 1000
        assert (drive.left, drive.right) == target
        assert steps == math.ceil(max(abs(target[0]), abs(target[1])) / (accel * dt) - 1e-9)
        assert drive.update(linear, angular, dt) == (linear, angular)  # and stays there

    def test_a_step_command_ramps_linearly(self) -> None:
        """0 -> 0.26 m/s at 1 m/s²: 0.05 m/s after 5 steps of 10 ms; the body turns not at all."""
        drive = WheelDrive(1.0)
        for _ in range(5):
            twist = drive.update(0.26, 0.0, 0.01)
        assert twist == pytest.approx((0.05, 0.0))

    def test_slowing_down_is_limited_too(self) -> None:
        """A stop command from full speed brakes over 0.26 s, not at once."""
        drive = WheelDrive(1.0, *wheel_speeds(0.26, 0.0))
        assert drive.update(0.0, 0.0, 0.1)[0] == pytest.approx(0.16)
        assert drive.update(0.0, 0.0, 0.1)[0] == pytest.approx(0.06)
        assert drive.update(0.0, 0.0, 0.1) == (0.0, 0.0)

    def test_zero_means_unlimited(self) -> None:
        """accel 0: the command is the twist at once, exactly."""
        drive = WheelDrive(0.0)
        assert drive.update(0.26, -1.82, 0.01) == (0.26, -1.82)
        assert (drive.left, drive.right) == wheel_speeds(0.26, -1.82)
        assert drive.update(0.0, 0.0, 0.01) == (0.0, 0.0)

    def test_hold_sets_the_wheels_to_the_body_motion(self) -> None:
        """After a blocked step the wheels turn as the body moved: from standing, a ramp again."""
        drive = WheelDrive(1.0, *wheel_speeds(0.26, 0.0))
        drive.hold(0.0, 0.0)
        assert (drive.left, drive.right) == (0.0, 0.0)
        assert drive.update(0.26, 0.0, 0.01)[0] == pytest.approx(0.01)
        drive.hold(0.1, 0.5)
        assert (drive.left, drive.right) == wheel_speeds(0.1, 0.5)


class TestSimulationAcceleration:
    def test_a_step_command_ramps_up(self) -> None:
        """With the default limit, 0.1 s after a full-speed command the robot moves at about
        0.1 m/s, not 0.26; after 0.26 s it is at full speed, having lagged 0.0338 m behind."""
        sim = Simulation(SimConfig(robots=1, seed=3))
        try:
            sim.teleport("robot1", (0.0, 0.0, 0.0))
            sim.command("robot1", 0.26, 0.0)
            for _ in range(10):
                sim.step()
            assert sim.robots[0].twist[0] == pytest.approx(0.1, abs=1e-6)
            assert sim.robots[0].pose[0] == pytest.approx(sum(0.01 * k for k in range(1, 11)) * 0.01, abs=1e-6)
            for _ in range(20):
                sim.step()
            assert sim.robots[0].twist == pytest.approx((0.26, 0.0), abs=1e-9)
            assert sim.robots[0].pose[0] == pytest.approx(0.26 * 0.3 - 0.26**2 / 2, abs=2e-3)
        finally:
            sim.close()

    def test_unlimited_is_the_command_at_once(self) -> None:
        sim = exact_sim()
        try:
            sim.teleport("robot1", (0.0, 0.0, 0.0))
            sim.command("robot1", 0.26, 0.0)
            sim.step()
            assert sim.robots[0].twist == pytest.approx((0.26, 0.0), abs=1e-9)
        finally:
            sim.close()

    def test_a_robot_blocked_by_a_wall_does_not_keep_its_wheel_speed(self) -> None:
        """Pushed into the wall its wheels turn no faster than it moves; backing off, it ramps up
        from standing instead of leaping away at the speed the wheels had before the wall."""
        sim = Simulation(SimConfig(robots=1, seed=3, lidar_noise=0.0))
        try:
            sim.teleport("robot1", (-3.5, 0.0, math.pi))
            for k in range(300):
                if k % 10 == 0:
                    sim.command("robot1", 0.26, 0.0)
                sim.step()
            robot = sim.robots[0]
            assert robot.blocked
            assert abs(robot.wheels.left) < 0.02 and abs(robot.wheels.right) < 0.02
            sim.command("robot1", -0.26, 0.0)
            sim.step()
            assert robot.twist[0] == pytest.approx(-0.01, abs=0.011)
        finally:
            sim.close()

    def test_the_estop_brakes_within_the_limit(self) -> None:
        """The e-stop zeroes the command; the robot stops after 0.26 s at most, in 0.034 m."""
        sim = Simulation(SimConfig(robots=1, seed=3, lidar_noise=0.0))
        try:
            sim.teleport("robot1", (0.0, 0.0, 0.0))
            for k in range(100):
                if k % 10 == 0:
                    sim.command("robot1", 0.26, 0.0)
                sim.step()
            x0 = sim.robots[0].pose[0]
            sim.estop = True
            for _ in range(27):
                sim.step()
            assert sim.robots[0].twist == (0.0, 0.0)
            assert sim.robots[0].pose[0] - x0 == pytest.approx(0.26**2 / 2, abs=3e-3)
        finally:
            sim.close()


@pytest.fixture
def exact() -> Iterator[Simulation]:
    sim = exact_sim()
    yield sim
    sim.close()


class TestLidarNoise:
    POSE = (-1.0, 0.0, 0.0)

    def scans(self, seed: int, count: int, noise: float = world.LIDAR_NOISE) -> list[list[float | None]]:
        sim = Simulation(SimConfig(robots=1, seed=seed, wheel_accel=0.0, lidar_noise=noise))
        try:
            sim.teleport("robot1", self.POSE)
            return [sim.scan("robot1") for _ in range(count)]
        finally:
            sim.close()

    def test_the_same_seed_gives_the_same_ranges(self) -> None:
        """Seeded per robot from the mission seed: repeatable (the lock step), and each scan is a new draw."""
        a, b, c = self.scans(4, 3), self.scans(4, 3), self.scans(5, 3)
        assert a == b
        assert a != c
        assert a[0] != a[1]

    def test_noise_is_gaussian_with_the_configured_deviation(self, exact: Simulation) -> None:
        """Against the exact ranges at the same pose: mean about 0, standard deviation about 0.01 m."""
        exact.teleport("robot1", self.POSE)
        truth = exact.scan("robot1")
        errors = [
            r - t
            for scan in self.scans(4, 40)
            for r, t in zip(scan, truth, strict=True)
            if r is not None and t is not None and world.LIDAR_RANGE[0] + 0.05 < t < world.LIDAR_RANGE[1] - 0.05
        ]
        assert len(errors) > 5000
        assert abs(float(np.mean(errors))) < 1e-3
        assert float(np.std(errors)) == pytest.approx(world.LIDAR_NOISE, rel=0.05)

    def test_rays_that_return_nothing_stay_none(self, exact: Simulation) -> None:
        exact.teleport("robot1", self.POSE)
        truth = exact.scan("robot1")
        assert None in truth
        for scan in self.scans(4, 5):
            assert [r is None for r in scan] == [t is None for t in truth]

    def test_zero_noise_is_exact(self, exact: Simulation) -> None:
        exact.teleport("robot1", self.POSE)
        assert self.scans(4, 2, noise=0.0) == [exact.scan("robot1")] * 2
        assert exact.robots[0].lidar_rng is None

    def test_noisy_ranges_are_clamped_to_the_lidars_range(self, exact: Simulation) -> None:
        """A noise larger than any range lands on range_min or range_max, never beyond."""
        rmin, rmax = world.LIDAR_RANGE
        truth = exact.arena.lidar(self.POSE)
        for offset, bound in ((-10.0, rmin), (10.0, rmax)):
            noisy = exact.arena.lidar(self.POSE, np.full(world.LIDAR_SAMPLES, offset))
            assert [r is None for r in noisy] == [t is None for t in truth]
            assert {r for r in noisy if r is not None} == {bound}
