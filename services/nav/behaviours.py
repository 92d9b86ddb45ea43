"""The nav planner's behaviours, as Nav2's behavior_server plugins: spin, back up, drive on heading,
wait and clear the costmap, each stepped once per control tick (pose and sim time in, a twist and
RUNNING / SUCCESS / FAILURE out).

The motions keep the collision checks of Nav2's (`simulate_ahead_time`): before and while it moves,
a back-up checks the straight stretch left behind the body, a drive-on-heading the one ahead, a spin
the sweep of the body (`CollisionChecker.rotation_free`); a blocked motion stops and FAILS, as does
one that outlasts its time allowance. Parameter defaults are Nav2's (nav2_behaviors, and the
values of its default behaviour tree).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from enum import Enum

import numpy as np

from services.nav.controller import CollisionChecker, Command, ControllerParams, rotate_command
from services.nav.costmap import Costmap
from services.nav.geometry import Pose2, wrap

CHECK_STEP = 0.02  # spacing of the poses a straight motion checks [m]
CHECK_MARGIN = 0.025  # a straight motion checks this much beyond what it has left to drive [m]
SPIN_TOLERANCE = 0.05  # a spin is done within this of its angle [rad]


class Status(Enum):
    RUNNING = "RUNNING"
    SUCCESS = "SUCCESS"
    FAILURE = "FAILURE"


@dataclass(frozen=True)
class Outcome:
    status: Status
    command: Command
    detail: str = ""  # why it failed, or what it did
    timed_out: bool = False  # failed by outlasting its time allowance


@dataclass
class Context:
    """What every behaviour acts on: the live costmap and the collision check over it and the scan."""

    costmap: Costmap
    checker: CollisionChecker
    controller: ControllerParams


_STOP = Command(0.0, 0.0)


class Behaviour(ABC):
    """One run of a behaviour: `start` once, then `step` each control tick until it is not RUNNING."""

    name = ""

    def __init__(self) -> None:
        self.started = 0.0  # [s]
        self.origin: Pose2 = (0.0, 0.0, 0.0)

    def start(self, ctx: Context, now: float, pose: Pose2) -> None:
        self.started, self.origin = now, pose

    @abstractmethod
    def step(self, ctx: Context, now: float, pose: Pose2) -> Outcome: ...


class Spin(Behaviour):
    """Rotate in place by `angle` [rad] (counter-clockwise positive), Nav2's Spin. With `either_way`
    (the navigation tree's spin) it turns the other way when the sweep of `angle` is blocked."""

    name = "spin"

    def __init__(self, angle: float = 1.57, time_allowance: float = 10.0, *, either_way: bool = False) -> None:
        super().__init__()
        self.angle = angle  # [rad]
        self.time_allowance = time_allowance  # [s]
        self.either_way = either_way
        self.turned = 0.0  # [rad], unwrapped
        self._yaw = 0.0
        self._blocked_at_start = False

    def start(self, ctx: Context, now: float, pose: Pose2) -> None:
        super().start(ctx, now, pose)
        self.turned, self._yaw = 0.0, pose[2]
        sweep = math.copysign(min(abs(self.angle), 2 * math.pi), self.angle)
        free = ctx.checker.rotation_free(pose, sweep)
        if not free and self.either_way:
            self.angle, sweep = -self.angle, -sweep
            free = ctx.checker.rotation_free(pose, sweep)
        self._blocked_at_start = not free

    def step(self, ctx: Context, now: float, pose: Pose2) -> Outcome:
        if self._blocked_at_start:
            return Outcome(Status.FAILURE, _STOP, f"spin of {self.angle:.2f} rad blocked: the body's sweep touches an obstacle")
        self.turned += wrap(pose[2] - self._yaw)
        self._yaw = pose[2]
        left = self.angle - self.turned
        if abs(left) < SPIN_TOLERANCE:
            return Outcome(Status.SUCCESS, _STOP, f"turned {self.turned:.2f} rad")
        if now - self.started > self.time_allowance:
            detail = f"spin not done within its time allowance {self.time_allowance:g} s"
            return Outcome(Status.FAILURE, _STOP, detail, timed_out=True)
        # rotate_command aims at a heading: one less than half a turn away keeps the direction.
        step = math.copysign(min(abs(left), 3.0), left)
        cmd = rotate_command(pose, pose[2] + step, ctx.controller, ctx.checker)
        if cmd.blocked:
            return Outcome(Status.FAILURE, _STOP, f"spin blocked after {self.turned:.2f} of {self.angle:.2f} rad")
        return Outcome(Status.RUNNING, cmd)


class DriveOnHeading(Behaviour):
    """Drive straight ahead by `distance` [m] at `speed` [m/s], Nav2's DriveOnHeading."""

    name = "drive_on_heading"
    direction = 1.0  # +1 ahead, -1 backwards

    def __init__(self, distance: float = 0.15, speed: float = 0.025, time_allowance: float = 10.0) -> None:
        super().__init__()
        self.distance = distance  # [m]
        self.speed = speed  # [m/s]
        self.time_allowance = time_allowance  # [s]

    def moved(self, pose: Pose2) -> float:
        """How far the robot has come along its heading at the start [m]."""
        dx, dy = pose[0] - self.origin[0], pose[1] - self.origin[1]
        return self.direction * (dx * math.cos(self.origin[2]) + dy * math.sin(self.origin[2]))

    def free(self, ctx: Context, pose: Pose2, length: float) -> bool:
        """Is the straight stretch of `length` [m] (plus a margin) in the direction of travel free?"""
        d = self.direction * np.linspace(CHECK_STEP, length + CHECK_MARGIN, max(2, math.ceil(length / CHECK_STEP) + 1))
        c, s = math.cos(pose[2]), math.sin(pose[2])
        poses = np.stack([pose[0] + d * c, pose[1] + d * s, np.full_like(d, pose[2])], -1)
        return not bool(ctx.checker.collides(poses).any())

    def step(self, ctx: Context, now: float, pose: Pose2) -> Outcome:
        moved = self.moved(pose)
        if moved >= self.distance - 1e-3:
            return Outcome(Status.SUCCESS, _STOP, f"{self.name}: drove {moved:.2f} m")
        if now - self.started > self.time_allowance:
            detail = f"{self.name} not done within its time allowance {self.time_allowance:g} s (drove {moved:.2f} m)"
            return Outcome(Status.FAILURE, _STOP, detail, timed_out=True)
        if not self.free(ctx, pose, self.distance - moved):
            side = "behind" if self.direction < 0 else "ahead"
            detail = f"{self.name} blocked: an obstacle {side} after {moved:.2f} of {self.distance:.2f} m"
            return Outcome(Status.FAILURE, _STOP, detail)
        return Outcome(Status.RUNNING, Command(self.direction * self.speed, 0.0))


class BackUp(DriveOnHeading):
    """Drive straight back by `distance` [m] at `speed` [m/s], Nav2's BackUp (the navigation tree's
    default: 0.30 m at 0.05 m/s)."""

    name = "backup"
    direction = -1.0


class Wait(Behaviour):
    """Stand still for `duration` [s], Nav2's Wait."""

    name = "wait"

    def __init__(self, duration: float = 5.0) -> None:
        super().__init__()
        self.duration = duration  # [s]

    def step(self, ctx: Context, now: float, pose: Pose2) -> Outcome:
        if now - self.started >= self.duration - 1e-9:
            return Outcome(Status.SUCCESS, _STOP, f"waited {self.duration:g} s")
        return Outcome(Status.RUNNING, _STOP)


class ClearCostmap(Behaviour):
    """Forget the costmap's obstacle layer (Nav2's ClearEntireCostmap of the local and global
    costmaps: here one live costmap holds both); the static map stays."""

    name = "clear_costmap"

    def step(self, ctx: Context, now: float, pose: Pose2) -> Outcome:
        ctx.costmap.clear_obstacles()
        return Outcome(Status.SUCCESS, _STOP, "obstacle layer cleared")
