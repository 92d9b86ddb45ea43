"""The fleet strategy's pure rules (services.controller.fleet_rules): sweep and look-again points
after a missed pickup, the next viewpoint on a predicted respawn, who prospects, stale shares."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bus_schema.messages import Colour, FleetState
from services.controller.fleet_rules import first_prospector, further_look, look_again, robot_number, stale_share, sweep_points
from services.controller.fleet_types import FleetParams

P = FleetParams()


def state(robot: str, task: str = "EXPLORE", holding: Colour | None = None) -> FleetState:
    return FleetState(stamp=1.0, robot_id=robot, task=task, holding=holding)


def test_sweep_goes_a_step_on_then_to_either_side() -> None:
    assert sweep_points(1.0, 2.0, 0.0, 0.1) == [
        pytest.approx((1.1, 2.0)), pytest.approx((1.0, 2.1)), pytest.approx((1.0, 1.9))
    ]  # fmt: skip


def test_look_again_backs_off_and_faces_the_item() -> None:
    """Odd looks back off straight behind; even ones further and turned."""
    bx, by, yaw = look_again(0.0, 0.0, 0.0, 1, P)
    assert (bx, by, yaw) == pytest.approx((-P.search_back_odd, 0.0, 0.0))
    bx, by, yaw = look_again(0.0, 0.0, 0.0, 0, P)
    assert math.hypot(bx, by) == pytest.approx(P.search_back_even)
    assert math.atan2(-by, -bx) == pytest.approx(yaw) and by < 0.0


def test_further_look_stays_on_the_circle_and_moves_round() -> None:
    vx, vy, yaw = further_look(0.0, 0.0, -P.view_distance, 0.0, left=1, p=P)
    assert math.hypot(vx, vy) == pytest.approx(P.view_distance, abs=0.01)
    assert math.hypot(vx + P.view_distance, vy) > 0.6
    assert yaw == pytest.approx(math.atan2(-vy, -vx))


def test_one_prospector_at_a_time_by_rank() -> None:
    assert first_prospector("robot1", [state("robot2")])
    assert not first_prospector("robot2", [state("robot1")])  # robot1 is free and ranks first
    assert first_prospector("robot2", [state("robot1", holding=Colour.RED)])
    assert not first_prospector("robot1", [state("robot3", task="PROSPECT")])
    assert robot_number("robot3") == 3


def test_stale_share_counts_only_the_zone() -> None:
    zone = np.array([1.0, 1.0, 0.0, 0.0])
    ages = np.array([100.0, 10.0, 100.0, 100.0])
    assert stale_share(zone, ages, 60.0) == pytest.approx(0.5)
    assert stale_share(np.zeros(4), ages, 60.0) == 0.0
