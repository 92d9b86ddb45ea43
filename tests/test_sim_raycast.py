"""The lidar's replay of Bullet's ray test (`simulator.raycast`) against pybullet's own
`rayTestBatch`: the same published ranges over random fleets, dense fans across every box edge,
starts outside the walls, and a robot never seeing itself."""

from __future__ import annotations

import math
import random
from collections.abc import Iterator

import numpy as np
import pybullet as pb
import pytest

from bus_schema import world
from simulator import raycast
from simulator.arena import HIDDEN_Z, Arena

Pose = tuple[float, float, float]


def reference(arena: Arena, index: int, pose: Pose) -> list[float | None]:
    """pybullet's ranges with the robot's own body parked under the floor, as the lidar
    documents them (Bullet usually ignores a body around the ray start, but not always)."""
    pb.resetBasePositionAndOrientation(
        arena.robot_ids[index], (pose[0], pose[1], HIDDEN_Z), (0, 0, 0, 1), physicsClientId=arena.client
    )
    try:
        return arena.lidar_bullet(pose)
    finally:
        arena.place_robot(index, *pose)


def differences(new: list[float | None], old: list[float | None]) -> list[float]:
    """Per differing ray, |new - old| [m] (inf where only one of them has a return)."""
    return [math.inf if a is None or b is None else abs(a - b) for a, b in zip(new, old, strict=True) if a != b]


def random_poses(rng: random.Random, count: int, with_obstacles: bool, clear: bool) -> list[Pose]:
    """Poses anywhere in the arena; with `clear`, bodies keep off the statics and each other."""
    poses: list[Pose] = []
    while len(poses) < count:
        p = (rng.uniform(-3.85, 2.85), rng.uniform(-2.85, 2.85), rng.uniform(-math.pi, math.pi))
        cx, cy = p[0] + math.cos(p[2]) * world.BODY_OFFSET_X, p[1] + math.sin(p[2]) * world.BODY_OFFSET_X
        if clear and world.distance_to_static(cx, cy, with_obstacles) < 0.19:
            continue
        if clear and any(math.hypot(cx - q[0] - math.cos(q[2]) * world.BODY_OFFSET_X, cy - q[1]) < 0.38 for q in poses):
            continue
        poses.append(p)
    return poses


@pytest.fixture(scope="module")
def arenas() -> Iterator[dict[tuple[int, bool], Arena]]:
    made = {(n, o): Arena(n, o) for n in (1, 2, 3) for o in (True, False)}
    yield made
    for arena in made.values():
        arena.close()


