"""The simulator's per-step geometry, old against new in one run: the lidar (pybullet's
`rayTestBatch` for all 360 rays vs `raycast`'s replay of it), the contact query (pybullet
`getClosestPoints` against every body vs the broad phase first), and the engine stepping 1-3
robots with each, sensors at their rates as in `benchmarks.sim` (lidar 5 Hz, fast camera 10 Hz).

Run: `.venv/bin/python -m benchmarks.sim_parts [--quick]`. Prints figures; fails if the old
and new engine runs move differently. Times are CPU seconds of this thread, which other
processes' load changes less than the wall clock; old and new interleave call by call (per-call
figures: the least disturbed of the repeats) and step by step (engine), so both meet the same load.
"""

from __future__ import annotations

import argparse
import math
import random
import sys
import time
from collections.abc import Callable

from bus_schema import world
from simulator.arena import Arena
from simulator.engine import CONTACT_REACH, SimConfig, Simulation

Pose = tuple[float, float, float]


def free_poses(rng: random.Random, count: int, with_obstacles: bool) -> list[Pose]:
    """Poses whose bodies clear the statics and each other, as a mission's would."""
    poses: list[Pose] = []
    while len(poses) < count:
        p = (rng.uniform(-3.8, 2.8), rng.uniform(-2.8, 2.8), rng.uniform(-math.pi, math.pi))
        cx, cy = p[0] + math.cos(p[2]) * world.BODY_OFFSET_X, p[1] + math.sin(p[2]) * world.BODY_OFFSET_X
        if world.distance_to_static(cx, cy, with_obstacles) < 0.19:
            continue
        if any(math.hypot(cx - q[0], cy - q[1]) < 0.6 for q in poses):
            continue
        poses.append(p)
    return poses


def per_call(calls: list[Callable[[], object]], repeats: int) -> float:
    """Least over repeats of the mean CPU time [us] of one call in `calls` (the repeat least
    disturbed by other processes)."""
    runs = []
    for _ in range(repeats):
        start = time.thread_time()
        for call in calls:
            call()
        runs.append((time.thread_time() - start) / len(calls) * 1e6)
    return min(runs)


def query_costs(robots: int, with_obstacles: bool, layouts: int, repeats: int) -> dict[str, float]:
    """Per-call cost [us] of old and new lidar and contact queries over random layouts."""
    arena = Arena(robots, with_obstacles)
    rng = random.Random(robots * 10 + with_obstacles)
    out = {"lidar old": 0.0, "lidar new": 0.0, "contact old": 0.0, "contact new": 0.0, "clearance old": 0.0, "clearance new": 0.0}
    try:
        for _ in range(layouts):
            poses = free_poses(rng, robots, with_obstacles)
            for i, p in enumerate(poses):
                arena.place_robot(i, *p)
            for name, old, new in (
                ("lidar", [lambda p=p: arena.lidar_bullet(p) for p in poses], [lambda p=p: arena.lidar(p) for p in poses]),
                (
                    "contact",
                    [lambda i=i: arena.contact_bullet(i, CONTACT_REACH) for i in range(robots)],
                    [lambda i=i: arena.contact(i, CONTACT_REACH) for i in range(robots)],
                ),
                (
                    "clearance",
                    [lambda i=i: arena.contact_bullet(i, 4.0) for i in range(robots)],
                    [lambda i=i: arena.contact(i, 4.0) for i in range(robots)],
                ),
            ):
                out[f"{name} old"] += per_call(old, repeats) / layouts
                out[f"{name} new"] += per_call(new, repeats) / layouts
    finally:
        arena.close()
    return out


def engine_costs(robots: int, sim_seconds: float) -> tuple[float, float, bool, int, int]:
    """CPU seconds per sim second, old and new, of stepping 1-3 robots wandering about with the
    lidar at 5 Hz, the fast camera at 10 Hz and the truth's clearance at 10 Hz. The two
    simulations run in lockstep, a step of one then of the other, so both see the same load.
    Also: whether they moved alike (poses, blocked flags, contact distances, detections,
    clearances), and how many of how many scan rays differ."""
    sims = {
        "old": Simulation(SimConfig(robots=robots, seed=1, camera="fast")),
        "new": Simulation(SimConfig(robots=robots, seed=1)),
    }
    arena = sims["old"].arena
    setattr(arena, "contact", arena.contact_bullet)  # noqa: B010 - shadows the method on this instance only
    setattr(arena, "lidar", arena.lidar_bullet)  # noqa: B010
    cpu = dict.fromkeys(sims, 0.0)
    same, differing, rays = True, 0, 0
    try:
        for k in range(round(sim_seconds / sims["new"].config.dt)):
            seen: dict[str, tuple[list[object], list[list[float | None]]]] = {}
            for name, sim in sims.items():
                events: list[object] = []
                scans: list[list[float | None]] = []
                start = time.thread_time()
                if k % 10 == 0:
                    for i, rid in enumerate(sim.robot_ids):
                        sim.command(rid, 0.26, 1.2 * math.sin(0.03 * k + 2 * i))
                sim.step()
                for rid in sim.robot_ids:
                    if k % 20 == 0:
                        scans.append(sim.scan(rid))
                    if k % 10 == 0:
                        events.append(sim.detect(rid))
                        events.append(sim.clearance(rid))
                cpu[name] += time.thread_time() - start
                events.append([(r.pose, r.blocked, r.distance) for r in sim.robots])
                seen[name] = (events, scans)
            same = same and seen["old"][0] == seen["new"][0]
            for u, v in zip(seen["old"][1], seen["new"][1], strict=True):
                differing += sum(a != b for a, b in zip(u, v, strict=True))
                rays += len(u)
    finally:
        for sim in sims.values():
            sim.close()
    return cpu["old"] / sim_seconds, cpu["new"] / sim_seconds, same, differing, rays


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.sim_parts", description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer layouts and shorter runs")
    args = parser.parse_args(argv)
    layouts, repeats, sim_seconds = (8, 5, 10.0) if args.quick else (30, 7, 60.0)

    print("== per call [us CPU]: old = pybullet alone, new = replay / broad phase (best of repeats) ==")
    print(f"{'robots':>6} {'obstacles':>9} {'lidar old':>10} {'new':>8} {'x':>5} {'contact old':>12} {'new':>8} {'x':>5}"
          f" {'clearance old':>14} {'new':>8} {'x':>5}")  # fmt: skip
    widths = (("lidar", 10), ("contact", 12), ("clearance", 14))
    for robots in (1, 2, 3):
        for with_obstacles in (True, False):
            c = query_costs(robots, with_obstacles, layouts, repeats)
            cells = [f"{c[q + ' old']:{w}.1f} {c[q + ' new']:8.1f} {c[q + ' old'] / c[q + ' new']:5.1f}" for q, w in widths]
            print(f"{robots:>6} {with_obstacles!s:>9} " + " ".join(cells))

    print("\n== engine: CPU s per sim s (stepping, lidar 5 Hz, fast camera 10 Hz, clearance 10 Hz), old and new in lockstep ==")
    print(f"{'robots':>6} {'old':>9} {'new':>9} {'x':>5}  same motion  scan rays differing")
    for robots in (1, 2, 3):
        old, new, same, differing, rays = engine_costs(robots, sim_seconds)
        print(f"{robots:>6} {old:9.4f} {new:9.4f} {old / new:5.1f}  {same!s:>11}  {differing} of {rays}")
        if not same:
            print("old and new runs moved differently", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
