"""The pybullet arena: walls, obstacles, floor and home patch built from `bus_schema.world`
shapes, robot bodies, visual-only item spheres, and the geometric queries the simulator needs
(contact distances, lidar and occlusion ray batches, camera rendering).

pybullet runs headless (DIRECT) and is never stepped: robots are kinematic bodies placed by the
simulator, which asks pybullet only for distances and rays. That keeps every run deterministic.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
import pybullet as pb

from bus_schema import world
from simulator import broadphase, detection, raycast
from simulator.detection import Detection
from simulator.render import (
    CUT_BEYOND,
    FULL,
    INRADIUS_SHARE,
    Rect,
    Renderer,
    RenderStats,
    SceneHints,
    Split,
    window_projection,
    windowed_detections,
    windowed_image,
)

FloatArray = npt.NDArray[np.float64]

FLOOR_GREY = (0.5, 0.5, 0.5)
MAGENTA = (1.0, 0.0, 1.0)
ITEM_RGB = {"RED": (1.0, 0.0, 0.0), "GREEN": (0.0, 1.0, 0.0), "BLUE": (0.0, 0.0, 1.0)}
HIDDEN_Z = -5.0  # held items are parked under the floor [m]
BODY_Z = (0.0, world.BODY_HEIGHT)  # robot body box vertical extent [m]
NEAR, FAR = 0.01, 12.0  # camera clip planes [m]
MAX_RAY_BATCH = 16000  # pybullet refuses batches above 16384 rays
# [m] beyond the farthest item point of a window, occluders are still drawn: depth-buffer
# precision, and pybullet's cylinder mesh against the true cylinder.
OCCLUDER_SLACK = 0.02
# A robot's own body lies wholly behind its camera (never drawn in its frames).
OWN_BODY_BEHIND = world.CAMERA_POSITION[0] > world.BODY_OFFSET_X + world.BODY_SIZE[0] / 2


def _quat(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0))


def _ray_test(client: int, starts: FloatArray, ends: FloatArray) -> FloatArray:
    """pybullet's ray test in `client`: hit fraction along each ray, 1.0 where nothing is hit."""
    out = np.ones(len(starts), dtype=np.float64)
    for lo in range(0, len(starts), MAX_RAY_BATCH):
        batch = slice(lo, lo + MAX_RAY_BATCH)
        hits = pb.rayTestBatch(starts[batch].tolist(), ends[batch].tolist(), physicsClientId=client)
        out[lo : lo + len(hits)] = [h[2] if h[0] >= 0 else 1.0 for h in hits]
    return out