class TestLidarReplay:
    def test_ranges_equal_bullets_over_random_fleets(self, arenas: dict[tuple[int, bool], Arena]) -> None:
        """Over 1500 scans of 1-3 robot fleets with and without obstacles, clear of each other
        or not, every range equals pybullet's (a 1e-4 rounding flip would be tolerated if rare)."""
        rng = random.Random(20)
        rays, diffs = 0, []
        for trial in range(750):
            count, with_obstacles = rng.randint(1, 3), rng.random() < 0.6
            arena = arenas[(count, with_obstacles)]
            poses = random_poses(rng, count, with_obstacles, clear=trial % 3 != 0)
            for i, p in enumerate(poses):
                arena.place_robot(i, *p)
            for i, p in enumerate(poses):
                diffs += differences(arena.lidar(p), reference(arena, i, p))
                rays += world.LIDAR_SAMPLES
        assert rays >= 1400 * world.LIDAR_SAMPLES
        assert max(diffs, default=0.0) <= 1e-4 + 1e-9, sorted(diffs)[-5:]
        assert len(diffs) <= rays // 10_000

    @pytest.mark.parametrize("with_obstacles", [True, False])
    def test_dense_fans_across_every_edge_equal_bullets_fractions(self, with_obstacles: bool) -> None:
        """Fans of 36000 rays (0.01 degree apart) graze every corner of the cubes and of two
        robots, where Bullet's rounded edges, 1 mm stop and broadphase culling all show."""
        arena = Arena(3, with_obstacles)
        try:
            others = [(0.2, 1.9, 0.7), (-2.0, -0.2, -2.3)]
            for i, p in enumerate(others, start=1):
                arena.place_robot(i, *p)
            walls = raycast.boxes(raycast.wall_rows(), [])
            angles = np.arange(36000) * (2.0 * math.pi / 36000)
            for pose in [(-0.3, 0.2, 0.3), (-1.6, 1.7, -1.0), (1.7, -0.1, 2.0), (0.4, -1.9, -0.4), (-1.3, 0.45, 0.0)]:
                arena.place_robot(0, -20.0, -20.0, 0.0)  # the fan's own robot out of the way
                starts, ends = raycast.lidar_rays(pose, angles)
                boxes = raycast.boxes(raycast.obstacle_rows(with_obstacles), raycast.robot_rows(others))
                new = raycast.fan_fractions(starts, ends, pose[2], walls, boxes)
                old = arena.ray_fractions(starts, ends)
                near = raycast.near_cylinders(starts, ends, raycast.cylinders(with_obstacles)) <= new
                assert np.abs(new - old)[~near].max() < 1e-12, pose
        finally:
            arena.close()

    def test_starts_outside_the_walls_and_inside_a_cull_box_equal_bullets_fractions(self) -> None:
        """Starts outside the arena (walls seen as boxes), next to the rotated cube inside its
        broadphase box, and 0.5 mm off a cube's face give pybullet's fractions."""
        arena = Arena(1, True)
        try:
            arena.place_robot(0, -20.0, -20.0, 0.0)
            walls = raycast.boxes(raycast.wall_rows(), [])
            boxes = raycast.boxes(raycast.obstacle_rows(True), [])
            angles = np.arange(3600) * (2.0 * math.pi / 3600)
            for pose in [
                (-4.6, 0.3, 0.0),
                (3.4, 3.4, 2.0),
                (-1.0 + 0.3, 1.0 + 0.3, 1.0),
                (1.2505 - world.LIDAR_POSITION[0], -1.0, 0.0),
            ]:
                starts, ends = raycast.lidar_rays(pose, angles)
                new = raycast.fan_fractions(starts, ends, pose[2], walls, boxes)
                old = arena.ray_fractions(starts, ends)
                near = raycast.near_cylinders(starts, ends, raycast.cylinders(True)) <= new
                assert np.abs(new - old)[~near].max() < 1e-12, pose
        finally:
            arena.close()

    def test_a_robot_never_sees_itself(self) -> None:
        """At this pose Bullet reports the robot's own body at range 0 on many rays (its GJK
        has no clean answer from inside a box); the lidar reports what lies beyond."""
        arena = Arena(1, False)
        try:
            pose = (-2.176, -1.296, -1.968)
            arena.place_robot(0, *pose)
            raw, ranges = arena.lidar_bullet(pose), arena.lidar(pose)
            assert ranges == reference(arena, 0, pose)
            # Bullet's range-0 self hits read as no return.
            assert sum(r is None for r in raw) > sum(r is None for r in ranges) + 100
        finally:
            arena.close()

    def test_rays_near_a_cylinder_are_left_to_bullet(self) -> None:
        """The replay does not model cylinders; every ray Bullet stops on one is flagged."""
        arena = Arena(1, True)
        try:
            arena.place_robot(0, -20.0, -20.0, 0.0)
            angles = np.arange(36000) * (2.0 * math.pi / 36000)
            starts, ends = raycast.lidar_rays((0.2, 0.1, 0.0), angles)
            old = arena.ray_fractions(starts, ends)
            hits = [
                h
                for k in range(0, 36000, 9000)
                for h in pb.rayTestBatch(starts[k : k + 9000].tolist(), ends[k : k + 9000].tolist(), physicsClientId=arena.client)
            ]
            on_cylinder = np.array([h[0] in arena.static_ids[-2:] for h in hits])
            assert on_cylinder.sum() > 1000
            assert np.all(raycast.near_cylinders(starts, ends, raycast.cylinders(True))[on_cylinder] <= old[on_cylinder])
        finally:
            arena.close()


class TestRounding:
    def test_round_ranges_rounds_as_python_does(self) -> None:
        """Random ranges, decimal ties and values a hair off them round exactly as round(v, 4)."""
        rng = np.random.default_rng(1)
        ties = (np.floor(rng.uniform(0, 35000, 50_000)) + 0.5) / 1e4
        values = np.concatenate([rng.uniform(0.0, 3.5, 200_000), ties, ties + rng.uniform(-1e-12, 1e-12, ties.size)])
        assert raycast.round_ranges(values, 4).tolist() == [round(v, 4) for v in values.tolist()]
