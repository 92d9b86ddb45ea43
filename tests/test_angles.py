"""The one angle wrap (bus_schema.angles) that the simulator and every service use, and its vector form."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bus_schema.angles import wrap, wrap_array


class TestWrap:
    def test_angles_inside_stay_within_rounding(self) -> None:
        """An angle already in [-pi, pi) comes back equal up to rounding."""
        for angle in (-math.pi, -3.0, -0.1, 0.0, 0.1, 1.0, 3.0, math.pi - 1e-9):
            assert wrap(angle) == pytest.approx(angle, abs=1e-12)

    def test_half_open_interval(self) -> None:
        """The interval is [-pi, pi): pi itself maps to -pi, and -pi stays."""
        assert wrap(math.pi) == -math.pi
        assert wrap(-math.pi) == -math.pi
        assert wrap(3 * math.pi) == -math.pi

    def test_whole_turns_are_removed(self) -> None:
        """Adding whole turns changes nothing but rounding."""
        assert wrap(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
        assert wrap(0.1 - 4 * math.pi) == pytest.approx(0.1)
        assert wrap(-0.1 + 6 * math.pi) == pytest.approx(-0.1)

    def test_result_always_in_range(self) -> None:
        """Any finite angle lands in [-pi, pi)."""
        for k in range(-2000, 2000):
            out = wrap(k * 0.01234567)
            assert -math.pi <= out < math.pi

    def test_every_package_uses_the_same_function(self) -> None:
        """The simulator, the nav stack, the controller and random goal share one wrap."""
        from services.controller import geometry as controller_geometry  # noqa: PLC0415
        from services.nav import geometry as nav_geometry  # noqa: PLC0415
        from services.random_goal import goal  # noqa: PLC0415
        from simulator import kinematics  # noqa: PLC0415

        for module in (controller_geometry, nav_geometry, goal, kinematics):
            assert module.wrap is wrap


class TestWrapArray:
    def test_equals_wrap_bit_for_bit(self) -> None:
        """Each element of the vector form equals `wrap` of it exactly, pi and -pi included."""
        angles = np.concatenate([np.linspace(-20.0, 20.0, 4001), [math.pi, -math.pi, 3 * math.pi, 0.0]])
        out = wrap_array(angles)
        assert out.dtype == np.float64
        assert [float(v) for v in out] == [wrap(float(a)) for a in angles]


class TestItemBearing:
    def test_bearing_past_pi_is_wrapped_and_the_position_is_unchanged(self) -> None:
        """A robot facing about pi sees an item to its left: the bearing comes back in [-pi, pi),
        and the position is the one of the unwrapped bearing."""
        from services.controller.geometry import item_map_position  # noqa: PLC0415

        yaw = math.pi - 0.01
        x, y, bearing = item_map_position(0.0, 0.0, yaw, 200.0, 1.0, f=500.0)
        raw = math.atan2(200.0, 500.0) + yaw
        assert raw > math.pi
        assert -math.pi <= bearing < math.pi
        assert bearing == pytest.approx(raw - 2 * math.pi)
        assert (x, y) == (math.cos(raw), math.sin(raw))
