"""The mapping library's pose history: a stamp it holds gives back that very sample, so a reader
of the 10 Hz poses and one of the 50 Hz poses find the same pose at a camera frame's stamp; and
the rule by which a camera frame waits for the pose at its stamp."""

from __future__ import annotations

import random

from services.mapping.history import PoseHistory, frame_pose


def test_a_held_stamp_gives_back_its_sample_exactly() -> None:
    sparse, dense = PoseHistory(), PoseHistory()
    rng = random.Random(1)  # arbitrary coordinates: x0 + (x1 - x0) is not always x1 in floating point
    samples = [(round(0.02 * k, 9), rng.uniform(-9, 9), rng.uniform(-9, 9), rng.uniform(-3, 3)) for k in range(40)]
    for stamp, x, y, yaw in samples:
        dense.add(stamp, x, y, yaw)
        if round(stamp * 10, 6).is_integer():
            sparse.add(stamp, x, y, yaw)
    for stamp, x, y, yaw in samples:
        if round(stamp * 10, 6).is_integer():
            assert sparse.at(stamp, slack=0.0) == dense.at(stamp, slack=0.0) == (x, y, yaw)


def test_between_samples_it_interpolates() -> None:
    history = PoseHistory()
    history.add(1.0, 0.0, 0.0, 0.0)
    history.add(1.1, 1.0, 2.0, 0.2)
    x, y, yaw = history.at(1.05, slack=0.0) or (None, None, None)
    assert (x, y) == (0.5, 1.0) and abs(yaw - 0.1) < 1e-12
    assert history.at(1.2, slack=0.05) is None


class TestFramePose:
    @staticmethod
    def history() -> PoseHistory:
        history = PoseHistory()
        history.add(1.0, 0.0, 0.0, 0.0)
        history.add(1.1, 1.0, 0.0, 0.0)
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
        assert frame_pose(self.history(), 1.13, 1.5, wait=0.3) == (None, False)
