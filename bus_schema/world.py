"""The arena's fixed facts (DESIGN section 2) and the occupancy map generated from them.

The simulator builds its pybullet world from these shapes and the navigation code plans on the
grid rasterised from the same shapes, so the planner's map and the simulated world cannot
disagree. Units: metres, radians. Pure numpy; no bus, no rendering.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

# --- arena -------------------------------------------------------------------------------

WALL_THICKNESS = 0.15  # [m]
WALL_HEIGHT = 0.5  # [m]
INTERIOR_X = (-3.975, 2.975)  # free interior, open interval [m]
INTERIOR_Y = (-2.975, 2.975)  # [m]
OBSTACLE_HEIGHT = 0.5  # [m]

HOME_X = (-4.0, -3.0)  # home zone, strict inequalities [m]
HOME_Y = (-3.0, 3.0)  # [m]
# The report's home goal x: the zone's central line (the fleet strategy aims elsewhere, at
# services.controller.fleet_plan.HOME_GOAL_X).
HOME_CENTRE_X = (HOME_X[0] + HOME_X[1]) / 2  # -3.5 [m]

# --- items -------------------------------------------------------------------------------

ITEM_DIAMETER = 0.15  # [m]
ITEM_Z = 0.1  # sphere centre height [m]
PICKUP_RADIUS = 0.15  # robot origin to item centre [m]
SWAP_COOLDOWN = 5.0  # [s] of sim time before swapping back
ITEM_RULE_PERIOD = 0.1  # [s] of sim time between item rule checks
CLUSTERS_PER_COLOUR = 2
CLUSTER_RADIUS = 0.5  # [m]
CLUSTER_MIN_SEPARATION = 1.0  # between cluster centres [m]
ITEM_MIN_SEPARATION = 0.3  # between items of one cluster [m]
ITEMS_PER_CLUSTER = (3, 5)  # inclusive range
# Cluster centres are integer grid points: x and y drawn from these inclusive ranges (x per colour,
# keyed by the colour strings), never on an obstacle's cell. The simulator places clusters with them
# and the world model predicts respawns with them, so both read them here.
CLUSTER_CENTRE_X: dict[str, tuple[int, int]] = {"RED": (-2, -1), "GREEN": (-1, 1), "BLUE": (1, 2)}
CLUSTER_CENTRE_Y = (-2, 2)
CLUSTER_OBSTACLE_CELLS = frozenset({(1, 1), (1, -1), (-1, 1), (-1, -1)})

# --- robot (TurtleBot3 Waffle Pi) --------------------------------------------------------

WHEEL_SEPARATION = 0.287  # [m]
WHEEL_DIAMETER = 0.066  # [m]
MAX_LINEAR = 0.26  # [m/s]
MAX_ANGULAR = 1.82  # [rad/s]
# The Gazebo model's `max_wheel_acceleration` (turtlebot3_waffle_pi/model.sdf). gazebo_ros_diff_drive
# applies it to each wheel's rim speed (joint rate times radius), so it is [m/s²] at the rim, the
# same 1.0 m/s² of linear acceleration; 1.0 / 0.033 = 30.3 rad/s² of the wheel.
MAX_WHEEL_ACCELERATION = 1.0  # [m/s²]
BODY_SIZE = (0.265, 0.265)  # body box x, y [m]
BODY_OFFSET_X = -0.064  # body box centre behind the origin [m]
BODY_HEIGHT = 0.14  # body box height [m]
PLANNING_RADIUS = 0.22  # [m]

CAMERA_POSITION = (0.076, 0.0, 0.093)  # robot frame [m]
CAMERA_WIDTH = 640  # [px]
CAMERA_HEIGHT = 480  # [px]
CAMERA_HFOV = 1.085595  # horizontal field of view [rad]
FOCAL_LENGTH = (CAMERA_WIDTH / 2) / math.tan(CAMERA_HFOV / 2)  # [px], about 530.5

LIDAR_POSITION = (-0.064, 0.0, 0.121)  # robot frame [m]
LIDAR_SAMPLES = 360
LIDAR_RANGE = (0.12, 3.5)  # [m]
LIDAR_RATE = 5.0  # [Hz]
LIDAR_NOISE = 0.01  # Gaussian range noise, standard deviation [m] (mean 0), as the model's base_scan

# What the simulator runs with unless told (`python -m simulator`, `auro up`, SimConfig): the Gazebo
# model's robot. 0 turns either off (unlimited acceleration, noiseless ranges); these two lines are
# the only place the defaults are set.
DEFAULT_WHEEL_ACCELERATION = MAX_WHEEL_ACCELERATION  # [m/s²] at the wheel rim
DEFAULT_LIDAR_NOISE = LIDAR_NOISE  # [m]

# Nominal rates [samples per sim second] of the simulator's streams and the nav controller, as
# DESIGN.md gives them; the bus registry quotes them (`registry.Entry.rate`).
ODOM_RATE = 50.0  # [Hz] odometry, and the pose service's poses
TRUTH_RATE = 10.0  # [Hz] sim/truth
CAMERA_RATE = 10.0  # [Hz] detections (and frames in render mode) unless `--camera-rate` says otherwise
NAV_CONTROL_RATE = 20.0  # [Hz] the nav planner's control loop (Nav2's controller_frequency): cmd_vel

MAX_ROBOTS = 3
# The controller strategy a mission runs unless told: `auro up`, every bench command, chaos, fuzz,
# the controller and the world model default to it.
DEFAULT_STRATEGY = "fleet"

START_POSES: dict[int, tuple[tuple[float, float, float], ...]] = {
    1: ((-3.5, 0.0, 0.0),),
    2: ((-3.5, 1.0, 0.0), (-3.5, -1.0, 0.0)),
    3: ((-3.5, 2.0, 0.0), (-3.5, 0.0, 0.0), (-3.5, -2.0, 0.0)),
}


def robot_ids(count: int) -> list[str]:
    """The ids of a fleet of `count` robots: robot1 .. robotN."""
    if not 1 <= count <= MAX_ROBOTS:
        raise ValueError(f"robot count must be 1..{MAX_ROBOTS}, got {count}")
    return [f"robot{i + 1}" for i in range(count)]


def fleet_problem(robots: int, robot: str | None = None) -> str | None:
    """Why `robots` is not a fleet size, or `robot` (when given) not one of its ids, worded for the
    --robots / --robot flags every robot-scoped service takes; None when both are fine."""
    if not 1 <= robots <= MAX_ROBOTS:
        return f"--robots must be 1..{MAX_ROBOTS}, got {robots}"
    if robot is not None and robot not in robot_ids(robots):
        return f"--robot must be one of {', '.join(robot_ids(robots))} for a fleet of {robots}, got {robot!r}"
    return None


def start_pose(robot_id: str, count: int) -> tuple[float, float, float]:
    """Start pose (x [m], y [m], yaw [rad]) of `robot_id` in a fleet of `count`."""
    return START_POSES[count][robot_ids(count).index(robot_id)]


def in_home_zone(x: float, y: float) -> bool:
    """True strictly inside the home zone."""
    return HOME_X[0] < x < HOME_X[1] and HOME_Y[0] < y < HOME_Y[1]


# --- shapes ------------------------------------------------------------------------------

Colour3 = tuple[float, float, float]
CYAN: Colour3 = (0.0, 1.0, 1.0)
YELLOW: Colour3 = (1.0, 1.0, 0.0)
WHITE: Colour3 = (1.0, 1.0, 1.0)


@dataclass(frozen=True)
class Box:
    """A vertical box: centre (cx, cy) [m], half extents (hx, hy) [m], yaw [rad], height [m]."""

    cx: float
    cy: float
    hx: float
    hy: float
    yaw: float
    height: float
    colour: Colour3
    name: str

    def sdf(self, x: npt.NDArray[np.float64], y: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """Signed distance [m] from points to the footprint (negative inside)."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        dx, dy = x - self.cx, y - self.cy
        lx, ly = np.abs(c * dx + s * dy) - self.hx, np.abs(-s * dx + c * dy) - self.hy
        outside = np.hypot(np.maximum(lx, 0.0), np.maximum(ly, 0.0))
        inside = np.minimum(np.maximum(lx, ly), 0.0)
        return np.asarray(outside + inside, dtype=np.float64)


