"""Camera detections: the OpenCV pipeline on rendered and synthetic images, the analytic
"fast" camera, and how closely the two agree."""

from __future__ import annotations

import math
import random
import subprocess
import sys
from collections.abc import Iterator

import cv2
import numpy as np
import pytest

from bus_schema import world
from bus_schema.messages import Colour
from simulator import detection
from simulator.detection import Detection, Projection, detect_items, resolve_overlaps
from simulator.engine import SimConfig, Simulation

BGR = {Colour.RED: (0, 0, 255), Colour.GREEN: (0, 255, 0), Colour.BLUE: (255, 0, 0)}


def grey_image() -> np.ndarray:
    return np.full((world.CAMERA_HEIGHT, world.CAMERA_WIDTH, 3), 128, dtype=np.uint8)


def draw_disc(img: np.ndarray, colour: Colour, centre: tuple[int, int], radius: int) -> None:
    r, g, b = {Colour.RED: (255, 0, 0), Colour.GREEN: (0, 255, 0), Colour.BLUE: (0, 0, 255)}[colour]
    cv2.circle(img, centre, radius, (r, g, b), -1)


@pytest.fixture(scope="module")
def lone_ball() -> Iterator[Simulation]:
    """One robot in an empty arena with a single red item under test control."""
    sim = Simulation(SimConfig(robots=1, seed=0, with_obstacles=False))
    for item in sim.rules.items:
        item.held_by = "robot1"  # out of view for the fast camera
        sim.arena.place_item(item.item_id, 0.0, 0.0, visible=False)
    sim.teleport("robot1", (-3.0, 0.0, 0.0))
    yield sim
    sim.close()


def show_ball(sim: Simulation, forward: float, left: float) -> tuple[list[Detection], list[Detection]]:
    """Put item 0 at (forward, left) [m] from the camera; return (render, fast) detections."""
    cam = sim.arena.camera_pose(sim.robots[0].pose)
    item = sim.rules.items[0]
    item.x, item.y, item.held_by, item.colour = cam[0] + forward, cam[1] + left, None, Colour.RED
    sim.arena.place_item(item.item_id, item.x, item.y, visible=True)
    try:
        return detect_items(sim.render("robot1")), sim.detect_fast("robot1")
    finally:
        item.held_by = "robot1"
        sim.arena.place_item(item.item_id, item.x, item.y, visible=False)


class TestPipelineOnSyntheticImages:
    def test_a_disc_is_reported_at_its_centre_and_size(self) -> None:
        """A red disc left of and above the centre gives positive x and y and 2 * int(r)."""
        img = grey_image()
        draw_disc(img, Colour.RED, (220, 200), 30)
        (d,) = detect_items(img)
        assert d.colour is Colour.RED and d.value == 5
        assert (d.x, d.y) == (100, 40)
        assert d.diameter == 60

    def test_every_colour_is_found_and_others_ignored(self) -> None:
        """Red, green and blue discs pass; cyan, yellow, magenta, white and grey do not."""
        img = grey_image()
        for i, colour in enumerate((Colour.RED, Colour.GREEN, Colour.BLUE)):
            draw_disc(img, colour, (100 + 150 * i, 150), 25)
        for i, rgb in enumerate([(0, 255, 255), (255, 255, 0), (255, 0, 255), (255, 255, 255)]):
            cv2.circle(img, (100 + 130 * i, 350), 25, rgb, -1)
        assert [d.colour for d in detect_items(img)] == [Colour.RED, Colour.GREEN, Colour.BLUE]

    def test_dark_red_hue_wraps_around(self) -> None:
        """Hue 170-180 counts as red as well as 0-10."""
        img = grey_image()
        cv2.circle(img, (320, 240), 20, (200, 0, 40), -1)  # RGB, hue about 174
        assert [d.colour for d in detect_items(img)] == [Colour.RED]

    def test_squares_and_border_touching_discs_are_rejected(self) -> None:
        """A square has too few vertices; a disc touching the border is dropped."""
        img = grey_image()
        cv2.rectangle(img, (100, 100), (160, 160), (255, 0, 0), -1)
        draw_disc(img, Colour.GREEN, (20, 240), 20)  # touches x = 0
        draw_disc(img, Colour.BLUE, (320, 459), 20)  # touches the bottom row
        assert detect_items(img) == []


