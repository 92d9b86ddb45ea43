"""Local control in the spirit of Nav2's Regulated Pure Pursuit, with a footprint collision check.

Per tick: prune the path to the robot, pick a carrot at a velocity-scaled lookahead, rotate in
place when the carrot is far off the heading, else follow the pure-pursuit arc with the linear
speed regulated by curvature, proximity to obstacles and the distance left. The next ~1 s of the
commanded arc (never past the carrot) is checked against the costmap's clearance field and the
live scan using the real body rectangle (not a circle), so the robot may go where a circle of
the planning radius would not fit (items next to obstacles), and stops when a collision is
imminent. Sources: Macenski et al., "Regulated Pure Pursuit for Robot Path Tracking" (2023);
Nav2 RPP parameter defaults.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from bus_schema import world
from services.nav.costmap import Costmap
from services.nav.geometry import Pose2, wrap

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class ControllerParams:
    max_linear: float = world.MAX_LINEAR  # [m/s]
    max_angular: float = 1.5  # while tracking [rad/s]
    rotate_angular: float = 1.8  # rotation in place (the simulator allows 1.82) [rad/s]
    max_angular_accel: float = 3.2  # Nav2 RPP default [rad/s^2]
    max_linear_accel: float = 2.5  # Nav2 RPP default [m/s^2]
    lookahead_time: float = 1.5  # [s]
    min_lookahead: float = 0.3  # [m]
    max_lookahead: float = 0.9  # [m]
    rotate_to_heading_min_angle: float = 0.785  # [rad]
    regulated_min_radius: float = 0.9  # curvature regulation below this turning radius [m]
    proximity_slow_clearance: float = 0.45  # origin clearance below which speed is regulated [m]
    proximity_min_scale: float = 0.5  # speed factor at the planning radius
    approach_gain: float = 1.2  # v <= gain * distance left near the goal [1/s]
    min_approach_linear: float = 0.04  # [m/s]
    collision_horizon: float = 1.0  # [s] of motion checked ahead
    collision_step: float = 0.1  # [s]
    footprint_padding: float = 0.01  # [m]
    dt: float = 0.05  # control period [s]


def footprint_points(padding: float, spacing: float = 0.04) -> F64:
    """Points on the robot's body rectangle, robot frame [m] (shape (n, 2))."""
    hx, hy = world.BODY_SIZE[0] / 2 + padding, world.BODY_SIZE[1] / 2 + padding
    cx = world.BODY_OFFSET_X
    nx, ny = max(2, math.ceil(2 * hx / spacing) + 1), max(2, math.ceil(2 * hy / spacing) + 1)
    xs, ys = np.linspace(cx - hx, cx + hx, nx), np.linspace(-hy, hy, ny)
    pts = [np.stack([xs, np.full(nx, -hy)], -1), np.stack([xs, np.full(nx, hy)], -1)]
    pts += [np.stack([np.full(ny, cx - hx), ys], -1), np.stack([np.full(ny, cx + hx), ys], -1)]
    return np.unique(np.concatenate(pts), axis=0)


def arc(pose: Pose2, v: float, w: float, times: F64) -> F64:
    """Poses (n, 3) reached after `times` [s] on the arc of constant (v [m/s], w [rad/s])."""
    x, y, th = pose
    t = times
    if abs(w) < 1e-6:
        return np.stack([x + v * t * math.cos(th), y + v * t * math.sin(th), np.full_like(t, th)], -1)
    r = v / w
    ths = th + w * t
    return np.stack([x + r * (np.sin(ths) - math.sin(th)), y - r * (np.cos(ths) - math.cos(th)), ths], -1)


