"""Unit tests of the fleet's shared world model: measurement model, fusion, removal, item events
and the claims arbiter (pure, no bus). Detections come from the simulator's own detector."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from bus_schema import world
from bus_schema.messages import Colour, Item
from services.mapping import camera
from services.mapping.fusion import WorldModel, fuse_estimates, membership_centre, nearest_centre
from simulator import detection
from simulator.engine import SimConfig, Simulation

Pose = tuple[float, float, float]


def detect(pose: Pose, items: list[tuple[float, float, Colour]]) -> list[Item]:
    """What the simulator's analytic camera reports of `items` from a robot at `pose`."""
    x, y, yaw = pose
    cam = (
        x + world.CAMERA_POSITION[0] * math.cos(yaw),
        y + world.CAMERA_POSITION[0] * math.sin(yaw),
        world.CAMERA_POSITION[2],
        yaw,
    )
    centres = np.array([[ix, iy, world.ITEM_Z] for ix, iy, _ in items])
    colours = [c for _, _, c in items]
    found = detection.resolve_overlaps(detection.project_spheres(cam, centres, world.ITEM_DIAMETER / 2, colours, min_radius=1.0))
    return [Item(x=d.x, y=d.y, diameter=d.diameter, colour=d.colour, value=d.value) for d in found]


class TestCamera:
    @pytest.mark.parametrize(("dist", "bearing"), [(0.5, 0.0), (1.2, 0.3), (2.0, -0.4), (2.8, 0.1)])
    def test_measure_recovers_the_item_from_the_camera_not_the_origin(self, dist: float, bearing: float) -> None:
        """A detection maps back to the item within 3 sigma, measured from the camera 0.076 m ahead."""
        pose = (-2.0, 0.5, 0.4)
        cx, cy, _ = camera.camera_pose(*pose)
        ix, iy = cx + dist * math.cos(pose[2] + bearing), cy + dist * math.sin(pose[2] + bearing)
        (item,) = detect(pose, [(ix, iy, Colour.BLUE)])
        m = camera.measure(pose, item)
        err = np.array([m.x - ix, m.y - iy])
        assert float(err @ np.linalg.solve(m.cov, err)) < 11.8  # 3 sigma in 2-D
        assert math.hypot(*err) < 0.02 + 0.02 * dist * dist
        if dist <= 2.0:  # farther, pixel quantisation outgrows the offset
            # Ranging from the origin instead would be off by the camera offset.
            assert abs(m.range - dist) < camera.CAMERA_X / 2

    def test_range_grows_as_the_diameter_shrinks(self) -> None:
        """Smaller images are farther away, and off-axis stretching is undone."""
        assert camera.range_of(80, 0) < camera.range_of(40, 0) < camera.range_of(20, 0)
        assert camera.range_of(40, 250) > camera.range_of(40, 0)

    def test_occlusion_sees_through_free_floor_only(self) -> None:
        """The cylinder at (-1, -1) hides what is behind it."""
        occ = camera.Occlusion()
        cam = (-2.0, -1.0, 0.0)
        assert not occ.visible(cam, np.array([0.0]), np.array([-1.0]))[0]
        assert occ.visible(cam, np.array([0.0]), np.array([0.0]))[0]


class TestFuseEstimates:
    def test_equal_estimates_meet_halfway_with_half_the_covariance(self) -> None:
        """Two estimates of equal covariance fuse to their midpoint with half that covariance."""
        cov = np.diag([0.04, 0.01])
        mean, fused = fuse_estimates(np.array([0.0, 0.0]), cov, np.array([1.0, 2.0]), cov)
        assert mean == pytest.approx([0.5, 1.0]) and fused == pytest.approx(cov / 2)

    def test_the_sharper_estimate_pulls_harder(self) -> None:
        """An estimate nine times as certain moves the fused mean nine tenths of the way."""
        mean, fused = fuse_estimates(np.zeros(2), np.eye(2) * 0.09, np.ones(2), np.eye(2) * 0.01)
        assert mean == pytest.approx([0.9, 0.9]) and fused == pytest.approx(np.eye(2) * 0.009)


