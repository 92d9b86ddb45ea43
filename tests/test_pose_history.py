"""The world model's pose history: a stamp it holds gives back that very sample, so a reader of
the 10 Hz poses and one of the 50 Hz poses find the same pose at a camera frame's stamp."""

from __future__ import annotations

import random

from services.mapping.history import PoseHistory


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