class Arena:
    """One pybullet DIRECT client holding the world; close() disconnects it."""

    def __init__(self, robot_count: int, with_obstacles: bool = True) -> None:
        self.client = pb.connect(pb.DIRECT)
        self.with_obstacles = with_obstacles
        c = self.client
        self.static_ids: list[int] = []
        for shape in world.static_shapes(with_obstacles):
            rgba = [*shape.colour, 1.0]
            pos = (shape.cx, shape.cy, shape.height / 2.0)
            if isinstance(shape, world.Box):
                half = [shape.hx, shape.hy, shape.height / 2.0]
                col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=c)
                vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=rgba, physicsClientId=c)
                orn = _quat(shape.yaw)
            else:
                col = pb.createCollisionShape(pb.GEOM_CYLINDER, radius=shape.radius, height=shape.height, physicsClientId=c)
                vis = pb.createVisualShape(
                    pb.GEOM_CYLINDER, radius=shape.radius, length=shape.height, rgbaColor=rgba, physicsClientId=c
                )
                orn = _quat(0.0)
            self.static_ids.append(pb.createMultiBody(0.0, col, vis, pos, orn, physicsClientId=c))
        # Floor and home patch are visual only: robots never touch them, rays never need them.
        (x0, x1), (y0, y1) = world.INTERIOR_X, world.INTERIOR_Y
        self._visual_box(((x0 + x1) / 2, (y0 + y1) / 2, -0.005), ((x1 - x0) / 2 + 0.5, (y1 - y0) / 2 + 0.5, 0.005), FLOOR_GREY)
        hx0, hx1 = max(world.HOME_X[0], x0), world.HOME_X[1]
        hy0, hy1 = max(world.HOME_Y[0], y0), min(world.HOME_Y[1], y1)
        self._visual_box(((hx0 + hx1) / 2, (hy0 + hy1) / 2, 0.0005), ((hx1 - hx0) / 2, (hy1 - hy0) / 2, 0.0005), world.CYAN)

        bx, by = world.BODY_SIZE
        half = [bx / 2, by / 2, (BODY_Z[1] - BODY_Z[0]) / 2]
        frame = [world.BODY_OFFSET_X, 0.0, (BODY_Z[0] + BODY_Z[1]) / 2]
        self.robot_ids: list[int] = []
        for _ in range(robot_count):
            col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, collisionFramePosition=frame, physicsClientId=c)
            vis = pb.createVisualShape(
                pb.GEOM_BOX, halfExtents=half, visualFramePosition=frame, rgbaColor=[*MAGENTA, 1.0], physicsClientId=c
            )
            self.robot_ids.append(pb.createMultiBody(0.0, col, vis, (0.0, 0.0, 0.0), physicsClientId=c))
        # Robots move only through place_robot, which keeps their poses for the queries below.
        self._poses: list[tuple[float, float, float]] = [(0.0, 0.0, 0.0)] * robot_count
        self._contact_bodies = list(self.static_ids)  # in world.static_shapes order
        self._static_bounds = broadphase.StaticBounds(with_obstacles)
        self._walls = raycast.boxes(raycast.wall_rows(), [])
        self._obstacle_rows = raycast.obstacle_rows(with_obstacles)
        self._cylinders = raycast.cylinders(with_obstacles)
        self._ray_boxes: raycast.Boxes | None = None  # obstacles and robots as placed; None once a robot moves
        # The cylinders alone, built as above, for the lidar rays `raycast` leaves to Bullet:
        # Bullet tests every body on its own, so its answer for a cylinder is the same here.
        cylinders = [s for s in world.static_shapes(with_obstacles) if isinstance(s, world.Cylinder)]
        self._cylinder_client = pb.connect(pb.DIRECT) if cylinders else -1
        for shape in cylinders:
            cc = self._cylinder_client
            col = pb.createCollisionShape(pb.GEOM_CYLINDER, radius=shape.radius, height=shape.height, physicsClientId=cc)
            pb.createMultiBody(0.0, col, -1, (shape.cx, shape.cy, shape.height / 2.0), _quat(0.0), physicsClientId=cc)
        self._item_vis = {
            colour: pb.createVisualShape(pb.GEOM_SPHERE, radius=world.ITEM_DIAMETER / 2, rgbaColor=[*rgb, 1.0], physicsClientId=c)
            for colour, rgb in ITEM_RGB.items()
        }
        self.item_bodies: dict[int, int] = {}
        self._item_colour: dict[int, str] = {}
        self._item_places: dict[int, tuple[float, float, bool]] = {}  # place_item's arguments
        # Item scene only: the bodies that can hide an item (obstacles; robots are added on
        # use), and whether the renderer draws each of those and each item, and in what colour.
        self._obstacles: list[tuple[int, world.Box | world.Cylinder]] = []
        self._drawn: dict[int, bool] = {}
        self._rgba: dict[int, list[float]] = {}
        vfov = 2.0 * math.atan(math.tan(world.CAMERA_HFOV / 2) * world.CAMERA_HEIGHT / world.CAMERA_WIDTH)
        self._projection = pb.computeProjectionMatrixFOV(
            math.degrees(vfov), world.CAMERA_WIDTH / world.CAMERA_HEIGHT, NEAR, FAR, physicsClientId=c
        )
        self._scene: Arena | None = None  # what can hide an item, for windowed renders (_item_scene)
        angles = np.arange(world.LIDAR_SAMPLES) * (2.0 * math.pi / world.LIDAR_SAMPLES)
        self._lidar_angles = angles

    def _visual_box(self, centre: Sequence[float], half: Sequence[float], rgb: Sequence[float]) -> int:
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=list(half), rgbaColor=[*rgb, 1.0], physicsClientId=self.client)
        return int(pb.createMultiBody(0.0, -1, vis, list(centre), physicsClientId=self.client))

    def close(self) -> None:
        if self._scene is not None:
            self._scene.close()
            self._scene = None
        if self.client >= 0:
            pb.disconnect(physicsClientId=self.client)
            if self._cylinder_client >= 0:
                pb.disconnect(physicsClientId=self._cylinder_client)
            self.client = -1

    # --- robots ---------------------------------------------------------------------------

    def place_robot(self, index: int, x: float, y: float, yaw: float) -> None:
        pb.resetBasePositionAndOrientation(self.robot_ids[index], (x, y, 0.0), _quat(yaw), physicsClientId=self.client)
        self._poses[index] = (x, y, yaw)
        self._ray_boxes = None

    def contact(self, index: int, reach: float) -> tuple[float, tuple[float, float, float] | None]:
        """Smallest body distance [m] of robot `index` to anything within `reach` [m] (inf if
        none), and the contact normal pointing from that obstacle towards the robot.

        pybullet measures only the bodies `broadphase` cannot rule out, nearest bound first,
        until the rest cannot beat the best found; ties go to the earlier body in static then
        robot order, and to Bullet's first point, so the result is `contact_bullet`'s."""
        body = self.robot_ids[index]
        cx, cy = broadphase.body_centre(*self._poses[index])
        radius = broadphase.BODY_RADIUS
        limit = reach + radius + broadphase.SLACK
        # (bound on the distance from the body centre [m], order, body id)
        candidates = [(b, k, self._contact_bodies[k]) for b, k in self._static_bounds.within(cx, cy, limit)]
        for k, other in enumerate(self.robot_ids):
            if k != index:
                ox, oy = broadphase.body_centre(*self._poses[k])
                b = math.hypot(cx - ox, cy - oy) - radius
                if b <= limit:
                    candidates.append((b, len(self._contact_bodies) + k, other))
        candidates.sort()
        best: tuple[float, int, int] | None = None  # (distance [m], order, point index)
        normal: tuple[float, float, float] | None = None
        for bound, order, other in candidates:
            if best is not None and bound - radius - broadphase.SLACK > best[0]:
                break
            for n, point in enumerate(pb.getClosestPoints(body, other, reach, physicsClientId=self.client)):
                key = (float(point[8]), order, n)
                if best is None or key < best:
                    best = key
                    # point[7] is the normal on B pointing towards A (the robot).
                    normal = (float(point[7][0]), float(point[7][1]), float(point[7][2]))
        return (math.inf, None) if best is None else (best[0], normal)

    def contact_bullet(self, index: int, reach: float) -> tuple[float, tuple[float, float, float] | None]:
        """`contact` asking pybullet about every body (the reference the broad phase keeps to)."""
        body = self.robot_ids[index]
        best = math.inf
        normal: tuple[float, float, float] | None = None
        for other in (*self.static_ids, *self.robot_ids):
            if other == body:
                continue
            for point in pb.getClosestPoints(body, other, reach, physicsClientId=self.client):
                if point[8] < best:
                    best = float(point[8])
                    # point[7] is the normal on B pointing towards A (the robot).
                    normal = (float(point[7][0]), float(point[7][1]), float(point[7][2]))
        return best, normal

    # --- items ----------------------------------------------------------------------------

    def add_item(self, item_id: int, colour: str) -> None:
        self.item_bodies[item_id] = pb.createMultiBody(
            0.0, -1, self._item_vis[colour], (0.0, 0.0, HIDDEN_Z), physicsClientId=self.client
        )
        self._item_colour[item_id] = colour
        self._item_places[item_id] = (0.0, 0.0, False)

    def place_item(self, item_id: int, x: float, y: float, visible: bool) -> None:
        z = world.ITEM_Z if visible else HIDDEN_Z
        pb.resetBasePositionAndOrientation(self.item_bodies[item_id], (x, y, z), _quat(0.0), physicsClientId=self.client)
        self._item_places[item_id] = (x, y, visible)

    # --- rays -----------------------------------------------------------------------------

    def ray_fractions(self, starts: FloatArray, ends: FloatArray) -> FloatArray:
        """Hit fraction along each ray from starts[i] to ends[i]; 1.0 where nothing is hit.
        Items have no collision shape, so rays see walls, obstacles and robots only."""
        return _ray_test(self.client, starts, ends)

    def _replay_boxes(self) -> raycast.Boxes:
        if self._ray_boxes is None:
            self._ray_boxes = raycast.boxes(self._obstacle_rows, raycast.robot_rows(self._poses))
        return self._ray_boxes

    def _lidar_fractions(self, starts: FloatArray, ends: FloatArray, yaw: float) -> FloatArray:
        """`raycast.fan_fractions` over the boxes, and Bullet's over the cylinders for the rays
        that come near one."""
        out = raycast.fan_fractions(starts, ends, yaw, self._walls, self._replay_boxes())
        ask = raycast.near_cylinders(starts, ends, self._cylinders) <= out
        if ask.any():
            out[ask] = np.minimum(out[ask], _ray_test(self._cylinder_client, starts[ask], ends[ask]))
        return out

    def lidar(self, pose: tuple[float, float, float], noise: FloatArray | None = None) -> list[float | None]:
        """360 ranges [m] from the lidar mount, counter-clockwise from straight ahead; None
        outside range_min..range_max. The ray origin lies inside the robot's own box, which
        is not reported, so a robot never sees itself.

        The ranges are Bullet's (`lidar_bullet`'s, with the robot's own body out of the way),
        from `raycast`'s replay of its ray test. (The fast camera's occlusion rays stay with
        pybullet: they are short and few, and there Bullet costs less than the replay.)

        noise: a range offset [m] per ray, added to the rays that returned and clamped to
        range_min..range_max, as Gazebo's ray sensor applies its noise; rays that returned
        nothing stay None. None leaves the ranges exact."""
        rmin, rmax = world.LIDAR_RANGE
        starts, ends = raycast.lidar_rays(pose, self._lidar_angles)
        ranges = self._lidar_fractions(starts, ends, pose[2]) * rmax
        returned = (rmin <= ranges) & (ranges < rmax - 1e-6)
        valid: list[bool] = returned.tolist()
        if noise is not None:
            ranges = np.where(returned, np.clip(ranges + noise, rmin, rmax), ranges)
        rounded: list[float] = raycast.round_ranges(ranges, 4).tolist()
        return [r if ok else None for r, ok in zip(rounded, valid, strict=True)]

    def lidar_bullet(self, pose: tuple[float, float, float]) -> list[float | None]:
        """`lidar` from pybullet's ray test alone, as it was: the reference the replay keeps
        to. Bullet usually ignores the robot's own body around the ray origin; at some poses
        it reports it at range 0 instead (then None)."""
        rmin, rmax = world.LIDAR_RANGE
        starts, ends = raycast.lidar_rays(pose, self._lidar_angles)
        ranges = self.ray_fractions(starts, ends) * rmax
        return [round(float(r), 4) if rmin <= r < rmax - 1e-6 else None for r in ranges]

    # --- camera ---------------------------------------------------------------------------

    @staticmethod
    def camera_pose(pose: tuple[float, float, float]) -> tuple[float, float, float, float]:
        """World position (x, y, z) [m] and yaw [rad] of the camera of a robot at `pose`."""
        x, y, yaw = pose
        cx, cy, cz = world.CAMERA_POSITION
        c, s = math.cos(yaw), math.sin(yaw)
        return (x + c * cx - s * cy, y + s * cx + c * cy, cz, yaw)

    def render(self, pose: tuple[float, float, float], rect: Rect = FULL) -> npt.NDArray[np.uint8]:
        """The robot camera's RGB image (480 x 640 x 3, row 0 at the top), or the `rect` part of
        it: the same pixels, rendered through an off-centre frustum over that rectangle."""
        return self._render(pose, rect, segmentation=False)[0]

    def _render(
        self, pose: tuple[float, float, float], rect: Rect, segmentation: bool
    ) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.int32] | None]:
        """`render`, and with `segmentation` the body id each pixel shows (-1 for none)."""
        ex, ey, ez, yaw = self.camera_pose(pose)
        view = pb.computeViewMatrix(
            (ex, ey, ez), (ex + math.cos(yaw), ey + math.sin(yaw), ez), (0.0, 0.0, 1.0), physicsClientId=self.client
        )
        projection = self._projection if rect == FULL else window_projection(self._projection, rect)
        _, _, rgba, _, seg = pb.getCameraImage(
            rect.width,
            rect.height,
            view,
            projection,
            lightDirection=(0.4, 0.3, 1.0),
            shadow=0,
            lightAmbientCoeff=0.6,
            lightDiffuseCoeff=0.4,
            lightSpecularCoeff=0.0,
            renderer=pb.ER_TINY_RENDERER,
            flags=0 if segmentation else pb.ER_NO_SEGMENTATION_MASK,
            physicsClientId=self.client,
        )
        image = np.asarray(rgba, dtype=np.uint8).reshape(rect.height, rect.width, 4)
        bodies = np.asarray(seg, dtype=np.int32).reshape(rect.height, rect.width) if segmentation else None
        return np.ascontiguousarray(image[:, :, :3]), bodies

    def _items_in_view(self) -> tuple[list[int], FloatArray]:
        """Ids and world centres (N x 3) [m] of the items placed above the floor."""
        ids = [item_id for item_id, (_, _, visible) in self._item_places.items() if visible]
        centres = [(self._item_places[i][0], self._item_places[i][1], world.ITEM_Z) for i in ids]
        return ids, np.array(centres, dtype=np.float64).reshape(-1, 3)

    def item_centres(self) -> FloatArray:
        """World centres (N x 3) [m] of the item spheres above the floor, as placed."""
        return self._items_in_view()[1]

    def _item_scene(self) -> Arena:
        """A second client holding only the bodies that can be in front of an item as seen from
        a camera in the arena: obstacles, robots and the items. The floor, home patch and walls
        never are (the camera is above the floor and every item; the items lie inside the walls'
        convex interior, and a camera pushed into a wall looks out of it), so rendering without
        them leaves every item pixel as it is and saves their costly fill (the floor costs most
        of a frame). Robot and item poses are copied over when they changed since the last use."""
        if self._scene is None:
            scene = Arena(len(self.robot_ids), self.with_obstacles)
            c = scene.client
            keep = set(scene.robot_ids)
            keep.update(
                i
                for i, s in zip(scene.static_ids, world.static_shapes(self.with_obstacles), strict=True)
                if s not in world.walls()
            )
            for uid in [pb.getBodyUniqueId(n, physicsClientId=c) for n in range(pb.getNumBodies(physicsClientId=c))]:
                if uid not in keep:
                    pb.removeBody(uid, physicsClientId=c)
            scene._obstacles = [
                (i, s)
                for i, s in zip(scene.static_ids, world.static_shapes(self.with_obstacles), strict=True)
                if s not in world.walls()
            ]
            for body, shape in scene._obstacles:
                scene._rgba[body] = [*shape.colour, 1.0]
            for body in scene.robot_ids:
                scene._rgba[body] = [*MAGENTA, 1.0]
            scene._drawn = dict.fromkeys(scene._rgba, True)
            self._scene = scene
        scene = self._scene
        for item_id, colour in self._item_colour.items():
            if item_id not in scene.item_bodies:
                scene.add_item(item_id, colour)
                scene._rgba[scene.item_bodies[item_id]] = [*ITEM_RGB[colour], 1.0]
                scene._drawn[scene.item_bodies[item_id]] = True
        for index, pose in enumerate(self._poses):
            if scene._poses[index] != pose:
                scene.place_robot(index, *pose)
        for item_id, place in self._item_places.items():
            if scene._item_places[item_id] != place:
                scene.place_item(item_id, *place)
        return scene

    def _draw_only(self, bodies: set[int] | None) -> None:
        """Item scene: the renderer draws `bodies` (None: all) of the items and occluders and
        skips the others (TinyRenderer skips a shape whose alpha is 0; every drawn body costs
        it, even out of view, and every pixel it covers costs more than an empty one)."""
        for body, drawn in self._drawn.items():
            wanted = bodies is None or body in bodies
            if drawn != wanted:
                rgba = self._rgba[body] if wanted else [*self._rgba[body][:3], 0.0]
                pb.changeVisualShape(body, -1, rgbaColor=rgba, physicsClientId=self.client)
                self._drawn[body] = wanted

    def _occluders_within(self, eye: Sequence[float], reach: float) -> set[int]:
        """Item scene: the obstacles and robots some point of which lies within `reach` [m] of
        `eye` (the others are farther than everything nearer than `reach`: they cannot hide it)."""
        bx, by = world.BODY_SIZE
        robots = [
            (body, world.Box(*broadphase.body_centre(*pose), bx / 2, by / 2, pose[2], world.BODY_HEIGHT, MAGENTA, "robot"))
            for body, pose in zip(self.robot_ids, self._poses, strict=True)
        ]
        x, y, z = (np.array([v]) for v in eye)
        near = set()
        for body, shape in (*self._obstacles, *robots):
            across = max(0.0, float(shape.sdf(x, y)[0]))
            up = max(0.0, float(z[0]) - shape.height, -float(z[0]))
            if math.hypot(across, up) <= reach:
                near.add(body)
        return near

    def _windowed(
        self, pose: tuple[float, float, float], stats: RenderStats
    ) -> tuple[tuple[float, float, float, float], FloatArray, Renderer]:
        start = stats.clock()
        scene = self._item_scene()
        ids, centres = self._items_in_view()
        camera = self.camera_pose(pose)
        eye = np.array(camera[:3])

        def draw(rect: Rect, items: Sequence[int] | None) -> npt.NDArray[np.uint8]:
            if items is None:
                scene._draw_only(None)
            else:
                # Only occluders nearer than the window's farthest item point can change its
                # item pixels; in the others' pixels an item colour never shows either way.
                reach = float(np.linalg.norm(centres[list(items)] - eye, axis=1).max()) + world.ITEM_DIAMETER / 2
                bodies = {scene.item_bodies[ids[i]] for i in items}
                scene._draw_only(bodies | scene._occluders_within(camera[:3], reach + OCCLUDER_SLACK))
            return scene.render(pose, rect)

        stats.sync += stats.clock() - start
        return camera, centres, draw

    def _scene_hints(self, pose: tuple[float, float, float], camera: tuple[float, float, float, float]) -> SceneHints:
        """What the item scene knows for `render_frame` about the frame of a robot at `pose`."""
        scene = self._item_scene()
        ids, centres = self._items_in_view()
        eye = np.array(camera[:3])
        radius = world.ITEM_DIAMETER / 2
        own = {body for body, p in zip(scene.robot_ids, scene._poses, strict=True) if p == pose and OWN_BODY_BEHIND}

        def farthest(items: Sequence[int]) -> float:
            """Distance [m] from the camera beyond which nothing can hide a point of `items`."""
            return float(np.linalg.norm(centres[list(items)] - eye, axis=1).max()) + radius + OCCLUDER_SLACK

        def unhidden(i: int, split: Split) -> bool:
            """Nothing but sphere `i` itself (and the robot's own body) can hide a part of it:
            no obstacle or robot comes as close as its farthest point, and no other item that
            does has an image overlapping its own (or is at the camera plane)."""
            reach = farthest([i])
            rects = dict(split.rects)
            mine = rects.get(i)
            closest = np.linalg.norm(centres - eye, axis=1) - radius
            for j in np.flatnonzero(closest <= reach).tolist():
                theirs = rects.get(j)
                if j != i and (j in split.near or mine is None or (theirs is not None and theirs.touches(mine))):
                    return False
            return not scene._occluders_within(camera[:3], reach) - own

        def skippable(split: Split) -> set[int]:
            # A near sphere's drawn part (the polyhedron, clipped by TinyRenderer at the near
            # plane) is convex, so is its image; that reaches beyond the image border when the
            # section of the ball it holds by the near plane is wide enough (the section's point
            # farthest from the axis, at least its radius off it, lands past the border).
            beyond = (world.CAMERA_WIDTH / 2 + CUT_BEYOND) * NEAR / world.FOCAL_LENGTH
            fwd = detection.to_camera(camera, centres)[:, 0]
            wide = [i for i in split.near if (INRADIUS_SHARE * radius) ** 2 - (NEAR - float(fwd[i])) ** 2 >= beyond**2]
            return {i for i in (*wide, *split.cut) if unhidden(i, split)}

        def draw(rect: Rect, items: Sequence[int], near: Sequence[int]) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.bool_]]:
            shown = [*items, *near]
            bodies = {scene.item_bodies[ids[i]] for i in shown}
            scene._draw_only(bodies | scene._occluders_within(camera[:3], farthest(shown)))
            pixels, seg = scene._render(pose, rect, segmentation=True)
            assert seg is not None
            return pixels, np.isin(seg, [scene.item_bodies[ids[i]] for i in near])

        def colour(i: int) -> tuple[int, int, int]:
            r, g, b = (round(255 * c) for c in ITEM_RGB[self._item_colour[ids[i]]])
            return (r, g, b)

        return SceneHints(skippable, draw, unhidden, colour)

    def render_items(self, pose: tuple[float, float, float], stats: RenderStats | None = None) -> npt.NDArray[np.uint8] | None:
        """An image on which `detection.detect_items` finds what it finds on `render(pose)`, for
        a fraction of the cost: None when no item can be in view; else the windows around the
        items (or, where windows do not pay, the whole frame) rendered from the item scene
        (`_item_scene`: same item pixels, no floor or walls; in each window only the items
        whose image lies in it) on a floor-grey canvas."""
        stats = stats if stats is not None else RenderStats()
        camera, centres, draw = self._windowed(pose, stats)
        return windowed_image(camera, centres, world.ITEM_DIAMETER / 2, draw, stats)

    def item_detections(self, pose: tuple[float, float, float], stats: RenderStats | None = None) -> list[Detection]:
        """`detection.detect_items(render(pose))` from `render_items`' windows: the detector's
        colour masks computed on the windows alone and traced in their bounding rectangle. What
        the detector drops anyway is left out (items at the camera plane or cut by the image
        border that nothing can hide), and the inside of a big item nothing can hide is filled
        with its colour, not rendered (`_scene_hints`, `render.SceneHints`)."""
        stats = stats if stats is not None else RenderStats()
        camera, centres, draw = self._windowed(pose, stats)
        near = self._scene_hints(pose, camera)
        return windowed_detections(camera, centres, world.ITEM_DIAMETER / 2, draw, stats, near=near)
