"""The windowed render camera: the same detections as the full-frame render for a fraction of
the pixels. Real pybullet, real OpenCV."""

from __future__ import annotations

import base64
import math
import random
from collections import Counter
from collections.abc import Iterator, Sequence

import cv2
import numpy as np
import pybullet as pb
import pytest
from pydantic import BaseModel

from bus_schema import world
from bus_schema.messages import CameraFrame, ItemList
from simulator import detection, render
from simulator.arena import FLOOR_GREY, MAGENTA
from simulator.detection import detect_items
from simulator.engine import SimConfig, Simulation
from simulator.render import FULL, Rect
from simulator.service import Publisher, Settings

RADIUS = world.ITEM_DIAMETER / 2
SEEDS, ROUNDS = range(4), 20  # 240 frames, about 20 s
W, H = world.CAMERA_WIDTH, world.CAMERA_HEIGHT


def free_pose(rng: random.Random, taken: list[tuple[float, float, float]], gap: float = 0.5) -> tuple[float, float, float]:
    while True:
        x, y = rng.uniform(-3.8, 2.8), rng.uniform(-2.8, 2.8)
        if world.distance_to_static(x, y) > 0.3 and all(math.hypot(x - a, y - b) > gap for a, b, _ in taken):
            return (x, y, rng.uniform(-math.pi, math.pi))


@pytest.fixture(scope="module")
def sim() -> Iterator[Simulation]:
    s = Simulation(SimConfig(robots=3, seed=3, camera="render"))
    yield s
    s.close()


