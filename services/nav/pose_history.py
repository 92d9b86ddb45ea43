"""A short history of a robot's poses by stamp, interpolated at a sensor's stamp (tf2's lookup at
time t): the pose service and the nav planner keep odom-frame poses in it, the world model and
the controller map-frame ones.

One rule for samples out of order: a stamp within EPS of the newest replaces it, and a stamp
older than the newest means time went back (a new simulation), so the history restarts there.
"""

from __future__ import annotations

import bisect
import math
from collections import deque

from services.nav.geometry import Pose2, interpolate

KEEP = 5.0  # [s] of poses kept: 250 odometry samples at the simulator's 50 Hz
EPS = 1e-9  # [s] stamps this close are the same instant


class PoseHistory:
    """(stamp [s], pose (x [m], y [m], yaw [rad])) samples, oldest first, the last `keep` seconds."""

    def __init__(self, keep: float = KEEP) -> None:
        self.keep = keep
        self.stamps: deque[float] = deque()
        self.poses: deque[Pose2] = deque()

    def add(self, stamp: float, pose: Pose2) -> None:
        if self.stamps and stamp < self.stamps[-1] - EPS:  # time went back: a new simulation
            self.stamps.clear()
            self.poses.clear()
        if self.stamps and abs(stamp - self.stamps[-1]) < EPS:
            self.poses[-1] = pose
            return
        self.stamps.append(stamp)
        self.poses.append(pose)
        while self.stamps[0] < stamp - self.keep:
            self.stamps.popleft()
            self.poses.popleft()

    @property
    def newest(self) -> float:
        return self.stamps[-1] if self.stamps else -math.inf

    def latest(self) -> Pose2 | None:
        return self.poses[-1] if self.poses else None

    def at(self, stamp: float, slack: float = 0.0) -> Pose2 | None:
        """The pose at `stamp` [s]: a held sample itself (interpolating from a neighbour may round
        it off), else interpolated between the two around it (the shorter way round for yaw). None
        when the history does not cover the stamp; within `slack` [s] beyond either end it gives
        that end's pose (no extrapolation)."""
        if not self.stamps or stamp < self.stamps[0] - slack - EPS or stamp > self.stamps[-1] + slack + EPS:
            return None
        i = bisect.bisect_left(self.stamps, stamp - EPS)
        if i < len(self.stamps) and abs(self.stamps[i] - stamp) < EPS:
            return self.poses[i]
        if i <= 0:
            return self.poses[0]
        if i >= len(self.stamps):
            return self.poses[-1]
        t0, t1 = self.stamps[i - 1], self.stamps[i]
        return interpolate(self.poses[i - 1], self.poses[i], (stamp - t0) / (t1 - t0))