class TestFusion:
    def test_views_from_two_robots_fuse_into_one_sharper_track(self) -> None:
        """Two robots seeing one item from different sides make one track, sharper than either."""
        item = (0.5, 0.3, Colour.GREEN)
        a, b = (-1.5, 0.3, 0.0), (0.5, -1.7, math.pi / 2)
        model = WorldModel(coverage=False)
        model.observe("robot1", 1.0, a, detect(a, [item]))
        (only,) = model.snapshot()
        alone = only.sigma
        model.observe("robot2", 1.1, b, detect(b, [item]))
        (track,) = model.snapshot()
        assert track.observations == 2
        assert track.sigma < alone * 0.6
        assert math.hypot(track.x - item[0], track.y - item[1]) < 0.03

    def test_two_items_of_one_colour_stay_two_tracks(self) -> None:
        """Items 0.3 m apart (the cluster minimum) are not merged."""
        items = [(0.0, 0.0, Colour.RED), (0.0, 0.3, Colour.RED)]
        model = WorldModel(coverage=False)
        for k in range(5):
            pose = (-1.5, 0.15 + 0.05 * k, 0.0)
            model.observe("robot1", 1.0 + 0.1 * k, pose, detect(pose, items))
        assert len(model.snapshot()) == 2

    def test_an_item_in_view_but_not_detected_is_removed(self) -> None:
        """A track the camera should see and does not is dropped after a few frames."""
        pose = (-1.5, 0.0, 0.0)
        model = WorldModel(coverage=False)
        model.observe("robot1", 1.0, pose, detect(pose, [(0.0, 0.0, Colour.BLUE)]))
        for k in range(model.params.misses_to_remove):
            assert model.snapshot(), f"removed early after {k} misses"
            model.observe("robot1", 1.1 + 0.1 * k, pose, [])
        assert model.snapshot() == []

    def test_two_items_whose_blobs_merge_are_both_kept(self) -> None:
        """Two reds 0.3 m apart in depth and 0.1 m aside merge into one concave blob that the
        detector drops: neither the farther nor the nearer one is counted as missed."""
        items = [(-1.8, 0.0, Colour.RED), (-1.5, 0.1, Colour.RED)]
        model = WorldModel(coverage=False)
        side = (-1.65, -1.2, math.pi / 2)  # both in view, apart
        for k in range(3):
            model.observe("robot1", 1.0 + 0.1 * k, side, detect(side, items))
        assert len(model.snapshot()) == 2
        behind = (-3.0, 0.0, 0.0)  # one behind the other
        assert detect(behind, items) == [] and len(detect(behind, items[:1])) == 1
        for k in range(3 * model.params.misses_to_remove):
            model.observe("robot1", 2.0 + 0.1 * k, behind, detect(behind, items))
        assert len(model.snapshot()) == 2, model.removed

    def test_a_static_layout_keeps_its_items_while_a_robot_wanders(self) -> None:
        """Seed 100's 23 items never move while one robot wanders among them for 150 s of camera
        frames (the simulator's own detector): almost no real item is dropped as unseen (1 seen
        here; the rule without the blob-merge excuse above dropped 20)."""
        sim = Simulation(SimConfig(robots=1, seed=100))
        model = WorldModel(coverage=False)
        rng = random.Random(100)
        x, y, yaw = world.start_pose("robot1", 1)
        goal: tuple[float, float] | None = None
        try:
            for k in range(1500):
                if goal is None or math.hypot(goal[0] - x, goal[1] - y) < 0.2:
                    goal = (rng.uniform(-3.5, 3.0), rng.uniform(-2.8, 2.8))
                    if world.distance_to_static(*goal, True) < 0.35:
                        goal = None
                        continue
                turn = math.remainder(math.atan2(goal[1] - y, goal[0] - x) - yaw, 2 * math.pi)
                yaw += max(-0.1, min(0.1, turn))
                if abs(turn) < 0.3:
                    nx, ny = x + 0.02 * math.cos(yaw), y + 0.02 * math.sin(yaw)
                    if world.distance_to_static(nx, ny, True) > 0.25:
                        x, y = nx, ny
                    else:
                        goal = None
                sim.teleport("robot1", (x, y, yaw))
                found = sim.detect_fast("robot1")
                frame = [Item(x=d.x, y=d.y, diameter=d.diameter, colour=d.colour, value=d.value) for d in found]
                model.observe("robot1", 0.1 * k, (x, y, yaw), frame)
        finally:
            sim.close()
        unseen = [why for _, why in model.removed if why.startswith("not seen")]
        assert len(unseen) <= 5, unseen
        print(f"real items dropped as unseen: {len(unseen)}")

    def test_an_item_behind_an_obstacle_or_out_of_view_is_kept(self) -> None:
        """No detection means nothing where the camera cannot see: behind the cylinder, behind the robot."""
        model = WorldModel(coverage=False)
        seen_from = (-0.3, -0.2, -math.pi / 2)
        model.observe("robot1", 1.0, seen_from, detect(seen_from, [(-0.3, -1.2, Colour.RED)]))
        assert len(model.snapshot()) == 1
        hidden = (-2.0, -1.15, 0.0)  # the cylinder at (-1, -1) is between
        for k in range(6):
            model.observe("robot1", 1.1 + 0.1 * k, hidden, detect(hidden, [(-0.3, -1.2, Colour.RED)]))
            model.observe("robot1", 2.0 + 0.1 * k, (-0.3, -0.2, math.pi / 2), [])  # facing away
        assert len(model.snapshot()) == 1

    def test_a_robot_in_the_way_hides_the_item(self) -> None:
        """Another robot's body on the sight line means the miss does not count."""
        pose = (-1.5, 0.0, 0.0)
        model = WorldModel(coverage=False)
        model.observe("robot1", 1.0, pose, detect(pose, [(0.5, 0.0, Colour.BLUE)]))
        for k in range(6):
            model.observe("robot1", 1.1 + 0.1 * k, pose, [], other_robots=[(-0.5, 0.0)])
        assert len(model.snapshot()) == 1

    def test_coverage_marks_what_the_camera_saw(self) -> None:
        """Cells in the frustum get the frame's stamp; cells behind the robot do not."""
        model = WorldModel()
        model.observe("robot1", 5.0, (-1.0, 0.0, 0.0), [])
        assert model.coverage is not None
        ages = np.array(model.coverage.ages(6.0))
        xs, ys = model.coverage.centres()
        ahead = (xs > 0.0) & (xs < 1.5) & (np.abs(ys) < 0.3)
        behind = (xs < -2.0) & (np.abs(ys) < 0.3)
        assert (ages[ahead] <= 1).all()
        assert (ages[behind] > 100).all()


