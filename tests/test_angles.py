"""The one angle wrap (bus_schema.angles) that the simulator and every service use, its vector
form, and that no other module wraps an angle itself."""

from __future__ import annotations

import math
import re
import subprocess
from pathlib import Path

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

    def test_boundaries_next_to_pi(self) -> None:
        """The floats next to +-pi land inside [-pi, pi) and stay the same direction (within an ulp
        of a whole turn away); the one just below -pi, which the arithmetic rounds to pi, and the
        one just below pi, whose sum with pi rounds to a whole turn, both come back as -pi."""
        for angle in (
            math.nextafter(math.pi, 0.0), math.nextafter(math.pi, 4.0), math.nextafter(-math.pi, 0.0),
            math.nextafter(-math.pi, -4.0), -math.pi - 1e-15, math.pi + 1e-15, math.pi - 1e-15,
        ):  # fmt: skip
            out = wrap(angle)
            assert -math.pi <= out < math.pi, angle
            turns = (out - angle) / (2 * math.pi)
            assert abs(turns - round(turns)) < 1e-15, angle
        assert wrap(math.nextafter(-math.pi, -4.0)) == -math.pi
        assert wrap(math.nextafter(math.pi, 0.0)) == -math.pi

    def test_large_multiples_of_a_turn(self) -> None:
        """Many whole turns are removed up to the rounding of the turns themselves, and an odd
        multiple of pi lands next to +-pi (the multiple itself is rounded)."""
        for turns in (10, 1000, -1000, 10**6, -(10**6)):
            assert wrap(0.1 + turns * 2 * math.pi) == pytest.approx(0.1, abs=1e-6)
            assert wrap(turns * 2 * math.pi) == pytest.approx(0.0, abs=1e-6)
            assert -math.pi <= wrap((2 * turns + 1) * math.pi) < math.pi
        assert abs(abs(wrap(101 * math.pi)) - math.pi) < 1e-12
        for angle in (1e17, -1e17, 1e300):
            assert -math.pi <= wrap(angle) < math.pi

    def test_nan_and_infinity_give_nan(self) -> None:
        """NaN propagates, and an infinite angle has no direction: both give NaN, no exception."""
        for angle in (math.nan, math.inf, -math.inf):
            assert math.isnan(wrap(angle))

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

    def test_boundaries_and_large_angles_equal_wrap(self) -> None:
        """Next to +-pi and at many whole turns the vector form still equals `wrap` exactly."""
        angles = np.array([
            math.nextafter(math.pi, 0.0), math.nextafter(math.pi, 4.0), math.nextafter(-math.pi, 0.0),
            math.nextafter(-math.pi, -4.0), 0.1 + 1e6 * 2 * math.pi, 101 * math.pi, 1e17, -1e300,
        ])  # fmt: skip
        out = wrap_array(angles)
        assert [float(v) for v in out] == [wrap(float(a)) for a in angles]
        assert ((out >= -math.pi) & (out < math.pi)).all()

    def test_nan_gives_nan(self) -> None:
        """NaN elements stay NaN and leave their neighbours alone."""
        out = wrap_array(np.array([math.nan, 1.0, math.nan]))
        assert math.isnan(out[0]) and math.isnan(out[2]) and out[1] == wrap(1.0)

    def test_infinity_gives_nan_with_numpy_warning(self) -> None:
        """An infinite element gives NaN, with numpy's invalid-value warning (as np.remainder)."""
        with pytest.warns(RuntimeWarning, match="invalid value"):
            out = wrap_array(np.array([math.inf, -math.inf]))
        assert np.isnan(out).all()


ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("bus_schema", "services", "simulator", "deploy", "benchmarks")
HOME = "bus_schema/angles.py"
# A turn spelt out: 2 * pi, 2.0 * math.pi, np.pi * 2, math.tau or the wrap's own TWO_PI.
TURN = r"(?:2(?:\.0*)?\s*\*\s*(?:math\.|np\.|numpy\.)?pi\b|(?:math\.|np\.|numpy\.)?pi\s*\*\s*2\b|\btau\b|\bTWO_PI\b)"
# A wrap by hand: math.remainder / math.fmod / np.remainder / np.mod / np.fmod of a turn, or `% turn`.
WRAP = re.compile(
    rf"(?:\b(?:math|np|numpy)\.(?:remainder|fmod|mod)\s*\(.*{TURN}|%\s*\(?\s*{TURN})"
)


def tracked_sources() -> list[Path]:
    """The Python files git tracks under SOURCES (a file not yet committed is nobody's copy yet)."""
    listed = subprocess.run(
        ["git", "ls-files", "--", *(f"{part}/*.py" for part in SOURCES)],
        cwd=ROOT, capture_output=True, text=True, check=True,
    ).stdout.split()  # fmt: skip
    paths = [ROOT / name for name in listed if (ROOT / name).exists()]
    assert paths
    return paths


class TestOneCopy:
    def test_the_pattern_finds_hand_written_wraps(self) -> None:
        """The copy detector knows the spellings a wrap has had in this tree, and not a plain turn."""
        for line in (
            "d = math.remainder(a - b, 2 * math.pi)",
            "yaw = math.remainder(yaw, math.tau)",
            "return (a + math.pi) % (2 * math.pi) - math.pi",
            "return (a + math.pi) % TWO_PI - math.pi",
            "th = np.mod(th + math.pi, 2 * math.pi) - math.pi",
            "out = np.remainder(a + np.pi, 2.0 * np.pi) - np.pi",
        ):
            assert WRAP.search(line), line
        for line in ("step = 2 * math.pi / 360", "if i % 2 == 0:", "angle_min: float = Field(ge=-2 * math.pi)"):
            assert not WRAP.search(line), line

    def test_no_other_module_wraps_angles_itself(self) -> None:
        """Only bus_schema/angles.py wraps an angle with remainder, fmod, mod or `%` of a turn;
        every other module imports `wrap` or `wrap_array` from it."""
        copies = [
            f"{path.relative_to(ROOT)}:{n}: {line.strip()}"
            for path in tracked_sources()
            if path.relative_to(ROOT).as_posix() != HOME
            for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1)
            if WRAP.search(line.split("#", 1)[0])
        ]
        assert not copies, "wrap with bus_schema.angles instead:\n" + "\n".join(copies)

    def test_the_home_is_the_one_the_pattern_finds(self) -> None:
        """The detector finds the wrap in its home, so a changed spelling there cannot blind it."""
        assert any(WRAP.search(line) for line in (ROOT / HOME).read_text(encoding="utf-8").splitlines())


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
