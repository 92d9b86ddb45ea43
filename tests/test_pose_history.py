"""The one pose history (services.nav.pose_history) of the pose service, the nav planner, the world
model and the controller: a stamp it holds gives back that very sample, so a reader of the 10 Hz
poses and one of the 50 Hz poses find the same pose at a camera frame's stamp; its one rule for
samples out of order; and the rule by which a camera frame waits for the pose at its stamp."""

from __future__ import annotations

import math
import random

import pytest

from services.mapping.history import FRAME_WAIT, frame_pose
from services.nav.pose_history import PoseHistory


def test_a_held_stamp_gives_back_its_sample_exactly() -> None:
    sparse, dense = PoseHistory(), PoseHistory()
    rng = random.Random(1)  # arbitrary coordinates: x0 + (x1 - x0) is not always x1 in floating point
    samples = [(round(0.02 * k, 9), rng.uniform(-9, 9), rng.uniform(-9, 9), rng.uniform(-3, 3)) for k in range(40)]
    for stamp, x, y, yaw in samples:
        dense.add(stamp, (x, y, yaw))
        if round(stamp * 10, 6).is_integer():
            sparse.add(stamp, (x, y, yaw))
    for stamp, x, y, yaw in samples:
        if round(stamp * 10, 6).is_integer():
            assert sparse.at(stamp, slack=0.0) == dense.at(stamp, slack=0.0) == (x, y, yaw)


def test_between_samples_it_interpolates() -> None:
    history = PoseHistory()
    history.add(1.0, (0.0, 0.0, 0.0))
    history.add(1.1, (1.0, 2.0, 0.2))
    x, y, yaw = history.at(1.05, slack=0.0) or (None, None, None)
    assert (x, y) == (0.5, 1.0) and abs(yaw - 0.1) < 1e-12
    assert history.at(1.2, slack=0.05) is None


def test_headings_across_pi_interpolate_the_short_way() -> None:
    """Between 3.1 and -3.1 rad the heading passes pi, not 0."""
    history = PoseHistory()
    history.add(1.0, (0.0, 0.0, 3.1))
    history.add(1.1, (0.1, 0.0, -3.1))
    x, _, yaw = history.at(1.05) or (0.0, 0.0, 0.0)
    assert x == pytest.approx(0.05)
    assert abs(abs(yaw) - math.pi) < 0.01
    assert history.at(2.0) is None


def test_stamps_outside_the_history_are_unknown_and_old_ones_are_dropped() -> None:
    """Only the last `keep` seconds are held; a stamp not yet seen is unknown."""
    history = PoseHistory(keep=0.07)
    for i in range(6):
        history.add(i * 0.02, (i * 0.01, 0.0, i * 0.1))
    assert history.at(0.1) == pytest.approx((0.05, 0.0, 0.5))
    assert history.at(0.09) == pytest.approx((0.045, 0.0, 0.45))
    assert list(history.stamps) == pytest.approx([0.04, 0.06, 0.08, 0.1])
    assert history.at(0.02) is None  # older than kept
    assert history.at(0.12) is None  # not seen yet
    assert history.at(0.12, slack=0.05) == (0.05, 0.0, 0.5)  # within slack: the end itself


def test_the_same_stamp_replaces_and_an_older_one_restarts() -> None:
    """The one rule for samples out of order: a stamp equal to the newest replaces its pose, and
    one older than the newest means time went back (a new simulation): the history restarts."""
    history = PoseHistory()
    history.add(5.0, (1.0, 0.0, 0.0))
    history.add(5.0, (2.0, 0.0, 0.0))
    assert history.at(5.0) == (2.0, 0.0, 0.0) and len(history.stamps) == 1
    history.add(0.0, (0.0, 0.0, 0.0))
    assert history.at(5.0) is None and history.at(0.0) == (0.0, 0.0, 0.0)
    assert history.newest == 0.0 and history.latest() == (0.0, 0.0, 0.0)


def test_the_world_model_and_the_controller_wait_as_long() -> None:
    """Both readers of camera frames wait the one FRAME_WAIT for a frame's pose by default."""
    from services.controller.fleet_types import FleetParams  # noqa: PLC0415
    from services.world_model.params import ServiceParams  # noqa: PLC0415

    assert ServiceParams().pose_wait == FleetParams().frame_wait == FRAME_WAIT


class TestFramePose:
    @staticmethod
    def history() -> PoseHistory:
        history = PoseHistory()
        history.add(1.0, (0.0, 0.0, 0.0))
        history.add(1.1, (1.0, 0.0, 0.0))
        return history

    def test_a_covered_stamp_gets_its_pose(self) -> None:
        """A frame inside the history gets the pose at its stamp and does not wait."""
        assert frame_pose(self.history(), 1.1, 1.2, wait=0.3) == ((1.0, 0.0, 0.0), False)

    def test_a_frame_ahead_of_the_history_waits_while_young(self) -> None:
        """A frame newer than the newest pose waits until it is `wait` old, then is dropped."""
        assert frame_pose(self.history(), 1.2, 1.4, wait=0.3) == (None, True)
        assert frame_pose(self.history(), 1.2, 1.5, wait=0.3) == (None, False)

    def test_late_slack_takes_the_nearest_end(self) -> None:
        """A frame that may no longer wait takes the end pose within `late_slack`, else none."""
        assert frame_pose(self.history(), 1.13, 1.5, wait=0.3, late_slack=0.05) == ((1.0, 0.0, 0.0), False)
        assert frame_pose(self.history(), 0.9, 1.5, wait=0.3, late_slack=0.05) == (None, False)
        assert frame_pose(self.history(), 1.13, 1.5, wait=0.3, late_slack=0.0) == (None, False)