class CollisionChecker:
    """Checks body-rectangle poses against the costmap clearance and the latest scan points."""

    def __init__(self, costmap: Costmap, padding: float = 0.01) -> None:
        self.costmap = costmap
        self.padding = padding
        self.body = footprint_points(0.0)
        self.scan_points: F64 = np.zeros((0, 2))  # map frame [m]
        hx, hy = world.BODY_SIZE[0] / 2 + padding, world.BODY_SIZE[1] / 2 + padding
        self._box = (world.BODY_OFFSET_X - hx, world.BODY_OFFSET_X + hx, -hy, hy)

    def set_scan_points(self, points: F64) -> None:
        self.scan_points = points

    def collides(self, poses: F64) -> npt.NDArray[np.bool_]:
        """Per pose (n, 3): True when the padded body would touch an obstacle."""
        if len(poses) == 0:
            return np.zeros(0, dtype=bool)
        c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        bx, by = self.body[:, 0], self.body[:, 1]
        wx = poses[:, 0:1] + c[:, None] * bx[None, :] - s[:, None] * by[None, :]
        wy = poses[:, 1:2] + s[:, None] * bx[None, :] + c[:, None] * by[None, :]
        clear = self.costmap.clearance_at(np.stack([wx, wy], -1))
        hit = np.any(clear < self.padding, axis=1)
        if len(self.scan_points):
            dx = self.scan_points[None, :, 0] - poses[:, 0:1]
            dy = self.scan_points[None, :, 1] - poses[:, 1:2]
            lx = c[:, None] * dx + s[:, None] * dy
            ly = -s[:, None] * dx + c[:, None] * dy
            x0, x1, y0, y1 = self._box
            inside = (lx > x0) & (lx < x1) & (ly > y0) & (ly < y1)
            hit |= np.any(inside, axis=1)
        return np.asarray(hit)

    def pose_free(self, pose: Pose2) -> bool:
        return not bool(self.collides(np.asarray([pose], dtype=np.float64))[0])

    def rotation_free(self, pose: Pose2, angle: float, step: float = 0.15) -> bool:
        """True when rotating in place by `angle` [rad] sweeps no obstacle."""
        n = max(2, math.ceil(abs(angle) / step) + 1)
        yaws = pose[2] + np.linspace(0.0, angle, n)
        poses = np.stack([np.full(n, pose[0]), np.full(n, pose[1]), yaws], -1)
        return not bool(self.collides(poses).any())


@dataclass(frozen=True)
class Command:
    linear: float  # [m/s]
    angular: float  # [rad/s]
    blocked: bool = False  # a collision was imminent and the command was cut
    rotating: bool = False  # rotating in place towards the path
    carrot: tuple[float, float] | None = None


def _rotate_rate(error: float, rate: float, accel: float, dt: float) -> float:
    """Yaw rate [rad/s] that reaches `error` [rad] without overshoot under `accel` [rad/s^2]."""
    # Brake in time: at most sqrt(2 a |e|); near zero close half the error per tick, since the
    # pose we act on is a tick old.
    mag = min(rate, math.sqrt(2.0 * accel * abs(error)), 0.5 * abs(error) / dt)
    return math.copysign(mag, error)