@dataclass(frozen=True)
class Cylinder:
    """A vertical cylinder: centre (cx, cy) [m], radius [m], height [m]."""

    cx: float
    cy: float
    radius: float
    height: float
    colour: Colour3
    name: str

    def sdf(self, x: npt.NDArray[np.float64], y: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """Signed distance [m] from points to the footprint (negative inside)."""
        return np.asarray(np.hypot(x - self.cx, y - self.cy) - self.radius, dtype=np.float64)


Shape = Box | Cylinder


def walls() -> list[Box]:
    """The four walls; their inner faces bound the free interior."""
    t, h = WALL_THICKNESS, WALL_HEIGHT
    (x0, x1), (y0, y1) = INTERIOR_X, INTERIOR_Y
    mid_x, half_x = (x0 + x1) / 2, (x1 - x0) / 2 + t
    mid_y, half_y = (y0 + y1) / 2, (y1 - y0) / 2 + t
    return [
        Box(x0 - t / 2, mid_y, t / 2, half_y, 0.0, h, CYAN, "wall_home"),
        Box(x1 + t / 2, mid_y, t / 2, half_y, 0.0, h, YELLOW, "wall_far"),
        Box(mid_x, y1 + t / 2, half_x, t / 2, 0.0, h, YELLOW, "wall_left"),
        Box(mid_x, y0 - t / 2, half_x, t / 2, 0.0, h, YELLOW, "wall_right"),
    ]


def obstacles() -> list[Shape]:
    """The four white static obstacles."""
    h = OBSTACLE_HEIGHT
    return [
        Box(-1.0, 1.0, 0.25, 0.25, math.pi / 4, h, WHITE, "cube_rotated"),
        Box(1.0, -1.0, 0.25, 0.25, 0.0, h, WHITE, "cube"),
        Cylinder(1.0, 1.0, 0.25, h, WHITE, "cylinder_left"),
        Cylinder(-1.0, -1.0, 0.25, h, WHITE, "cylinder_right"),
    ]


def static_shapes(with_obstacles: bool = True) -> list[Shape]:
    """Walls plus, unless removed, the obstacles."""
    shapes: list[Shape] = list(walls())
    if with_obstacles:
        shapes.extend(obstacles())
    return shapes


def distance_to_static(x: float, y: float, with_obstacles: bool = True) -> float:
    """Distance [m] from a point to the nearest wall or obstacle footprint (negative inside)."""
    px, py = np.array([x], dtype=np.float64), np.array([y], dtype=np.float64)
    return float(min(s.sdf(px, py)[0] for s in static_shapes(with_obstacles)))


# --- occupancy map -----------------------------------------------------------------------

MAP_RESOLUTION = 0.05  # cell size [m]
MAP_ORIGIN = (-4.33, -3.37)  # map-frame position of cell (0, 0)'s lower-left corner [m]
MAP_WIDTH = 153  # cells along x
MAP_HEIGHT = 134  # cells along y

FREE, OCCUPIED, UNKNOWN = 0, 100, -1


@dataclass(frozen=True)
class OccupancyGrid:
    """A nav_msgs/OccupancyGrid: data[row, col], row 0 at the origin's y, values 0 / 100 / -1."""

    data: npt.NDArray[np.int8]
    resolution: float  # cell size [m]
    origin: tuple[float, float]  # lower-left corner of cell (0, 0) [m]

    @property
    def width(self) -> int:
        return int(self.data.shape[1])

    @property
    def height(self) -> int:
        return int(self.data.shape[0])

    def cell_of(self, x: float, y: float) -> tuple[int, int]:
        """(row, col) of the cell holding map point (x, y); may lie outside the grid."""
        return (
            math.floor((y - self.origin[1]) / self.resolution),
            math.floor((x - self.origin[0]) / self.resolution),
        )

    def centre_of(self, row: int, col: int) -> tuple[float, float]:
        """Map point [m] at the centre of cell (row, col)."""
        return (
            self.origin[0] + (col + 0.5) * self.resolution,
            self.origin[1] + (row + 0.5) * self.resolution,
        )

    def inside(self, row: int, col: int) -> bool:
        return 0 <= row < self.height and 0 <= col < self.width

    def is_free(self, x: float, y: float) -> bool:
        row, col = self.cell_of(x, y)
        return self.inside(row, col) and int(self.data[row, col]) == FREE

    def write_pgm(self, directory: Path, name: str = "map") -> Path:
        """Write `name.pgm` and `name.yaml` as ROS map_server reads them; returns the YAML path."""
        directory.mkdir(parents=True, exist_ok=True)
        # map_server: top row of the image is the highest y; 254 free, 0 occupied, 205 unknown.
        image = np.full(self.data.shape, 205, dtype=np.uint8)
        image[self.data == FREE] = 254
        image[self.data == OCCUPIED] = 0
        image = image[::-1]
        pgm = directory / f"{name}.pgm"
        header = f"P5\n{self.width} {self.height}\n255\n".encode("ascii")
        pgm.write_bytes(header + image.tobytes())
        yaml = directory / f"{name}.yaml"
        yaml.write_text(
            f"image: {pgm.name}\n"
            "mode: trinary\n"
            f"resolution: {self.resolution}\n"
            f"origin: [{self.origin[0]}, {self.origin[1]}, 0.0]\n"
            "negate: 0\n"
            "occupied_thresh: 0.65\n"
            "free_thresh: 0.25\n",
            encoding="ascii",
        )
        return yaml


def cell_centres(
    width: int = MAP_WIDTH,
    height: int = MAP_HEIGHT,
    resolution: float = MAP_RESOLUTION,
    origin: tuple[float, float] = MAP_ORIGIN,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Map-frame x and y [m] of every cell centre, as two (height, width) arrays."""
    xs = origin[0] + (np.arange(width) + 0.5) * resolution
    ys = origin[1] + (np.arange(height) + 0.5) * resolution
    gx, gy = np.meshgrid(xs, ys)
    return gx, gy


def occupancy_grid(with_obstacles: bool = True) -> OccupancyGrid:
    """Rasterise the walls and obstacles onto the arena's map.

    A cell is occupied when its square overlaps a shape (approximated by the shape's signed
    distance at the cell centre being under half a cell); cells outside the outer walls are
    unknown, as a SLAM-built map would leave them.
    """
    gx, gy = cell_centres()
    half = MAP_RESOLUTION / 2
    sdf = np.min(np.stack([s.sdf(gx, gy) for s in static_shapes(with_obstacles)]), axis=0)
    data = np.full(gx.shape, FREE, dtype=np.int8)
    t = WALL_THICKNESS
    (x0, x1), (y0, y1) = INTERIOR_X, INTERIOR_Y
    outside = (gx < x0 - t - half) | (gx > x1 + t + half) | (gy < y0 - t - half) | (gy > y1 + t + half)
    data[outside] = UNKNOWN
    data[sdf < half] = OCCUPIED
    return OccupancyGrid(data=data, resolution=MAP_RESOLUTION, origin=MAP_ORIGIN)
