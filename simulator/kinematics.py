"""Differential-drive kinematics: command clamping, the wheel acceleration limit, exact unicycle
integration, pose algebra and the wheel-odometry model (exact, or with seeded multiplicative
drift). Pure; no pybullet.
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


def wheel_speeds(linear: float, angular: float) -> tuple[float, float]:
    """Rim speeds [m/s] of the left and right wheels for a body twist (linear [m/s], angular [rad/s])."""
    half = world.WHEEL_SEPARATION / 2
    return linear - angular * half, linear + angular * half


def body_twist(left: float, right: float) -> tuple[float, float]:
    """Body twist (linear [m/s], angular [rad/s]) of the wheels' rim speeds [m/s]."""
    return (left + right) / 2, (right - left) / world.WHEEL_SEPARATION


@dataclass
class WheelDrive:
    """The wheels' rim speeds under gazebo_ros_diff_drive's acceleration limit: each update, each
    wheel's speed moves toward the commanded one by at most `accel * dt`, so the body twist lags
    a step in the command. The plugin applies `max_wheel_acceleration` to the rim speed (joint
    rate times wheel radius), so accel is in m/s² at the rim; 0 means unlimited (the command is
    reached at once). The plugin's 0.01 m/s snap to the target is left out: the limit alone.

    left, right: current rim speeds [m/s]. `hold` replaces them when the body could not move as
    they say (a step cut short by a contact, not a slide along it): wheels that grip turn only as
    fast as the body moves.
    """

    accel: float = 0.0  # [m/s²] at the rim; 0 = unlimited
    left: float = 0.0  # [m/s]
    right: float = 0.0  # [m/s]

    def update(self, linear: float, angular: float, dt: float) -> tuple[float, float]:
        """Move toward the commanded body twist for dt [s]; returns the twist the wheels give."""
        target_left, target_right = wheel_speeds(linear, angular)
        if self.accel <= 0.0:
            self.left, self.right = target_left, target_right
            return linear, angular
        step = self.accel * dt
        self.left, self.right = _toward(self.left, target_left, step), _toward(self.right, target_right, step)
        if self.left == target_left and self.right == target_right:
            return linear, angular  # exactly the command, not its round trip through the wheels
        return body_twist(self.left, self.right)

    def hold(self, linear: float, angular: float) -> None:
        """The body moved at this twist instead: the wheels turn at its speeds."""
        self.left, self.right = wheel_speeds(linear, angular)


def _toward(speed: float, target: float, step: float) -> float:
    """`speed` moved toward `target` by at most `step` (landing on it exactly when within reach)."""
    if abs(target - speed) <= step:
        return target
    return speed + step if target > speed else speed - step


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
