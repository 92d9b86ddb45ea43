"""Velocity smoothing of the navigator's command, as Nav2's velocity_smoother does it open loop.

Each control tick the command is limited per axis (linear x, angular z) to the velocity bounds,
then its change to the acceleration bound when its magnitude grows in the same direction and to
the deceleration bound otherwise (Nav2's `applyConstraints`, `scale_velocities: false`), with an
optional jerk bound on how fast that acceleration builds (it eases off ahead of the target, so
the velocity never passes it), and a deadband that zeroes
an output too small to move the wheels. Defaults: the robot's limits (bus_schema.world) and
Nav2's velocity_smoother defaults, which the TurtleBot3 bringup keeps (max_accel [2.5, 0.0, 3.2],
max_decel [-2.5, 0.0, -3.2], deadband_velocity [0.0, 0.0, 0.0], feedback OPEN_LOOP).

A stop, the command (0, 0) the navigator sends for an e-stop, a hold, an aborted or finished goal
or an imminent collision, is passed through at once and resets the state: Nav2 would smooth it
too, but here a stop must reach the wheels in the tick it is decided (the simulator's wheel
acceleration limit still brakes it physically).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from bus_schema import world


@dataclass(frozen=True)
class SmootherParams:
    enabled: bool = True
    max_linear: float = world.MAX_LINEAR  # |v| bound [m/s]
    max_angular: float = world.MAX_ANGULAR  # |w| bound [rad/s]
    max_linear_accel: float = 2.5  # [m/s^2] Nav2 max_accel[0]
    max_linear_decel: float = 2.5  # [m/s^2] magnitude of Nav2 max_decel[0]
    max_angular_accel: float = 3.2  # [rad/s^2] Nav2 max_accel[2]
    max_angular_decel: float = 3.2  # [rad/s^2] magnitude of Nav2 max_decel[2]
    max_linear_jerk: float = 0.0  # [m/s^3], 0: no jerk bound (Nav2 has none)
    max_angular_jerk: float = 0.0  # [rad/s^3], 0: no jerk bound
    linear_deadband: float = 0.0  # |v| below this is sent as 0 [m/s] (Nav2 deadband_velocity[0])
    angular_deadband: float = 0.0  # |w| below this is sent as 0 [rad/s] (Nav2 deadband_velocity[2])


@dataclass
class _Axis:
    velocity: float = 0.0  # the last output [unit/s]
    accel: float = 0.0  # the last output's change per second [unit/s^2]


def _axis_step(
    axis: _Axis, target: float, dt: float, *, vmax: float, accel: float, decel: float, jerk: float, deadband: float
) -> float:
    """One tick of one axis: the new output, `axis` updated."""
    target = min(max(target, -vmax), vmax)
    v = axis.velocity
    # Nav2: growing in magnitude without changing sign accelerates; anything else decelerates.
    bound = accel if abs(target) >= abs(v) and v * target >= 0.0 else decel
    a = min(max((target - v) / dt, -bound), bound)
    if jerk > 0.0:
        # Toward the target no faster than an acceleration that can still fall to 0 by it at this
        # jerk (a^2 / 2j of velocity left), then within jerk x dt of the last tick's acceleration.
        left = abs(target - v)
        ramp = jerk * (math.sqrt(dt * dt / 4.0 + 2.0 * left / jerk) - dt / 2.0)  # a^2/2j + a dt/2 = left
        a = min(max(a, -ramp), ramp)
        a = min(max(a, axis.accel - jerk * dt), axis.accel + jerk * dt)
        a = min(max(a, -bound), bound)
    new = v + a * dt
    if (target >= v and new > target) or (target <= v and new < target):  # the jerk bound never passes it
        new = target
    axis.accel = (new - v) / dt
    axis.velocity = new
    return 0.0 if abs(new) < deadband else new


class VelocitySmoother:
    """Open-loop smoothing of (v [m/s], w [rad/s]) commands, one call per control tick."""

    def __init__(self, params: SmootherParams | None = None) -> None:
        self.params = params or SmootherParams()
        self._linear = _Axis()
        self._angular = _Axis()

    def reset(self, linear: float = 0.0, angular: float = 0.0) -> None:
        """Take (linear, angular) as the last output, at rest in acceleration (after a stop, or when
        something after the smoother changed what was published)."""
        self._linear = _Axis(linear)
        self._angular = _Axis(angular)

    def observe(self, linear: float, angular: float) -> None:
        """What was actually published after this tick's output (a collision monitor may cut it):
        the next tick smooths from there, so a released cut ramps up instead of jumping."""
        for axis, v in ((self._linear, linear), (self._angular, angular)):
            if v != axis.velocity:
                axis.velocity, axis.accel = v, 0.0

    def step(self, linear: float, angular: float, dt: float) -> tuple[float, float]:
        """The smoothed command for a tick `dt` [s] after the previous one."""
        p = self.params
        if not p.enabled:
            self.reset(linear, angular)
            return linear, angular
        if linear == 0.0 and angular == 0.0:  # a stop goes out at once (module docstring)
            self.reset()
            return 0.0, 0.0
        if not (dt > 0.0 and math.isfinite(dt)):
            dt = 1.0 / world.NAV_CONTROL_RATE
        v = _axis_step(self._linear, linear, dt, vmax=p.max_linear, accel=p.max_linear_accel,
                       decel=p.max_linear_decel, jerk=p.max_linear_jerk, deadband=p.linear_deadband)  # fmt: skip
        w = _axis_step(self._angular, angular, dt, vmax=p.max_angular, accel=p.max_angular_accel,
                       decel=p.max_angular_decel, jerk=p.max_angular_jerk, deadband=p.angular_deadband)  # fmt: skip
        return v, w