class TestWindows:
    def test_the_full_rectangle_keeps_the_projection(self, sim: Simulation) -> None:
        """The window projection of the whole image is the camera's own projection matrix."""
        assert np.allclose(render.window_projection(sim.arena._projection, FULL), sim.arena._projection, atol=1e-6)

    def test_a_window_renders_the_full_frames_pixels(self, sim: Simulation) -> None:
        """A window rendered through the off-centre frustum holds the full frame's pixels in its
        rectangle (TinyRenderer's shading may round an item pixel's intensity by 1, never its
        colour class), at odd offsets and sizes, including the image corners."""
        sim.teleport("robot1", (-2.0, 0.3, 0.2))
        pose = sim.robot("robot1").pose
        full = sim.arena.render(pose)
        for rect in (Rect(0, 0, 37, 23), Rect(101, 203, 230, 291), Rect(333, 150, 640, 480), Rect(5, 400, 639, 479)):
            window = sim.arena.render(pose, rect)
            part = full[rect.y0 : rect.y1, rect.x0 : rect.x1]
            assert window.shape == part.shape
            assert np.abs(window.astype(int) - part.astype(int)).max() <= 1
            assert (np.any(window != part, axis=2)).mean() < 1e-3
            assert (render.item_coloured(window) == render.item_coloured(part)).all()

    def test_touching_rectangles_merge_and_distant_ones_stay_apart(self) -> None:
        """Overlapping or adjacent windows become one; far apart ones are rendered separately."""
        a, b, c = Rect(10, 10, 50, 50), Rect(50, 20, 90, 40), Rect(400, 300, 440, 340)
        merged = render.merge_rects([a, b, c], slack=0)
        assert merged == [Rect(10, 10, 90, 50), c]
        assert all(not p.touches(q) for i, p in enumerate(merged) for q in merged[i + 1 :])

    def test_sphere_windows_are_the_exact_image_bounds(self) -> None:
        """Without margin, a sphere's window holds the pinhole image of every point of its
        surface and is at most 2 px wider on each side than the sampled extremes."""
        rng = random.Random(7)
        phi, theta = np.meshgrid(np.linspace(0, 2 * math.pi, 181), np.linspace(0, math.pi, 91))
        sphere = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=-1)
        surface = RADIUS * sphere.reshape(-1, 3)
        checked = 0
        for _ in range(300):
            cam = (rng.uniform(-3, 2), rng.uniform(-2, 2), world.CAMERA_POSITION[2], rng.uniform(-math.pi, math.pi))
            centre = np.array([[cam[0] + rng.uniform(-2, 2), cam[1] + rng.uniform(-2, 2), world.ITEM_Z]])
            rects = render.sphere_rects(cam, centre, RADIUS, margin=0)
            pc = detection.to_camera(cam, centre + surface)
            if rects is None or not rects or (pc[:, 0] <= 0.01).any():
                continue
            u = W / 2 - detection.F * pc[:, 1] / pc[:, 0] + detection.PIXEL_OFFSET[0]
            v = H / 2 - detection.F * pc[:, 2] / pc[:, 0] + detection.PIXEL_OFFSET[1]
            (r,) = rects
            inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
            if not inside.any():
                continue
            assert r.x0 <= max(0, math.floor(u.min())) and r.x1 >= min(W, math.floor(u.max()) + 1), (r, u.min(), u.max())
            assert r.y0 <= max(0, math.floor(v.min())) and r.y1 >= min(H, math.floor(v.max()) + 1), (r, v.min(), v.max())
            assert r.x0 >= min(W, max(0, u.min())) - 2 and r.x1 <= max(0, min(W, u.max())) + 3, (r, u.min(), u.max())
            assert r.y0 >= min(H, max(0, v.min())) - 2 and r.y1 <= max(0, min(H, v.max())) + 3, (r, v.min(), v.max())
            checked += 1
        assert checked > 30

    def test_an_inner_rectangle_shows_its_unhidden_sphere_only(self, sim: Simulation) -> None:
        """Every pixel of a big, unhidden sphere's inner rectangle shows that sphere's colour in
        the full frame, so filling it instead of rendering it changes no mask."""
        rng = random.Random(29)
        centres = sim.arena.item_centres()
        colours = [item.colour for item in sim.rules.items if item.held_by is None]
        checked = 0
        for _ in range(60):
            pose = close_up_pose(rng, [(float(x), float(y)) for x, y, _ in centres], [])
            sim.teleport("robot1", pose)
            cam = sim.arena.camera_pose(pose)
            hints = sim.arena._scene_hints(pose, cam)
            split = render.split_rects(cam, centres, RADIUS)
            image = None
            for i, _ in split.rects:
                q = render.inner_rect(cam, centres[i], RADIUS)
                if q is None or not hints.unhidden(i, split):
                    continue
                image = sim.arena.render(pose) if image is None else image
                hsv = cv2.cvtColor(image[q.y0 : q.y1, q.x0 : q.x1], cv2.COLOR_RGB2HSV)
                assert (detection.colour_mask(hsv, colours[i]) > 0).all(), (pose, i, q)
                checked += 1
        assert checked >= 10

    def test_each_sphere_in_view_is_drawn_in_the_one_window_holding_its_image(self, sim: Simulation) -> None:
        """A window lists exactly the spheres whose image rectangle lies in it, and every
        sphere with a rectangle is listed once: the spheres left out have no pixel there."""
        rng = random.Random(17)
        centres = sim.arena.item_centres()
        checked = 0
        for _ in range(200):
            pose = free_pose(rng, [])
            cam = sim.arena.camera_pose(pose)
            windows = render.plan(cam, centres, RADIUS)
            indexed = render.indexed_rects(cam, centres, RADIUS)
            if not windows or indexed is None:
                continue
            listed = sorted(i for w in windows for i in w.items)
            assert listed == sorted(i for i, _ in indexed)
            for w in windows:
                for i, r in indexed:
                    inside = w.rect.x0 <= r.x0 and r.x1 <= w.rect.x1 and w.rect.y0 <= r.y0 and r.y1 <= w.rect.y1
                    assert (i in w.items) == inside
            checked += 1
        assert checked > 50

    def test_spheres_out_of_view_need_no_render_and_one_at_the_camera_the_full_frame(self) -> None:
        """Behind the camera or outside the field of view: no window; at the camera plane: None."""
        cam = (0.0, 0.0, world.CAMERA_POSITION[2], 0.0)
        behind = np.array([[-1.0, 0.0, world.ITEM_Z], [0.5, 1.5, world.ITEM_Z], [0.03, 0.3, world.ITEM_Z]])
        assert render.plan_windows(cam, behind, RADIUS) == []
        assert render.plan_windows(cam, np.array([[0.07, 0.0, world.ITEM_Z]]), RADIUS) is None
        assert render.plan_windows(cam, np.array([[0.03, 0.06, world.ITEM_Z]]), RADIUS) is None