class TestGeometry:
    @pytest.mark.parametrize("distance", [0.5, 1.0, 2.0, 3.0])
    def test_ball_straight_ahead_is_centred_with_diameter_f_d_over_z(self, lone_ball: Simulation, distance: float) -> None:
        """x near 0 and diameter near 79.6 / d px, in both camera modes."""
        expected = world.FOCAL_LENGTH * world.ITEM_DIAMETER / distance
        for found in show_ball(lone_ball, distance, 0.0):
            (d,) = found
            assert abs(d.x) <= 1
            assert d.diameter == pytest.approx(expected, abs=max(3.0, 0.03 * expected))

    def test_ball_to_the_left_has_positive_x(self, lone_ball: Simulation) -> None:
        """Left of the optical axis is positive x, right is negative, in both modes."""
        for found in show_ball(lone_ball, 1.5, 0.4):
            assert len(found) == 1 and found[0].x > 100
        for found in show_ball(lone_ball, 1.5, -0.4):
            assert len(found) == 1 and found[0].x < -100

    def test_ball_across_the_image_border_is_dropped(self, lone_ball: Simulation) -> None:
        """A ball whose disc crosses the left edge is not reported by either mode."""
        half = world.CAMERA_HFOV / 2
        for found in show_ball(lone_ball, 1.0, math.tan(half)):
            assert found == []

    def test_far_ball_is_too_small_for_the_polygon_test(self, lone_ball: Simulation) -> None:
        """Beyond about 3.5 m the contour fails the convexity test; the fast camera agrees."""
        for found in show_ball(lone_ball, 5.0, 0.0):
            assert found == []


def disc(cx: float, r: float, colour: Colour = Colour.RED, depth: float = 1.0, clean: bool = True) -> Projection:
    return Projection(0, colour, depth, cx, 240.0, r, clean)


class TestOverlaps:
    def test_a_disc_wholly_behind_a_nearer_one_is_hidden(self) -> None:
        """Only the near disc is seen."""
        out = resolve_overlaps([disc(300, 40, depth=1.0), disc(305, 20, Colour.BLUE, depth=2.0)])
        assert [d.colour for d in out] == [Colour.RED]

    def test_a_bitten_disc_of_another_colour_is_lost(self) -> None:
        """Partly behind a nearer disc of another colour: not reported."""
        out = resolve_overlaps([disc(300, 30, depth=1.0), disc(345, 20, Colour.BLUE, depth=2.0)])
        assert [d.colour for d in out] == [Colour.RED]

    def test_same_colour_discs_with_a_deep_waist_vanish_together(self) -> None:
        """Two side-by-side discs make a concave blob: neither is reported."""
        assert resolve_overlaps([disc(300, 20, depth=1.0), disc(335, 20, depth=1.1)]) == []

    def test_same_colour_discs_with_a_shallow_waist_merge(self) -> None:
        """A disc barely sticking out of a nearer one merges into one enclosing circle."""
        (d,) = resolve_overlaps([disc(300, 30, depth=1.0), disc(306, 26, depth=1.5)])
        assert d.diameter == 2 * int((6 + 30 + 26) / 2)

    def test_unclean_discs_spoil_their_blob(self) -> None:
        """A disc cut by an occluder or the border is not reported and poisons merges."""
        assert resolve_overlaps([disc(300, 30, clean=False)]) == []
        assert resolve_overlaps([disc(300, 30, depth=1.0), disc(306, 26, depth=1.5, clean=False)]) == []

    def test_small_blobs_fail_the_polygon_test(self) -> None:
        """Discs under the calibrated radius are not reported."""
        assert resolve_overlaps([disc(300, detection.MIN_SILHOUETTE_RADIUS - 1.0)]) == []


def free_pose(rng: random.Random, taken: list[tuple[float, float, float]]) -> tuple[float, float, float]:
    while True:
        x, y = rng.uniform(-3.7, 2.7), rng.uniform(-2.7, 2.7)
        if world.distance_to_static(x, y) > 0.35 and all(math.hypot(x - a, y - b) > 0.5 for a, b, _ in taken):
            return (x, y, rng.uniform(-math.pi, math.pi))


