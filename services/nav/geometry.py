"""SE(2) helpers: poses as (x [m], y [m], yaw [rad]) tuples, composed like tf2 transforms."""

from __future__ import annotations

import math

from bus_schema.angles import wrap

# wrap is re-exported: the nav stack imports it with the pose helpers.
__all__ = ["Pose2", "between", "compose", "interpolate", "inverse", "wrap"]

Pose2 = tuple[float, float, float]


def compose(a: Pose2, b: Pose2) -> Pose2:
    """a ∘ b: the pose b, given in frame a, expressed in a's parent frame."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return (a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], wrap(a[2] + b[2]))


def inverse(a: Pose2) -> Pose2:
    """The inverse transform of a."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return (-c * a[0] - s * a[1], s * a[0] - c * a[1], wrap(-a[2]))


def between(a: Pose2, b: Pose2) -> Pose2:
    """a⁻¹ ∘ b: b expressed in a's frame (the odometry increment from a to b)."""
    return compose(inverse(a), b)


def interpolate(a: Pose2, b: Pose2, f: float) -> Pose2:
    """Linear interpolation between poses (shortest way round for yaw), f in [0, 1]."""
    return (a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), wrap(a[2] + f * wrap(b[2] - a[2])))
