"""The contact query's broad phase (`simulator.broadphase`) against asking pybullet about every
body, and whole simulations run with the old (pybullet only) and the new queries."""

from __future__ import annotations

import math
import random
from collections.abc import Iterator

import numpy as np
import pybullet as pb
import pytest

from bus_schema import world
from simulator import broadphase
from simulator.arena import HIDDEN_Z, Arena
from simulator.engine import CLEARANCE_REACH, CONTACT_REACH, SimConfig, Simulation

Pose = tuple[float, float, float]


def near_pose(rng: random.Random, others: list[Pose], with_obstacles: bool) -> Pose:
    """A pose whose body is within a few centimetres of something: a wall, an obstacle, a robot
    placed before, or (now and then) anywhere, overlaps allowed."""
    shapes = world.static_shapes(with_obstacles)
    for _ in range(10_000):
        p = (rng.uniform(-4.0, 3.0), rng.uniform(-3.0, 3.0), rng.uniform(-math.pi, math.pi))
        if rng.random() < 0.1:
            return p
        if others and rng.random() < 0.3:
            q = rng.choice(others)
            a = rng.uniform(-math.pi, math.pi)
            p = (q[0] + 0.29 * math.cos(a), q[1] + 0.29 * math.sin(a), p[2])
        cx, cy = broadphase.body_centre(*p)
        d = min(float(s.sdf(np.array([cx]), np.array([cy]))[0]) for s in shapes)
        d = min([d, *(math.hypot(cx - broadphase.body_centre(*q)[0], cy - broadphase.body_centre(*q)[1]) - 0.2 for q in others)])
        if 0.1 < d < 0.25:
            return p
    raise AssertionError("no pose found")


@pytest.fixture(scope="module")
def arenas() -> Iterator[dict[tuple[int, bool], Arena]]:
    made = {(n, o): Arena(n, o) for n in (1, 2, 3) for o in (True, False)}
    yield made
    for arena in made.values():
        arena.close()


class TestBroadPhase:
    def test_grid_bounds_never_exceed_the_true_distance(self) -> None:
        """At random points in and around the arena, each shape's bound is at most the point's
        signed distance to it, so no shape within reach is ever skipped."""
        rng = np.random.default_rng(4)
        for with_obstacles in (True, False):
            bounds = broadphase.StaticBounds(with_obstacles)
            for x, y in zip(rng.uniform(-4.7, 3.7, 3000), rng.uniform(-3.7, 3.7, 3000), strict=True):
                got = {k: b for b, k in bounds.within(float(x), float(y), math.inf)}
                for k, shape in enumerate(bounds.shapes):
                    assert got[k] <= float(shape.sdf(np.array([x]), np.array([y]))[0]) + 1e-12

    def test_contact_equals_bullets_over_random_poses(self, arenas: dict[tuple[int, bool], Arena]) -> None:
        """For 6000 queries of robots near walls, obstacles and each other (and some anywhere,
        overlapping), at the step, touch and clearance reaches, the distance and normal are
        exactly those of asking pybullet about every body."""
        rng = random.Random(9)
        queries = touching = 0
        for _ in range(1000):
            count, with_obstacles = rng.randint(1, 3), rng.random() < 0.6
            arena = arenas[(count, with_obstacles)]
            poses: list[Pose] = []
            for _ in range(count):
                poses.append(near_pose(rng, poses, with_obstacles))
            for i, p in enumerate(poses):
                arena.place_robot(i, *p)
            for i in range(count):
                for reach in (CONTACT_REACH, 0.15, CLEARANCE_REACH):
                    new, old = arena.contact(i, reach), arena.contact_bullet(i, reach)
                    assert new == old, (poses, i, reach)
                    queries += 1
                    touching += reach == CONTACT_REACH and new[1] is not None
        assert queries >= 6000
        assert touching > 100  # the poses do bring bodies within the step reach

    def test_the_lidar_leaves_every_robot_where_it_was(self) -> None:
        """Scans from next to a cylinder (whose rays Bullet casts) move no body: contacts are
        as before."""
        arena = Arena(2, True)
        try:
            poses = [(0.55, 1.0, 0.0), (0.9, 1.33, 1.0)]  # both near the cylinder at (1, 1)
            for i, p in enumerate(poses):
                arena.place_robot(i, *p)
            before = [arena.contact(i, 0.2) for i in range(2)]
            for p in poses:
                arena.lidar(p)
            for i, p in enumerate(poses):
                assert pb.getBasePositionAndOrientation(arena.robot_ids[i], physicsClientId=arena.client)[0] == (p[0], p[1], 0.0)
            assert [arena.contact(i, 0.2) for i in range(2)] == before == [arena.contact_bullet(i, 0.2) for i in range(2)]
        finally:
            arena.close()


