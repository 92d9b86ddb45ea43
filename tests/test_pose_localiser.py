"""Localiser units: likelihood field, scan registration and drift tracking on synthetic scans
raycast on the arena grid; the odometry buffer."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bus_schema import world
from services.nav.geometry import Pose2, compose, wrap
from services.nav.localiser import LikelihoodField, Localiser
from services.nav.raycast import raycast, scan_angles

GRID = world.occupancy_grid()
ANGLES = scan_angles()


def scan_at(pose: Pose2, blocked: np.ndarray | None = None, step: float = 0.0125) -> np.ndarray:
    lidar = compose(pose, (world.LIDAR_POSITION[0], world.LIDAR_POSITION[1], 0.0))
    ranges = raycast(GRID, lidar, ANGLES, blocked=blocked, step=step)
    return np.where(ranges < world.LIDAR_RANGE[1], ranges, np.nan)


def error(a: Pose2, b: Pose2) -> tuple[float, float]:
    return math.hypot(a[0] - b[0], a[1] - b[1]), abs(wrap(a[2] - b[2]))


class TestLikelihoodField:
    def test_is_zero_on_walls_positive_inside_and_points_away_from_them(self) -> None:
        """The field vanishes near the home wall's boundary cells and grows with the distance from it."""
        field = LikelihoodField(GRID)
        pts = np.array([[-3.955, 0.0], [-3.5, 0.0], [-3.0, 0.0]])
        d, gx, _, on = field.sample(pts)
        assert on.all()
        assert abs(d[0]) < 0.03
        assert d[1] == pytest.approx(0.455, abs=0.03) and d[2] > d[1]
        assert gx[1] > 0.9


class TestRegistration:
    @pytest.mark.parametrize("truth", [(-3.5, 0.0, 0.0), (0.0, 0.0, 1.0), (2.0, 2.0, -2.5), (-1.0, 0.0, 0.3)])
    def test_recovers_an_offset_start(self, truth: Pose2) -> None:
        """Starting 10 cm and 3 degrees off, a few scans bring the estimate within 3 cm and 1 degree."""
        start = (truth[0] + 0.07, truth[1] - 0.07, truth[2] + math.radians(3))
        loc = Localiser(GRID, start)  # odom = identity here, so map -> odom is the estimate
        ranges = scan_at(truth)
        for _ in range(4):
            result = loc.update((0.0, 0.0, 0.0), ranges, ANGLES, 0.12, 3.5)
            assert result.accepted, result.reason
        pos, yaw = error(loc.map_pose((0.0, 0.0, 0.0)), truth)
        assert pos < 0.03 and yaw < math.radians(1)

    def test_ignores_an_unmapped_robot_in_view(self) -> None:
        """A robot-sized box 0.6 m ahead (not on the map) does not drag the estimate."""
        truth = (-2.0, 0.5, 0.0)
        blocked = np.asarray(GRID.data != 0).copy()
        r, c = GRID.cell_of(-1.4, 0.5)
        blocked[r - 3 : r + 3, c - 3 : c + 3] = True
        loc = Localiser(GRID, truth)
        for _ in range(4):
            loc.update((0.0, 0.0, 0.0), scan_at(truth, blocked), ANGLES, 0.12, 3.5)
        pos, yaw = error(loc.map_pose((0.0, 0.0, 0.0)), truth)
        assert pos < 0.03 and yaw < math.radians(1)

    def test_refuses_a_scan_with_too_few_returns(self) -> None:
        """A scan with almost no returns leaves the estimate on odometry."""
        loc = Localiser(GRID, (-3.5, 0.0, 0.0))
        ranges = np.full(len(ANGLES), np.nan)
        ranges[:10] = 1.0
        result = loc.update((0.1, 0.0, 0.0), ranges, ANGLES, 0.12, 3.5)
        assert not result.accepted
        assert loc.map_pose((0.1, 0.0, 0.0)) == pytest.approx((-3.4, 0.0, 0.0))

    def test_refuses_a_scan_that_does_not_match_the_map(self) -> None:
        """Returns from a wholly different place are refused rather than followed."""
        loc = Localiser(GRID, (-3.5, 0.0, 0.0))
        result = loc.update((0.0, 0.0, 0.0), scan_at((1.8, -2.2, 2.0)), ANGLES, 0.12, 3.5)
        assert not result.accepted
        assert error(loc.map_pose((0.0, 0.0, 0.0)), (-3.5, 0.0, 0.0))[0] < 0.05


class TestDriftTracking:
    def test_keeps_the_error_bound_over_a_long_drifting_drive(self) -> None:
        """300 s of driving with 5 % odometry drift: the estimate stays within 5 cm and 3 degrees
        while odometry alone ends far off."""
        rng = np.random.default_rng(7)
        truth: Pose2 = (-3.5, 0.0, 0.0)
        odom: Pose2 = (0.0, 0.0, 0.0)
        loc = Localiser(GRID, truth)
        worst = (0.0, 0.0)
        for k in range(1500):  # 5 Hz scans for 300 s
            step = (0.26 * 0.2, 0.0, 0.2 * 0.8 * math.sin(k * 0.013))
            nxt = compose(truth, step)
            if world.distance_to_static(nxt[0], nxt[1]) < 0.35:
                step = (0.0, 0.0, 0.3)
                nxt = compose(truth, step)
            truth = nxt
            turn = step[2] * (1 + 0.05 * rng.normal()) + 0.01 * rng.normal() * step[0]
            noisy = (step[0] * (1 + 0.05 * rng.normal()), 0.0, turn)
            odom = compose(odom, noisy)
            if k % 2 == 0:  # every other scan (2.5 Hz) keeps the test quick and the localiser on its toes
                loc.update(odom, scan_at(truth, step=0.025), ANGLES, 0.12, 3.5)
            pos, yaw = error(loc.map_pose(odom), truth)
            worst = (max(worst[0], pos), max(worst[1], yaw))
        drift = error(compose((-3.5, 0.0, 0.0), odom), truth)
        assert worst[0] < 0.05 and worst[1] < math.radians(3), worst
        assert drift[0] > 0.2
        assert loc.localised