class PathFollower:
    """Regulated pure pursuit over one path; keeps the index of the path point it has passed."""

    def __init__(self, checker: CollisionChecker, params: ControllerParams | None = None) -> None:
        self.checker = checker
        self.params = params or ControllerParams()
        self.path: F64 = np.zeros((0, 2))
        self._cum: F64 = np.zeros(0)
        self._index = 0

    def set_path(self, path: F64) -> None:
        self.path = path
        seg = np.hypot(*np.diff(path, axis=0).T) if len(path) > 1 else np.zeros(0)
        self._cum = np.concatenate([[0.0], np.cumsum(seg)])
        self._index = 0

    def nearest_index(self, x: float, y: float) -> int:
        """Index of the nearest path point, searched forward from the last one (no jumping back
        to an earlier pass of a looping path)."""
        if len(self.path) == 0:
            return 0
        hi = int(np.searchsorted(self._cum, self._cum[self._index] + 1.5)) + 1
        window = self.path[self._index : hi]
        d = np.hypot(window[:, 0] - x, window[:, 1] - y)
        self._index += int(np.argmin(d))
        return self._index

    def remaining(self, x: float, y: float) -> float:
        """Distance [m] left along the path from the robot's nearest point."""
        if len(self.path) == 0:
            return 0.0
        i = self.nearest_index(x, y)
        return float(self._cum[-1] - self._cum[i] + math.hypot(self.path[i, 0] - x, self.path[i, 1] - y))

    def deviation(self, x: float, y: float) -> float:
        """Distance [m] from the robot to the nearest path point ahead."""
        if len(self.path) == 0:
            return math.inf
        i = self.nearest_index(x, y)
        return math.hypot(self.path[i, 0] - x, self.path[i, 1] - y)

    def _carrot(self, x: float, y: float, lookahead: float) -> tuple[float, float, bool]:
        """The point where the lookahead circle leaves the path; (goal, True) past the end."""
        i = self.nearest_index(x, y)
        pts = self.path[i:]
        d = np.hypot(pts[:, 0] - x, pts[:, 1] - y)
        beyond = np.nonzero(d >= lookahead)[0]
        if len(beyond) == 0:
            return float(self.path[-1, 0]), float(self.path[-1, 1]), True
        j = int(beyond[0])
        if j == 0:
            return float(pts[0, 0]), float(pts[0, 1]), False
        # Interpolate on the segment that crosses the circle.
        a, b = pts[j - 1], pts[j]
        da, db = d[j - 1], d[j]
        f = (lookahead - da) / max(db - da, 1e-9)
        p = a + min(max(f, 0.0), 1.0) * (b - a)
        return float(p[0]), float(p[1]), False

    def compute(self, pose: Pose2, current_linear: float, goal_distance: float, final: bool = True) -> Command:
        """Velocity command for `pose`; `goal_distance` [m] left to the target (straight line).

        final: the path ends at the goal (slow down on approach); False for an intermediate stop.
        """
        p = self.params
        x, y, th = pose
        if len(self.path) == 0:
            return Command(0.0, 0.0)
        lookahead = min(max(abs(current_linear) * p.lookahead_time, p.min_lookahead), p.max_lookahead)
        cx, cy, at_end = self._carrot(x, y, lookahead)
        dx, dy = cx - x, cy - y
        lx = math.cos(th) * dx + math.sin(th) * dy
        ly = -math.sin(th) * dx + math.cos(th) * dy
        dist_c = math.hypot(lx, ly)
        heading_err = math.atan2(ly, lx)
        if dist_c < 1e-6:
            return Command(0.0, 0.0, carrot=(cx, cy))
        remaining = self.remaining(x, y) if final else math.inf
        if abs(heading_err) > p.rotate_to_heading_min_angle:
            w = _rotate_rate(heading_err, p.rotate_angular, p.max_angular_accel, p.dt)
            if not self.checker.rotation_free(pose, w * p.collision_horizon * 0.5):
                return Command(0.0, 0.0, blocked=True, rotating=True, carrot=(cx, cy))
            return Command(0.0, w, rotating=True, carrot=(cx, cy))
        curvature = 2.0 * ly / (dist_c * dist_c)
        v = p.max_linear
        radius = 1.0 / abs(curvature) if abs(curvature) > 1e-9 else math.inf
        if radius < p.regulated_min_radius:
            v *= radius / p.regulated_min_radius
        clearance = float(self.checker.costmap.clearance_at(np.asarray([x, y])))
        r0 = self.checker.costmap.params.robot_radius
        if clearance < p.proximity_slow_clearance:
            f = (clearance - r0) / max(p.proximity_slow_clearance - r0, 1e-6)
            v *= p.proximity_min_scale + (1.0 - p.proximity_min_scale) * min(max(f, 0.0), 1.0)
        if final:
            v = min(v, max(p.min_approach_linear, p.approach_gain * min(remaining, goal_distance)))
        v = max(v, p.min_approach_linear)
        v = min(v, current_linear + p.max_linear_accel * p.dt) if current_linear >= 0 else min(v, p.max_linear_accel * p.dt)
        w = v * curvature
        if abs(w) > p.max_angular:
            v *= p.max_angular / abs(w)
            w = math.copysign(p.max_angular, w)
        # Collision check of the next ~1 s, never projecting past the carrot (or the goal).
        reach = min(v * p.collision_horizon, dist_c if not at_end else goal_distance + 0.02)
        if v > 1e-6 and reach > 0:
            horizon = max(reach / v, p.collision_step)
            times = np.arange(p.collision_step, horizon + 1e-9, p.collision_step)
            times = np.append(times, horizon) if len(times) == 0 or times[-1] < horizon - 1e-9 else times
            if self.checker.collides(arc(pose, v, w, times)).any():
                return Command(0.0, 0.0, blocked=True, carrot=(cx, cy))
        return Command(v, w, carrot=(cx, cy))


def rotate_command(pose: Pose2, target_yaw: float, params: ControllerParams, checker: CollisionChecker) -> Command:
    """Rotate in place towards `target_yaw` [rad]; blocked if the sweep would touch something."""
    err = wrap(target_yaw - pose[2])
    w = _rotate_rate(err, params.rotate_angular, params.max_angular_accel, params.dt)
    sweep = math.copysign(min(abs(err), abs(w) * 0.5), err)
    if not checker.rotation_free(pose, sweep):
        return Command(0.0, 0.0, blocked=True, rotating=True)
    return Command(0.0, w, rotating=True)