class TestEvents:
    def setup_model(self) -> WorldModel:
        model = WorldModel(coverage=False)
        for k, pose in enumerate([(-3.0, 1.0, 0.0), (0.5, 0.2, 0.0)]):
            model.observe("robot1", 1.0 + k, pose, detect(pose, [(-2.0, 1.0, Colour.RED), (1.8, 0.2, Colour.BLUE)]))
        assert len(model.snapshot()) == 2
        return model

    def test_pickup_removes_the_nearest_track_of_its_colour(self) -> None:
        """The picked item's track goes at once, the other stays."""
        model = self.setup_model()
        red = next(t for t in model.snapshot() if t.colour is Colour.RED)
        assert model.on_pickup("robot1", 2.0, -2.05, 1.02, Colour.RED) == red.track_id
        assert [t.colour for t in model.snapshot()] == [Colour.BLUE]

    def test_swap_and_delivery_move_cluster_membership(self) -> None:
        """An upgrade leaves the cheap item in the dear one's cluster and the dear item respawns
        (as a predicted track) in the cheap one's cluster, confirmed by the next detection."""
        model = self.setup_model()
        blue = next(t for t in model.snapshot() if t.colour is Colour.BLUE)
        assert blue.cluster == (2.0, 0.0)
        model.on_pickup("robot1", 2.0, -2.0, 1.0, Colour.RED)
        dropped = model.on_swap("robot1", 3.0, 1.78, 0.22, dropped=Colour.RED, picked=Colour.BLUE)
        (red,) = model.snapshot()
        assert red.track_id == dropped and red.colour is Colour.RED and red.cluster == (2.0, 0.0)
        ghost_id = model.on_delivery("robot1", 4.0, Colour.BLUE)
        ghost = model.tracks[ghost_id or -1]
        assert ghost.predicted and ghost.colour is Colour.BLUE and ghost.cluster == (-2.0, 1.0)
        pose = (-3.2, 1.0, 0.0)
        seen = model.observe("robot1", 5.0, pose, detect(pose, [(-2.3, 1.2, Colour.BLUE)]))
        assert ghost_id in seen
        assert not model.tracks[ghost_id or -1].predicted

    def test_cluster_centres_respect_each_colours_range(self) -> None:
        """A blue item near x = 0.4 belongs to a blue centre (x >= 1)."""
        assert nearest_centre(Colour.BLUE, 0.6, 0.1) == (1.0, 0.0)
        assert nearest_centre(Colour.RED, -1.4, -1.2) in {(-1.0, -2.0), (-2.0, -1.0)}

    def test_an_item_far_from_its_colours_centres_belongs_to_the_cluster_it_lies_in(self) -> None:
        """A blue first seen at (-2.1, -1.8) came in by a swap (or respawned there since): it
        belongs to the cluster at (-2, -2), whatever colour that cluster was seeded with, and
        its respawn is predicted there."""
        assert membership_centre(Colour.BLUE, -2.1, -1.8) == (-2.0, -2.0)
        assert membership_centre(Colour.BLUE, 1.3, 0.2) == (1.0, 0.0)  # its own colour's when close
        model = WorldModel(coverage=False)
        pose = (-3.2, -1.8, 0.0)
        (tid,) = model.observe("robot1", 1.0, pose, detect(pose, [(-2.1, -1.8, Colour.BLUE)]))
        assert model.tracks[tid].cluster == (-2.0, -2.0)
        model.on_pickup("robot1", 2.0, -2.1, -1.8, Colour.BLUE)
        ghost = model.tracks[model.on_delivery("robot1", 3.0, Colour.BLUE) or -1]
        assert ghost.predicted and ghost.cluster == (-2.0, -2.0)


