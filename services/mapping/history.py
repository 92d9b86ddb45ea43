"""A short pose history per robot, interpolated at a sensor's stamp (tf2's lookup at time t), and
the rule by which a camera frame waits for the pose at its stamp.

Detections are stamped when the camera saw them; the robot may turn at 1.8 rad/s, so using the
newest pose instead of the pose at the stamp would throw an item 0.1 m off per metre of range.
"""

from __future__ import annotations

import bisect
import math
from collections import deque


class PoseHistory:
    """(stamp [s], x [m], y [m], yaw [rad]) samples, oldest first, kept for `keep` seconds."""

    def __init__(self, keep: float = 3.0) -> None:
        self.keep = keep
        self.stamps: deque[float] = deque()
        self.poses: deque[tuple[float, float, float]] = deque()

    def add(self, stamp: float, x: float, y: float, yaw: float) -> None:
        if self.stamps and stamp <= self.stamps[-1]:
            if stamp == self.stamps[-1]:
                self.poses[-1] = (x, y, yaw)
            return
        self.stamps.append(stamp)
        self.poses.append((x, y, yaw))
        while self.stamps and self.stamps[0] < stamp - self.keep:
            self.stamps.popleft()
            self.poses.popleft()

    @property
    def newest(self) -> float:
        return self.stamps[-1] if self.stamps else -math.inf

    def latest(self) -> tuple[float, float, float] | None:
        return self.poses[-1] if self.poses else None

    def at(self, stamp: float, slack: float = 0.05) -> tuple[float, float, float] | None:
        """The pose at `stamp`, interpolated; None when the history does not cover it (allowing
        `slack` [s] of extrapolation-free clamping at either end)."""
        if not self.stamps or stamp < self.stamps[0] - slack or stamp > self.stamps[-1] + slack:
            return None
        i = bisect.bisect_left(self.stamps, stamp)
        if i < len(self.stamps) and self.stamps[i] == stamp:
            return self.poses[i]  # the sample itself (interpolating from a neighbour may round it off)
        if i <= 0:
            return self.poses[0]
        if i >= len(self.stamps):
            return self.poses[-1]
        t0, t1 = self.stamps[i - 1], self.stamps[i]
        (x0, y0, a0), (x1, y1, a1) = self.poses[i - 1], self.poses[i]
        u = 0.0 if t1 <= t0 else (stamp - t0) / (t1 - t0)
        da = math.remainder(a1 - a0, 2 * math.pi)
        return x0 + u * (x1 - x0), y0 + u * (y1 - y0), math.remainder(a0 + u * da, 2 * math.pi)


def frame_pose(
    history: PoseHistory, stamp: float, now: float, *, wait: float, late_slack: float = 0.0
) -> tuple[tuple[float, float, float] | None, bool]:
    """The pose for a camera frame stamped `stamp` [s], asked at `now` [s], as (pose, waits).

    The pose comes through its own service and may trail the camera, so a frame newer than the
    history waits for it while younger than `wait` [s]: (None, True). Otherwise the pose at the
    stamp, else one within `late_slack` [s] of the history's ends, else (None, False): drop it.
    """
    pose = history.at(stamp, slack=0.0)
    if pose is not None:
        return pose, False
    if history.newest < stamp and now - stamp < wait:
        return None, True
    return history.at(stamp, slack=late_slack), False
