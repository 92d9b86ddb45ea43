"""Differential-drive kinematics: command clamping, exact unicycle integration, pose algebra and
the wheel-odometry model (exact, or with seeded multiplicative drift). Pure; no pybullet.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

from bus_schema import world
from bus_schema.angles import wrap

Pose = tuple[float, float, float]  # x [m], y [m], yaw [rad]


def clamp_command(linear: float, angular: float) -> tuple[float, float]:
    """Clamp to the TurtleBot3 limits, 0.26 m/s and 1.82 rad/s, as the Gazebo plugin does."""
    return (
        max(-world.MAX_LINEAR, min(world.MAX_LINEAR, linear)),
        max(-world.MAX_ANGULAR, min(world.MAX_ANGULAR, angular)),
    )


def integrate(pose: Pose, linear: float, angular: float, dt: float) -> Pose:
    """Pose after driving at constant body twist (linear [m/s], angular [rad/s]) for dt [s]."""
    x, y, yaw = pose
    dyaw = angular * dt
    if abs(dyaw) < 1e-9:
        return (x + linear * dt * math.cos(yaw), y + linear * dt * math.sin(yaw), yaw)
    radius = linear / angular
    return (
        x + radius * (math.sin(yaw + dyaw) - math.sin(yaw)),
        y - radius * (math.cos(yaw + dyaw) - math.cos(yaw)),
        wrap(yaw + dyaw),
    )


def compose(a: Pose, b: Pose) -> Pose:
    """a ∘ b: pose b expressed in frame a, returned in a's parent frame."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return (a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], wrap(a[2] + b[2]))


def relative(a: Pose, b: Pose) -> Pose:
    """a⁻¹ ∘ b: pose b expressed in frame a."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return (c * dx + s * dy, -s * dx + c * dy, wrap(b[2] - a[2]))


@dataclass
class WheelOdometry:
    """Odom-frame pose from the motion the robot actually made (wheels do not slip here).

    noise: 0 gives exact odometry (odom pose = start⁻¹ ∘ map pose). Above 0 the encoders get a
    seeded calibration error drawn once (distance scale 1 + noise * N(0, 1), a yaw bias of
    noise * N(0, 1) rad per metre, as from a wrong wheel radius and separation) and every
    step's distance and turn a further (1 + noise * N(0, 1)) jitter, so the odom frame drifts
    the way encoder odometry does.
    """

    start: Pose
    noise: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        self.pose: Pose = (0.0, 0.0, 0.0)
        self._rng = random.Random(self.seed)
        self._scale = 1.0 + self.noise * self._rng.gauss(0.0, 1.0)
        self._yaw_per_metre = self.noise * self._rng.gauss(0.0, 1.0)

    def update(self, before: Pose, after: Pose) -> Pose:
        """Account for the step from map pose `before` to `after`; returns the odom pose."""
        if self.noise <= 0.0:
            self.pose = relative(self.start, after)
            return self.pose
        step = relative(before, after)
        distance = math.hypot(step[0], step[1])
        if distance == 0.0 and step[2] == 0.0:
            return self.pose
        g = self._rng.gauss
        scale = self._scale * (1.0 + self.noise * g(0.0, 1.0))
        turn = step[2] * (1.0 + self.noise * g(0.0, 1.0)) + self._yaw_per_metre * distance
        self.pose = compose(self.pose, (step[0] * scale, step[1] * scale, turn))
        return self.pose