def explained(sim: Simulation, robot_id: str, d: Detection) -> bool:
    """Whether a detection only one mode reports is a documented edge case: within 1.5 px of the
    size threshold, within 3 px of the border, near another item's disc, or partly occluded."""
    cam = sim.arena.camera_pose(sim.robot(robot_id).pose)
    free = sim.rules.free_items()
    centres = np.array([(i.x, i.y, world.ITEM_Z) for i in free])
    colours = [i.colour for i in free]
    discs = detection.project_spheres(cam, centres, world.ITEM_DIAMETER / 2, colours, min_radius=1.0, clip_border=False)
    u, v = world.CAMERA_WIDTH / 2 - d.x, world.CAMERA_HEIGHT / 2 - d.y
    mine = [p for p in discs if p.colour == d.colour and math.hypot(p.cx - u, p.cy - v) < p.r + 3]
    if not mine:
        return False
    for p in mine:
        if abs(p.r + detection.CONTOUR_INSET - detection.MIN_SILHOUETTE_RADIUS) < 1.5 or not p.clean:
            return True
        if p.cx - p.r < 3 or p.cy - p.r < 3 or p.cx + p.r > world.CAMERA_WIDTH - 4 or p.cy + p.r > world.CAMERA_HEIGHT - 4:
            return True
        if any(q is not p and math.hypot(q.cx - p.cx, q.cy - p.cy) < q.r + p.r + 3 for q in discs):
            return True
        pts = detection.occlusion_points(cam, centres[p.index], world.ITEM_DIAMETER / 2)
        starts = np.repeat(np.array([cam[:3]]), len(pts), axis=0)
        if (sim.arena.ray_fractions(starts, pts) < 1.0 - 1e-6).any():
            return True
    return len(mine) > 1


class TestFastAgreesWithRender:
    def test_fast_camera_matches_the_render_pipeline(self) -> None:
        """Over random poses and layouts (3 robots, obstacles): every item reported by both modes
        agrees within 2 px in centre and 4 px in diameter; an item reported by one mode only is
        always an edge case (size threshold, border, touching another item's disc, partial
        occlusion); and at least 75 % of all reports match (about 90 % over larger samples)."""
        matched = only_one = 0
        for seed in range(5):
            sim = Simulation(SimConfig(robots=3, seed=seed))
            rng = random.Random(100 + seed)
            try:
                for _ in range(2):
                    taken: list[tuple[float, float, float]] = []
                    for rid in sim.robot_ids:
                        x, y, _ = free_pose(rng, taken)
                        target = rng.choice(sim.rules.items)  # look roughly at an item
                        yaw = math.atan2(target.y - y, target.x - x) + rng.uniform(-0.4, 0.4)
                        taken.append((x, y, yaw))
                        sim.teleport(rid, (x, y, yaw))
                    for rid in sim.robot_ids:
                        fast, render = sim.detect_fast(rid), detect_items(sim.render(rid))
                        left = list(render)
                        for f in fast:
                            twin = min(
                                (r for r in left if r.colour == f.colour),
                                key=lambda r: math.hypot(r.x - f.x, r.y - f.y),
                                default=None,
                            )
                            if twin is not None and math.hypot(twin.x - f.x, twin.y - f.y) <= 4:
                                left.remove(twin)
                                matched += 1
                                assert abs(twin.x - f.x) <= 2 and abs(twin.y - f.y) <= 2, (f, twin)
                                assert abs(twin.diameter - f.diameter) <= 4, (f, twin)
                            else:
                                only_one += 1
                                assert explained(sim, rid, f), ("fast only", seed, rid, f)
                        for r in left:
                            only_one += 1
                            assert explained(sim, rid, r), ("render only", seed, rid, r)
            finally:
                sim.close()
        assert matched > 40
        assert matched / (matched + only_one) >= 0.75, (matched, only_one)


def test_pure_modules_import_neither_zenoh_nor_rerun_nor_pybullet() -> None:
    """Detection, item rules, pacing and kinematics load without the bus, rerun or pybullet."""
    code = (
        "import sys, simulator.detection, simulator.items, simulator.pacing, simulator.kinematics; "
        "print(sorted(m for m in ('zenoh', 'rerun', 'pybullet') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout.strip() == "[]"
