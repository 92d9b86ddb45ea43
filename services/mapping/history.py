"""The rule by which a camera frame waits for the pose at its stamp (the world model's and the
controller's), on a `PoseHistory` of map-frame poses.

Detections are stamped when the camera saw them; the robot may turn at 1.8 rad/s, so using the
newest pose instead of the pose at the stamp would throw an item 0.1 m off per metre of range.
"""

from __future__ import annotations

from services.nav.geometry import Pose2
from services.nav.pose_history import PoseHistory

# The pose comes through its own service and may trail the camera. The pacing keeps it within the
# 0.05 s lag of the simulator, so 0.5 s covers a busy machine many times over; a frame waits no
# longer for a pose service that is down.
FRAME_WAIT = 0.5  # [sim s] a frame newer than the pose history waits this long at most
LATE_SLACK = 0.05  # [s] a frame just beyond the history's ends takes that end's pose


def frame_pose(
    history: PoseHistory, stamp: float, now: float, *, wait: float = FRAME_WAIT, late_slack: float = LATE_SLACK
) -> tuple[Pose2 | None, bool]:
    """The pose for a camera frame stamped `stamp` [s], asked at `now` [s], as (pose, waits).

    A frame newer than the history waits for its pose while younger than `wait` [s]: (None, True).
    Otherwise the pose at the stamp, else one within `late_slack` [s] of the history's ends, else
    (None, False): drop it.
    """
    pose = history.at(stamp)
    if pose is not None:
        return pose, False
    if history.newest < stamp and now - stamp < wait:
        return None, True
    return history.at(stamp, slack=late_slack), False