class TestClaims:
    def test_an_item_is_granted_to_one_robot_until_it_lets_go(self) -> None:
        """Two robots wanting one id: the first gets it; the second only once the first stops listing it."""
        model = WorldModel(coverage=False)
        pose = (-1.5, 0.0, 0.0)
        (tid,) = model.observe("robot1", 1.0, pose, detect(pose, [(0.0, 0.0, Colour.BLUE)]))
        model.update_claims("robot1", 1.0, [tid], [])
        model.update_claims("robot2", 1.01, [tid], [])
        assert model.arbitrate(1.05) == {tid: "robot1"}
        model.update_claims("robot1", 1.1, [tid], [tid])
        model.update_claims("robot1", 1.2, [], [tid])  # no longer wanted but still listed as claimed
        assert model.arbitrate(1.25) == {tid: "robot1"}
        model.update_claims("robot1", 1.3, [], [])
        assert model.arbitrate(1.35) == {tid: "robot2"}

    def test_a_silent_robot_loses_its_grants(self) -> None:
        """Grants of a robot whose state went stale are released."""
        model = WorldModel(coverage=False)
        pose = (-1.5, 0.0, 0.0)
        (tid,) = model.observe("robot1", 1.0, pose, detect(pose, [(0.0, 0.0, Colour.BLUE)]))
        model.update_claims("robot1", 1.0, [tid], [tid])
        assert model.arbitrate(2.0) == {tid: "robot1"}
        assert model.arbitrate(1.0 + model.params.claim_stale + 1.0) == {}
