"""Recent odometry poses by stamp, for looking up where the robot was when a scan was taken."""

from __future__ import annotations

import bisect
import math
from collections import deque

from services.nav.geometry import Pose2, interpolate

ODOM_BUFFER = 256  # poses kept (5 s at the simulator's 50 Hz)


class OdomBuffer:
    """Recent odom-frame poses by stamp, interpolated for stamps in between."""

    def __init__(self, size: int = ODOM_BUFFER) -> None:
        self.stamps: deque[float] = deque(maxlen=size)
        self.poses: deque[Pose2] = deque(maxlen=size)

    def add(self, stamp: float, pose: Pose2) -> None:
        if self.stamps and stamp < self.stamps[-1] - 1e-9:  # time went back: a new simulation
            self.stamps.clear()
            self.poses.clear()
        if self.stamps and abs(stamp - self.stamps[-1]) < 1e-9:
            self.poses[-1] = pose
            return
        self.stamps.append(stamp)
        self.poses.append(pose)

    @property
    def newest(self) -> float:
        return self.stamps[-1] if self.stamps else -math.inf

    def at(self, stamp: float) -> Pose2 | None:
        """Pose at `stamp` [s]; None outside the buffered span (older than kept, or not yet seen)."""
        if not self.stamps or stamp > self.stamps[-1] + 1e-9 or stamp < self.stamps[0] - 1e-9:
            return None
        stamps = list(self.stamps)
        i = bisect.bisect_left(stamps, stamp - 1e-9)
        if i < len(stamps) and abs(stamps[i] - stamp) < 1e-9:
            return self.poses[i]
        if i == 0:
            return self.poses[0]
        t0, t1 = stamps[i - 1], stamps[i]
        return interpolate(self.poses[i - 1], self.poses[i], (stamp - t0) / (t1 - t0))
