"""The simulation core without the bus: robots driven by clamped body twists through the
pybullet arena, never passing through walls, obstacles or each other; wheel odometry; the item
rules; and the sensors (lidar, camera detections). The service module only adds pacing and
messages, so tests and benchmarks can drive this directly.

Motion is a kinematic unicycle step per fixed `dt`, at the twist the wheels give under the Gazebo
model's wheel acceleration limit (`kinematics.WheelDrive`). A step that would bring a robot's body
closer than SKIN to anything is replaced by the first that works of: sliding along the contact
(the component into the obstacle removed), the largest clear fraction of the step (bisection),
turning on the spot, or staying put. Robots move in id order, each against the others'
already-updated poses, so a run is deterministic.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from bus_schema import world
from simulator import detection, kinematics
from simulator.arena import Arena
from simulator.items import ItemEvent, ItemRules
from simulator.kinematics import Pose, WheelOdometry, clamp_command, compose, integrate, relative
from simulator.render import RenderStats

log = logging.getLogger("auro.simulator.engine")

CMD_TIMEOUT = 0.5  # [sim s] without a command before a robot is stopped
CONTACT_REACH = 0.02  # [m] how far contact queries look during a step
CLEARANCE_REACH = 4.0  # [m] how far min_clearance looks
SKIN = 1e-3  # [m] bodies are kept this far apart: Bullet's box-box distance is good to ~0.5 mm
TOUCH = 2.5e-3  # [m] a body this close to something is "in collision"
BISECTIONS = 4  # halvings of a blocked step to creep up to the contact
LIDAR_NOISE_STREAM = 0x5CA7  # tells the lidar noise's seed apart from other seeded streams


@dataclass
class RobotState:
    robot_id: str
    index: int
    start: Pose
    pose: Pose
    odom: WheelOdometry
    command: tuple[float, float] = (0.0, 0.0)  # clamped (linear [m/s], angular [rad/s])
    last_command: float = -math.inf  # sim time of the newest command [s]
    timed_out: bool = True
    twist: tuple[float, float] = (0.0, 0.0)  # achieved body twist of the last step
    blocked: bool = False  # the last step's commanded motion was cut short
    stalled: bool = False  # ... and not by a slide along the contact: the body fell short of its wheels
    distance: float = math.inf  # body distance to the nearest thing within CONTACT_REACH [m]
    odom_pose: Pose = (0.0, 0.0, 0.0)
    wheels: kinematics.WheelDrive = field(default_factory=kinematics.WheelDrive)  # rim speeds under the accel limit
    lidar_rng: np.random.Generator | None = None  # range noise; None when the lidar is noiseless


@dataclass(frozen=True)
class SimConfig:
    robots: int = 1
    seed: int = 0
    with_obstacles: bool = True
    dt: float = 0.01  # physics step [sim s]
    odom_noise: float = 0.0
    wheel_accel: float = world.DEFAULT_WHEEL_ACCELERATION  # [m/s²] at the wheel rim; 0 = unlimited
    lidar_noise: float = world.DEFAULT_LIDAR_NOISE  # range noise standard deviation [m]; 0 = noiseless
    camera: str = "fast"  # "fast" or "render"
    render_windows: bool = True  # render mode: render only windows around items (same detections)


@dataclass
class Simulation:
    config: SimConfig
    steps: int = 0
    estop: bool = False
    events: list[ItemEvent] = field(default_factory=list)
    render_stats: RenderStats = field(default_factory=RenderStats)  # render-mode frames by outcome

    def __post_init__(self) -> None:
        cfg = self.config
        self.robot_ids = world.robot_ids(cfg.robots)
        self.arena = Arena(cfg.robots, cfg.with_obstacles)
        self.robots: list[RobotState] = []
        for index, rid in enumerate(self.robot_ids):
            start = world.start_pose(rid, cfg.robots)
            odom = WheelOdometry(start, cfg.odom_noise, seed=cfg.seed * 1000 + index + 1)
            # Each robot's own stream, from the mission seed: the lock step repeats it exactly.
            rng = np.random.default_rng((cfg.seed % 2**64, index, LIDAR_NOISE_STREAM)) if cfg.lidar_noise > 0 else None
            wheels = kinematics.WheelDrive(cfg.wheel_accel)
            self.robots.append(RobotState(rid, index, start, start, odom, wheels=wheels, lidar_rng=rng))
            self.arena.place_robot(index, *start)
        for robot in self.robots:
            robot.distance = self.arena.contact(robot.index, CONTACT_REACH)[0]
        self.rules = ItemRules(cfg.seed, self.robot_ids)
        for item in self.rules.items:
            self.arena.add_item(item.item_id, item.colour.value)
        self._sync_items()
        self._item_period = round(world.ITEM_RULE_PERIOD / cfg.dt)
        self.rules_checked = False  # whether the last step ran an item rule check

    @property
    def time(self) -> float:
        """Sim time [s] after the last step."""
        return round(self.steps * self.config.dt, 9)

    def close(self) -> None:
        stats = self.render_stats
        if stats.frames:
            log.info(
                "windowed camera: %d frames, %.1f %% skipped (no item in view), %.1f %% windowed (%.2f windows each), "
                "%.1f %% leaving out items at the camera or cut by the border, %.1f %% full, %d fallbacks; "
                "%.1f %% of the full frames' pixels rendered; %.2f ms CPU per frame",
                stats.frames, 100 * stats.skipped / stats.frames, 100 * stats.windowed / stats.frames,
                stats.windows / max(1, stats.windowed + stats.fallback + stats.around), 100 * stats.around / stats.frames,
                100 * stats.full / stats.frames, stats.fallback, 100 * stats.pixel_share, 1e3 * stats.seconds / stats.frames,
            )  # fmt: skip
        self.arena.close()

    def robot(self, robot_id: str) -> RobotState:
        return self.robots[self.robot_ids.index(robot_id)]

    def teleport(self, robot_id: str, pose: Pose, reset_odometry: bool = True) -> None:
        """Put a robot at a map pose (tests, benchmarks, a kidnapping); odometry restarts from
        there, or with `reset_odometry` false goes on unbroken, as encoders that did not see the
        robot carried off (its odom frame moves with the robot)."""
        robot = self.robot(robot_id)
        robot.pose = pose
        self.arena.place_robot(robot.index, *pose)
        robot.distance = self.arena.contact(robot.index, CONTACT_REACH)[0]
        if reset_odometry:
            robot.odom.start = pose
            robot.odom.pose = (0.0, 0.0, 0.0)
            robot.odom_pose = (0.0, 0.0, 0.0)
        else:
            robot.odom.start = compose(pose, relative(robot.odom.pose, (0.0, 0.0, 0.0)))  # pose ∘ odom⁻¹

    # --- commands -------------------------------------------------------------------------

    def command(self, robot_id: str, linear: float, angular: float) -> None:
        """A cmd_vel arrived now (sim time `self.time`)."""
        robot = self.robot(robot_id)
        robot.command = clamp_command(linear, angular)
        robot.last_command = self.time
        if robot.timed_out:
            robot.timed_out = False

    # --- stepping -------------------------------------------------------------------------

    def step(self) -> list[ItemEvent]:
        """Advance one dt; returns the item events of a rule check due at the new time."""
        dt = self.config.dt
        now = self.time
        for robot in self.robots:
            linear, angular = robot.command
            if now - robot.last_command > CMD_TIMEOUT + 1e-9:
                if not robot.timed_out:
                    robot.timed_out = True
                    log.warning("%s: no cmd_vel for %.1f s of sim time, stopping it", robot.robot_id, CMD_TIMEOUT)
                linear = angular = 0.0
            if self.estop:
                linear = angular = 0.0
            linear, angular = robot.wheels.update(linear, angular, dt)
            self._move(robot, linear, angular, dt)
            if robot.stalled:
                # Wheels that grip turn only as fast as the body went; a slide keeps their speed
                # (the contact took only the motion into it), or a slide at a glancing angle would
                # bleed it away step by step.
                robot.wheels.hold(*robot.twist)
        self.steps += 1
        events: list[ItemEvent] = []
        self.rules_checked = self.steps % self._item_period == 0
        if self.rules_checked:
            events = self.rules.check(self.time, {r.robot_id: (r.pose[0], r.pose[1]) for r in self.robots})
            if events:
                self._sync_items()
                self.events.extend(events)
        return events

    def _try(self, robot: RobotState, pose: Pose) -> tuple[bool, float, tuple[float, float, float] | None]:
        self.arena.place_robot(robot.index, *pose)
        distance, normal = self.arena.contact(robot.index, CONTACT_REACH)
        # Never come closer than SKIN; a robot already that close may move as long as it does
        # not close in further.
        ok = distance >= SKIN or distance >= robot.distance - 1e-9
        return ok, distance, normal

    def _move(self, robot: RobotState, linear: float, angular: float, dt: float) -> None:
        before = robot.pose
        if linear == 0.0 and angular == 0.0:
            robot.twist = (0.0, 0.0)
            robot.blocked = robot.stalled = False
            return
        target = integrate(before, linear, angular, dt)
        ok, distance, normal = self._try(robot, target)
        chosen: Pose | None = target if ok else None
        slid = False
        if chosen is None:
            candidates: list[Pose] = []
            if normal is not None:
                dx, dy = target[0] - before[0], target[1] - before[1]
                norm = math.hypot(normal[0], normal[1])
                if norm > 1e-9:
                    nx, ny = normal[0] / norm, normal[1] / norm
                    into = dx * nx + dy * ny
                    # Slide only when the motion along the surface is worth having.
                    if into < 0.0 and math.hypot(dx - into * nx, dy - into * ny) > 0.2 * math.hypot(dx, dy):
                        candidates.append((before[0] + dx - into * nx, before[1] + dy - into * ny, target[2]))
            for candidate in candidates:
                ok, distance, _ = self._try(robot, candidate)
                if ok:
                    chosen, slid = candidate, True
                    break
        if chosen is None:
            # Creep up to the contact: the largest fraction of the step that is still clear.
            lo, hi = 0.0, 1.0
            for _ in range(BISECTIONS):
                mid = (lo + hi) / 2
                candidate = integrate(before, linear, angular, dt * mid)
                ok, d, _ = self._try(robot, candidate)
                if ok:
                    lo, chosen, distance = mid, candidate, d
                else:
                    hi = mid
        if chosen is None and angular != 0.0:
            candidate = (before[0], before[1], target[2])
            ok, distance, _ = self._try(robot, candidate)
            if ok:
                chosen = candidate
        if chosen is None:
            self.arena.place_robot(robot.index, *before)
            robot.twist = (0.0, 0.0)
            robot.blocked = robot.stalled = True
            return
        robot.blocked = chosen is not target
        robot.stalled = robot.blocked and not slid
        robot.distance = distance
        robot.pose = chosen
        step = relative(before, chosen)
        robot.twist = (step[0] / dt, step[2] / dt)
        robot.odom_pose = robot.odom.update(before, chosen)

    def _sync_items(self) -> None:
        for item in self.rules.items:
            self.arena.place_item(item.item_id, item.x, item.y, visible=item.held_by is None)

    # --- sensors and truth ----------------------------------------------------------------

    def scan(self, robot_id: str) -> list[float | None]:
        """The robot's lidar ranges (`Arena.lidar`), with the configured Gaussian range noise: one
        draw per ray from the robot's seeded stream, every scan, kept only on rays that returned."""
        robot = self.robot(robot_id)
        if robot.lidar_rng is None:
            return self.arena.lidar(robot.pose)
        noise = robot.lidar_rng.normal(0.0, self.config.lidar_noise, world.LIDAR_SAMPLES)
        return self.arena.lidar(robot.pose, noise)

    def clearance(self, robot_id: str) -> float:
        """Body distance [m] to the nearest wall, obstacle or robot (capped at CLEARANCE_REACH)."""
        robot = self.robot(robot_id)
        distance = self.arena.contact(robot.index, CLEARANCE_REACH)[0]
        return min(distance, CLEARANCE_REACH)

    def in_collision(self, robot_id: str, clearance: float) -> bool:
        """Touching something: its last step was cut short or its clearance is under TOUCH."""
        return self.robot(robot_id).blocked or clearance <= TOUCH

    def detect(self, robot_id: str, windows: bool | None = None) -> list[detection.Detection]:
        """Camera detections of `robot_id` in the configured mode. In render mode the detector
        runs on the full frame, or with `windows` (default: the config's `render_windows`) on an
        image rendered only around the items, which gives the same detections for less."""
        if self.config.camera == "render":
            if self.config.render_windows if windows is None else windows:
                return self.detect_windowed(robot_id)
            return detection.detect_items(self.render(robot_id))
        return self.detect_fast(robot_id)

    def detect_windowed(self, robot_id: str) -> list[detection.Detection]:
        """`detection.detect_items` on the camera image rendered only where items can be
        (`Arena.item_detections`); nothing is rendered when no item can be in view."""
        start = time.thread_time()
        found = self.arena.item_detections(self.robot(robot_id).pose, self.render_stats)
        self.render_stats.seconds += time.thread_time() - start
        return found

    def detect_fast(self, robot_id: str) -> list[detection.Detection]:
        """Analytic projection of the item spheres, clipped where ray tests find them occluded."""
        cam = self.arena.camera_pose(self.robot(robot_id).pose)
        free = self.rules.free_items()
        if not free:
            return []
        centres = np.array([(i.x, i.y, world.ITEM_Z) for i in free], dtype=np.float64)
        colours = [i.colour for i in free]
        candidates = detection.project_spheres(cam, centres, world.ITEM_DIAMETER / 2, colours, min_radius=1.0, clip_border=False)
        if not candidates:
            return []
        radius = world.ITEM_DIAMETER / 2
        ends = np.concatenate([detection.occlusion_points(cam, centres[c.index], radius) for c in candidates])
        starts = np.repeat(np.array([cam[:3]], dtype=np.float64), len(ends), axis=0)
        clear = self.arena.ray_fractions(starts, ends) >= 1.0 - 1e-6
        k = len(detection.OCCLUSION_SAMPLES)
        visible = []
        for n, c in enumerate(candidates):
            clipped = detection.clip_projection(c, clear[n * k : (n + 1) * k].tolist())
            if clipped is not None:
                visible.append(clipped)
        return detection.resolve_overlaps(visible)

    def render(self, robot_id: str) -> npt.NDArray[np.uint8]:
        return self.arena.render(self.robot(robot_id).pose)