class TestWindowedImage:
    CAM = (0.0, 0.0, world.CAMERA_POSITION[2], 0.0)
    ITEM = np.array([[1.0, 0.2, world.ITEM_Z]])

    def run(self, full: np.ndarray) -> tuple[np.ndarray | None, render.RenderStats, list[Rect]]:
        asked: list[Rect] = []

        def fake(rect: Rect, items: Sequence[int] | None) -> np.ndarray:
            asked.append(rect)
            assert items == ((0,) if rect != FULL else None)
            return full[rect.y0 : rect.y1, rect.x0 : rect.x1].copy()

        stats = render.RenderStats()
        image = render.windowed_image(self.CAM, self.ITEM, RADIUS, fake, stats)
        first = list(asked)
        assert render.windowed_detections(self.CAM, self.ITEM, RADIUS, fake) == detect_items(full)
        return image, stats, first

    def test_windows_are_pasted_on_grey(self) -> None:
        """An item inside its window is pasted at its place; everything else is floor grey."""
        (rect,) = render.plan_windows(self.CAM, self.ITEM, RADIUS) or []
        full = np.full((H, W, 3), 200, dtype=np.uint8)
        cv2.circle(full, ((rect.x0 + rect.x1) // 2, (rect.y0 + rect.y1) // 2), 10, (255, 0, 0), -1)
        image, stats, asked = self.run(full)
        assert image is not None and asked == [rect] and stats.windowed == 1
        assert (image[rect.y0 : rect.y1, rect.x0 : rect.x1] == full[rect.y0 : rect.y1, rect.x0 : rect.x1]).all()
        assert (image[: rect.y0] == render.CANVAS_GREY).all()
        assert detect_items(image) == detect_items(full)

    def test_a_blob_cut_by_a_window_edge_falls_back_to_the_full_frame(self) -> None:
        """A blob running over a window's edge inside the image makes it render the full frame."""
        (rect,) = render.plan_windows(self.CAM, self.ITEM, RADIUS) or []
        full = np.full((H, W, 3), 128, dtype=np.uint8)
        cv2.circle(full, (rect.x1, (rect.y0 + rect.y1) // 2), 15, (0, 255, 0), -1)
        image, stats, asked = self.run(full)
        assert asked == [rect, FULL] and stats.fallback == 1
        assert image is not None and (image == full).all()


class TestMaskParts:
    def test_tracing_a_part_of_the_masks_finds_what_the_whole_image_finds(self) -> None:
        """detect_in_masks on the masks of the part of an image holding every coloured pixel,
        placed at its origin, reports what detect_items reports on the whole image, in the same
        order: discs of each colour, touching ones, ones cut by the image border."""
        rng = random.Random(23)
        for n in range(60):
            image = np.full((H, W, 3), render.CANVAS_GREY, dtype=np.uint8)
            for _ in range(rng.randint(1, 6)):
                rgb = rng.choice([(255, 0, 0), (0, 255, 0), (0, 0, 255), (200, 0, 10)])
                cv2.circle(image, (rng.randint(-20, W + 20), rng.randint(-20, H + 20)), rng.randint(5, 60), rgb, -1)
            coloured = render.item_coloured(image)
            if not coloured.any():
                continue
            rows, cols = np.nonzero(coloured)
            # The part's bounding rectangle, grown by a random margin (its own border holds no
            # coloured pixel unless it is the image's).
            x0, y0 = max(0, cols.min() - rng.randint(1, 9)), max(0, rows.min() - rng.randint(1, 9))
            x1, y1 = min(W, cols.max() + 1 + rng.randint(1, 9)), min(H, rows.max() + 1 + rng.randint(1, 9))
            part = detection.colour_masks(np.ascontiguousarray(image[y0:y1, x0:x1]))
            assert detection.detect_in_masks([np.ascontiguousarray(m) for m in part], (x0, y0)) == detect_items(image), n


class TestSkippedSpheres:
    def test_blobs_holding_a_marked_pixel_are_dropped_and_others_kept(self) -> None:
        """drop_touching removes the 8-connected blobs with a marked pixel (a diagonal step
        connects), whole, and leaves the other blobs as they are."""
        mask = np.zeros((40, 60), dtype=np.uint8)
        cv2.circle(mask, (10, 10), 6, 255, -1)
        cv2.circle(mask, (40, 20), 8, 255, -1)
        mask[30, 10] = mask[31, 11] = 255  # two pixels touching diagonally
        marked = np.zeros(mask.shape, dtype=bool)
        marked[10, 10] = marked[31, 11] = True
        out = render.drop_touching(mask, marked)
        assert not out[:20, :20].any() and not out[30, 10] and not out[31, 11]
        assert (out[10:30, 30:50] == mask[10:30, 30:50]).all() and out[20, 40] == 255
        assert render.drop_touching(mask, np.zeros(mask.shape, dtype=bool)) is mask


class TestSceneColours:
    def test_no_scene_colour_passes_a_threshold(self) -> None:
        """Floor grey, white obstacles and sky, cyan, yellow and magenta pass no colour mask at
        any shading intensity the renderer produces, so a frame without items has no blob."""
        base = [FLOOR_GREY, world.WHITE, world.CYAN, world.YELLOW, MAGENTA]
        shades = np.linspace(0.05, 1.0, 96)
        pixels = np.array([[[round(255 * k * c) for c in rgb] for k in shades] for rgb in base], dtype=np.uint8)
        assert not render.item_coloured(pixels).any()

    def test_frames_without_items_have_no_item_coloured_pixel(self, sim: Simulation) -> None:
        """Full renders with every item parked under the floor, in front of walls (cyan home
        wall and patch, yellow walls), obstacles and robots, pass no colour mask anywhere."""
        arena = sim.arena
        for item_id in arena.item_bodies:
            arena.place_item(item_id, 0.0, 0.0, visible=False)
        rng = random.Random(11)
        try:
            for n in range(12):
                taken: list[tuple[float, float, float]] = []
                for rid in sim.robot_ids:
                    taken.append(free_pose(rng, taken))
                    sim.teleport(rid, taken[-1])
                x, y, _ = taken[0]
                # Half of them look at another robot from close by.
                yaw = math.atan2(taken[1][1] - y, taken[1][0] - x) if n % 2 else taken[0][2]
                image = arena.render((x, y, yaw))
                assert not render.item_coloured(image).any()
                assert arena.render_items((x, y, yaw)) is None
        finally:
            sim._sync_items()

    def test_a_sphere_around_the_camera_is_not_drawn(self, sim: Simulation) -> None:
        """With the camera well inside an item (a robot parked over it) no pixel of it shows,
        whatever the view: the windowed camera leaves such a sphere out."""
        arena = sim.arena
        rng = random.Random(13)
        item = next(iter(arena.item_bodies))
        for item_id in arena.item_bodies:
            arena.place_item(item_id, 0.0, 0.0, visible=False)
        try:
            for _ in range(16):
                pose = free_pose(rng, [])
                sim.teleport("robot1", pose)
                cam = arena.camera_pose(pose)
                offset = np.array([rng.gauss(0, 1) for _ in range(3)])
                offset *= rng.uniform(0.0, render.INSIDE_INVISIBLE * RADIUS) / np.linalg.norm(offset)
                centre = np.array(cam[:3]) + offset
                body = arena.item_bodies[item]
                pb.resetBasePositionAndOrientation(body, centre.tolist(), (0, 0, 0, 1), physicsClientId=arena.client)
                assert not render.item_coloured(arena.render(pose)).any()
                assert render.plan_windows(cam, centre[None, :], RADIUS) == []
        finally:
            sim._sync_items()


def scene_round(sim: Simulation, rng: random.Random) -> None:
    """A random situation: items visible or held, robots anywhere, often looking at an item from
    any distance (close ones fill the frame or cross the border), sometimes with another robot
    in between (occlusion), sometimes at random."""
    for item in sim.rules.items:
        sim.arena.place_item(item.item_id, item.x, item.y, visible=rng.random() < 0.85)
    taken: list[tuple[float, float, float]] = []
    for rid in sim.robot_ids:
        x, y, yaw = free_pose(rng, taken)
        roll = rng.random()
        if roll < 0.25:  # close up to an item
            target = rng.choice(sim.rules.items)
            for _ in range(20):
                dist, bearing = rng.uniform(0.12, 0.7), rng.uniform(-math.pi, math.pi)
                px, py = target.x - dist * math.cos(bearing), target.y - dist * math.sin(bearing)
                if world.distance_to_static(px, py) > 0.3 and all(math.hypot(px - a, py - b) > 0.5 for a, b, _ in taken):
                    x, y, yaw = px, py, bearing + rng.uniform(-0.5, 0.5)
                    break
        elif roll < 0.85:
            target = rng.choice(sim.rules.items)
            yaw = math.atan2(target.y - y, target.x - x) + rng.uniform(-0.6, 0.6)
        taken.append((x, y, yaw))
        sim.teleport(rid, (x, y, yaw))
    if rng.random() < 0.3:  # put robot2 between robot1 and what it looks at
        x, y, yaw = taken[0]
        k = rng.uniform(0.4, 1.2)
        bx, by = x + k * math.cos(yaw) + rng.uniform(-0.15, 0.15), y + k * math.sin(yaw) + rng.uniform(-0.15, 0.15)
        if world.distance_to_static(bx, by) > 0.3 and math.hypot(bx - taken[2][0], by - taken[2][1]) > 0.5:
            sim.teleport("robot2", (bx, by, rng.uniform(-math.pi, math.pi)))


def close_up_pose(
    rng: random.Random, items: list[tuple[float, float]], taken: list[tuple[float, float, float]]
) -> tuple[float, float, float]:
    """A robot pose whose camera is 0.05-0.45 m from an item and looks roughly towards it."""
    for _ in range(30):
        ix, iy = rng.choice(items)
        dist, bearing = rng.uniform(0.05, 0.45), rng.uniform(-math.pi, math.pi)
        cx, cy = ix - dist * math.cos(bearing), iy - dist * math.sin(bearing)
        x, y = cx - world.CAMERA_POSITION[0] * math.cos(bearing), cy - world.CAMERA_POSITION[0] * math.sin(bearing)
        if world.distance_to_static(x, y) > 0.25 and all(math.hypot(x - a, y - b) > 0.45 for a, b, _ in taken):
            return (x, y, bearing + rng.uniform(-0.7, 0.7))
    return free_pose(rng, taken)


def situations(sim: Simulation, robot_id: str) -> set[str]:
    """What kinds of case this frame holds, from the analytic discs and ray tests."""
    cam = sim.arena.camera_pose(sim.robot(robot_id).pose)
    centres = sim.arena.item_centres()
    red = [detection.Colour.RED] * len(centres)  # any colour: touching discs count whatever their colours
    discs = detection.project_spheres(cam, centres, RADIUS, red, min_radius=1.0, clip_border=False)
    if render.sphere_rects(cam, centres, RADIUS) is None:
        return {"item at the camera"}
    if not discs:
        return {"no item in view"}
    kinds = set()
    if any(not d.clean for d in discs):
        kinds.add("item cut by the border")
    if any(math.hypot(p.cx - q.cx, p.cy - q.cy) < p.r + q.r + 2 for i, p in enumerate(discs) for q in discs[i + 1 :]):
        kinds.add("items touching in the image")
    k = len(detection.OCCLUSION_SAMPLES)
    ends = np.concatenate([detection.occlusion_points(cam, centres[d.index], RADIUS) for d in discs])
    starts = np.repeat(np.array([cam[:3]]), len(ends), axis=0)
    hidden = (sim.arena.ray_fractions(starts, ends) < 1.0 - 1e-6).reshape(len(discs), k)
    if hidden.any():
        kinds.add("item occluded by an obstacle, wall or robot")
    if any(d.clean and not h.any() and d.r >= detection.MIN_SILHOUETTE_RADIUS for d, h in zip(discs, hidden, strict=True)):
        kinds.add("item in clear view")
    return kinds


@pytest.mark.slow
class TestAgreementWithTheFullFrame:
    def test_windowed_detections_equal_full_frame_detections(self) -> None:
        """Over 4 layouts x 20 random situations x 3 robots (items clear, cut by the border,
        occluded by obstacles and robots, touching each other, at the camera, out of view),
        detect_items on the windowed image reports exactly what it reports on the full frame:
        same x, y, diameter and colour, in the same order."""
        frames, reports, kinds, disagreements, around = 0, 0, Counter[str](), [], 0
        for seed in SEEDS:
            sim = Simulation(SimConfig(robots=3, seed=seed, camera="render"))
            rng = random.Random(1000 + seed)
            try:
                for n in range(ROUNDS):
                    scene_round(sim, rng)
                    for rid in sim.robot_ids:
                        full = detect_items(sim.render(rid))
                        windowed = sim.detect_windowed(rid)
                        frames += 1
                        reports += len(full)
                        kinds.update(situations(sim, rid))
                        if windowed != full:
                            disagreements.append((seed, n, rid, full, windowed))
                stats = sim.render_stats
                assert stats.fallback == 0, stats
                around += stats.around
            finally:
                sim.close()
        print(f"\n{frames} frames, {reports} items reported: {dict(kinds)}; {around} leaving items out")
        print(f"disagreements: {disagreements}")
        assert reports > frames
        assert around >= 10  # frames leaving out items at the camera or cut by the border
        assert min(kinds.values()) >= 5 and len(kinds) == 6, kinds
        assert not disagreements, disagreements

    def test_close_up_frames_leaving_items_out_equal_full_frame_detections(self) -> None:
        """Robots close to an item (at the camera plane, filling or crossing the image border),
        often with others around: the windowed camera, leaving out the items whose blobs touch
        the border, reports exactly what the full frame gives."""
        sim = Simulation(SimConfig(robots=3, seed=5, camera="render"))
        rng = random.Random(77)
        disagreements, frames = [], 0
        try:
            free = [i for i in sim.rules.items if i.held_by is None]
            for n in range(40):
                taken: list[tuple[float, float, float]] = []
                for rid in sim.robot_ids:
                    taken.append(close_up_pose(rng, [(i.x, i.y) for i in free], taken))
                    sim.teleport(rid, taken[-1])
                for rid in sim.robot_ids:
                    full = detect_items(sim.render(rid))
                    frames += 1
                    if sim.detect_windowed(rid) != full:
                        disagreements.append((n, rid, full))
            stats = sim.render_stats
        finally:
            sim.close()
        assert not disagreements, disagreements
        assert stats.around >= frames // 4 and stats.fallback == 0 and stats.filled > 0, stats


class CaptureBus:
    def __init__(self) -> None:
        self.sent: list[tuple[str, BaseModel]] = []

    def publish(self, rel: str, message: BaseModel) -> None:
        self.sent.append((rel, message))


def publisher(sim: Simulation, **flags: bool) -> tuple[Publisher, CaptureBus]:
    settings = Settings(
        robots=3, seed=3, duration=10.0, speed=None, camera="render", camera_rate=10.0, odom_noise=0.0, obstacles=True,
        lag=0.05, stall_timeout=2.0, publish_frames=flags.get("publish_frames", False), await_participants=0,
        await_timeout=1.0, full_frame_render=flags.get("full_frame_render", False),
    )  # fmt: skip
    bus = CaptureBus()
    return Publisher(bus, sim, settings), bus  # type: ignore[arg-type]


class TestPublisher:
    def test_every_render_setting_publishes_the_same_items(self, sim: Simulation) -> None:
        """Windows, --full-frame-render and --publish-frames publish identical item lists, and
        published frames are the full camera image."""
        rng = random.Random(5)
        outputs: dict[str, list[ItemList]] = {}
        frames: list[CameraFrame] = []
        for _ in range(3):
            scene_round(sim, rng)
            for name, flags in (("windows", {}), ("full", {"full_frame_render": True}), ("frames", {"publish_frames": True})):
                out, bus = publisher(sim, **flags)
                out.detections()
                outputs.setdefault(name, []).extend(m for _, m in bus.sent if isinstance(m, ItemList))
                frames.extend(m for _, m in bus.sent if isinstance(m, CameraFrame))
        assert outputs["windows"] == outputs["full"] == outputs["frames"]
        assert sum(len(m.items) for m in outputs["windows"]) > 0
        assert len(frames) == 9
        jpeg = np.frombuffer(base64.b64decode(frames[-1].jpeg_base64), dtype=np.uint8)
        decoded = cv2.cvtColor(cv2.imdecode(jpeg, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        assert np.abs(decoded.astype(int) - sim.render("robot3").astype(int)).mean() < 3.0
