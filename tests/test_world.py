"""The arena facts and the occupancy map generated from them."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from bus_schema import world
from bus_schema.world import FREE, OCCUPIED, UNKNOWN


class TestConstants:
    def test_focal_length_matches_the_report(self) -> None:
        """f = 320 / tan(FOV / 2) is about 530.5 px."""
        assert world.FOCAL_LENGTH == pytest.approx(530.47, abs=0.05)

    def test_start_poses_follow_the_fleet_size(self) -> None:
        """Start poses are at x = -3.5, spread in y, yaw 0."""
        assert world.start_pose("robot1", 1) == (-3.5, 0.0, 0.0)
        assert [world.start_pose(r, 3)[1] for r in world.robot_ids(3)] == [2.0, 0.0, -2.0]

    def test_robot_ids_refuse_bad_counts(self) -> None:
        """Only fleets of 1 to 3 robots exist."""
        with pytest.raises(ValueError, match=r"1\.\.3"):
            world.robot_ids(4)

    def test_home_zone_is_strict(self) -> None:
        """The zone's boundary is outside it."""
        assert world.in_home_zone(-3.5, 0.0)
        assert not world.in_home_zone(-3.0, 0.0)
        assert not world.in_home_zone(-3.5, 3.0)


class TestOccupancyGrid:
    grid = world.occupancy_grid()

    def test_has_the_contract_dimensions(self) -> None:
        """153 x 134 cells of 0.05 m from (-4.33, -3.37)."""
        assert (self.grid.width, self.grid.height) == (153, 134)
        assert self.grid.resolution == 0.05
        assert self.grid.origin == (-4.33, -3.37)

    def test_interior_is_free_and_walls_are_occupied(self) -> None:
        """The free interior is free away from obstacles; wall cells are occupied."""
        assert self.grid.is_free(-3.5, 0.0)
        assert self.grid.is_free(2.9, 2.9)
        for x, y in [(-4.05, 0.0), (3.05, 0.0), (0.0, 3.05), (0.0, -3.05)]:
            row, col = self.grid.cell_of(x, y)
            assert self.grid.data[row, col] == OCCUPIED

    def test_obstacles_are_occupied_and_removable(self) -> None:
        """Obstacle centres are occupied, and free without obstacles."""
        open_grid = world.occupancy_grid(with_obstacles=False)
        for x, y in [(-1, 1), (1, -1), (1, 1), (-1, -1)]:
            row, col = self.grid.cell_of(x, y)
            assert self.grid.data[row, col] == OCCUPIED
            assert open_grid.is_free(x, y)

    def test_rotated_cube_reaches_its_corners(self) -> None:
        """The 45-degree cube's corner lies 0.25 * sqrt(2) from its centre along x."""
        reach = 0.25 * math.sqrt(2)
        assert not self.grid.is_free(-1 + reach - 0.03, 1.0)
        assert self.grid.is_free(-1 + reach + 0.06, 1.0)

    def test_outside_the_walls_is_unknown(self) -> None:
        """Cells beyond the outer wall faces are unknown."""
        assert self.grid.data[0, 0] == UNKNOWN
        assert self.grid.data[-1, -1] == UNKNOWN

    def test_cell_lookup_round_trips(self) -> None:
        """A cell's centre maps back to that cell."""
        for row, col in [(0, 0), (10, 20), (133, 152)]:
            assert self.grid.cell_of(*self.grid.centre_of(row, col)) == (row, col)

    def test_sdf_distance(self) -> None:
        """The distance to static geometry is the gap to the nearest face."""
        assert world.distance_to_static(0.0, 0.0) == pytest.approx(math.hypot(0.75, 0.75), abs=1e-9)
        assert world.distance_to_static(-3.5, 0.0) == pytest.approx(0.475, abs=1e-9)


class TestMapExport:
    def test_writes_a_map_server_pair(self, tmp_path: Path) -> None:
        """The PGM has the grid's size with 254 free, 0 occupied, 205 unknown, top row = high y."""
        grid = world.occupancy_grid()
        yaml = grid.write_pgm(tmp_path)
        text = yaml.read_text()
        assert "resolution: 0.05" in text and "origin: [-4.33, -3.37, 0.0]" in text
        raw = (tmp_path / "map.pgm").read_bytes()
        header = b"P5\n153 134\n255\n"
        assert raw.startswith(header)
        image = np.frombuffer(raw[len(header) :], dtype=np.uint8).reshape(134, 153)
        assert set(np.unique(image)) == {0, 205, 254}
        assert np.array_equal(image[::-1] == 254, grid.data == FREE)