def use_old_geometry(monkeypatch: pytest.MonkeyPatch) -> None:
    """Arena's contact and lidar queries as they were: pybullet alone (the lidar's own robot
    parked, as the lidar documents; see test_sim_raycast)."""

    def lidar(self: Arena, pose: Pose) -> list[float | None]:
        # The body may sit up to a step away from the pose the scan is taken at (the engine's
        # bisection can leave it at the last, refused, candidate), so park the nearest robot.
        index = min(range(len(self._poses)), key=lambda k: math.dist(self._poses[k][:2], pose[:2]))
        held = self._poses[index]
        pb.resetBasePositionAndOrientation(
            self.robot_ids[index], (held[0], held[1], HIDDEN_Z), (0, 0, 0, 1), physicsClientId=self.client
        )
        try:
            return self.lidar_bullet(pose)
        finally:
            self.place_robot(index, *held)

    monkeypatch.setattr(Arena, "contact", Arena.contact_bullet)
    monkeypatch.setattr(Arena, "lidar", lidar)


def scripted_run(with_obstacles: bool) -> tuple[list[object], list[list[float | None]]]:
    """Three robots for 40 s of sim time: robot1 backs into the home wall, robot2 and robot3
    turn towards each other and meet, then all drive seeded random commands that take them
    into walls, obstacles and each other. Returns per step every robot's pose, blocked flag and
    contact distance, the clearances at 10 Hz, and the scans at 5 Hz. The wheels have their
    default acceleration limit; the lidar is noiseless, as the geometry is what is compared (the
    noise goes on after it: test_sim_dynamics)."""
    sim = Simulation(SimConfig(robots=3, seed=5, with_obstacles=with_obstacles, lidar_noise=0.0))
    rng = random.Random(3)
    motion: list[object] = []
    scans: list[list[float | None]] = []
    try:
        for k in range(4000):
            if k % 10 == 0:
                if k < 600:
                    sim.command("robot1", -0.26, 0.0)
                    sim.command("robot2", 0.26 if k >= 100 else 0.0, -1.0 if k < 100 else 0.0)
                    sim.command("robot3", 0.26 if k >= 100 else 0.0, 1.0 if k < 100 else 0.0)
                elif k % 150 == 0:
                    for rid in sim.robot_ids:
                        sim.command(rid, rng.uniform(0.1, 0.26), rng.uniform(-1.0, 1.0))
                else:
                    for rid in sim.robot_ids:
                        r = sim.robot(rid)
                        sim.command(rid, *r.command)
            sim.step()
            motion.append([(r.pose, r.blocked, r.distance) for r in sim.robots])
            for rid in sim.robot_ids:
                if k % 10 == 0:
                    motion.append(sim.clearance(rid))
                if k % 20 == 0:
                    scans.append(sim.scan(rid))
    finally:
        sim.close()
    return motion, scans


class TestSimulationUnchanged:
    @pytest.mark.parametrize("with_obstacles", [True, False])
    def test_scripted_collisions_run_exactly_as_with_pybullet_alone(
        self, with_obstacles: bool, monkeypatch: pytest.MonkeyPatch
    ) -> None:
        """The same scripted commands give the same poses, blocked flags, contact distances,
        clearances and scans step for step with the new queries and with pybullet alone; the
        robots did meet walls and each other on the way."""
        motion_new, scans_new = scripted_run(with_obstacles)
        use_old_geometry(monkeypatch)
        motion_old, scans_old = scripted_run(with_obstacles)
        assert motion_new == motion_old
        assert scans_new == scans_old
        blocked = sum(b for step in motion_new if isinstance(step, list) for _, b, _ in step)
        assert blocked > 200
