"""The simulator's per-step geometry, old against new in one run: the lidar (pybullet's
`rayTestBatch` for all 360 rays vs `raycast`'s replay of it), the contact query (pybullet
`getClosestPoints` against every body vs the broad phase first), and whole engine runs with
each, as `benchmarks.sim` drives them (1-3 robots, fast camera at 10 Hz, lidar at 5 Hz).

Run: `.venv/bin/python -m benchmarks.sim_parts [--quick]`. Prints figures; asserts only that
the old and new runs end in the same state. Timings interleave old and new, so load from other
processes hits both alike; the median of the repeats is reported.
"""

from __future__ import annotations

import argparse
import math
import random
import statistics
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from bus_schema import world
from simulator.arena import Arena
from simulator.engine import CONTACT_REACH, SimConfig, Simulation

Pose = tuple[float, float, float]


@contextmanager
def old_geometry() -> Iterator[None]:
    """Arena's lidar and contact queries as they were: pybullet alone."""
    lidar, contact = Arena.lidar, Arena.contact
    Arena.lidar, Arena.contact = Arena.lidar_bullet, Arena.contact_bullet  # type: ignore[method-assign]
    try:
        yield
    finally:
        Arena.lidar, Arena.contact = lidar, contact  # type: ignore[method-assign]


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
    """Median over repeats of the mean wall time [us] of one call in `calls`."""
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        for call in calls:
            call()
        runs.append((time.perf_counter() - start) / len(calls) * 1e6)
    return statistics.median(runs)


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


def engine_run(robots: int, sim_seconds: float) -> tuple[float, list[object], list[list[float | None]]]:
    """Wall seconds per sim second of stepping 1-3 robots wandering about, with the lidar at
    5 Hz, the fast camera at 10 Hz and the truth's clearance at 10 Hz; what happened (poses,
    blocked flags, contact distances, detections, clearances) and the scans."""
    sim = Simulation(SimConfig(robots=robots, seed=1, camera="fast"))
    steps = round(sim_seconds / sim.config.dt)
    events: list[object] = []
    scans: list[list[float | None]] = []
    start = time.perf_counter()
    for k in range(steps):
        if k % 10 == 0:
            for i, rid in enumerate(sim.robot_ids):
                sim.command(rid, 0.26, 1.2 * math.sin(0.03 * k + 2 * i))
        sim.step()
        events.append([(r.pose, r.blocked, r.distance) for r in sim.robots])
        for rid in sim.robot_ids:
            if k % 20 == 0:
                scans.append(sim.scan(rid))
            if k % 10 == 0:
                events.append(sim.detect(rid))
                events.append(sim.clearance(rid))
    wall = time.perf_counter() - start
    sim.close()
    return wall / sim_seconds, events, scans


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.sim_parts", description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer layouts and shorter runs")
    args = parser.parse_args(argv)
    layouts, repeats, sim_seconds, rounds = (8, 5, 5.0, 3) if args.quick else (30, 7, 20.0, 5)

    print("== per call [us]: old = pybullet alone, new = replay / broad phase (median of repeats) ==")
    print(f"{'robots':>6} {'obstacles':>9} {'lidar old':>10} {'new':>8} {'x':>5} {'contact old':>12} {'new':>8} {'x':>5}"
          f" {'clearance old':>14} {'new':>8} {'x':>5}")  # fmt: skip
    widths = (("lidar", 10), ("contact", 12), ("clearance", 14))
    for robots in (1, 2, 3):
        for with_obstacles in (True, False):
            c = query_costs(robots, with_obstacles, layouts, repeats)
            cells = [f"{c[q + ' old']:{w}.1f} {c[q + ' new']:8.1f} {c[q + ' old'] / c[q + ' new']:5.1f}" for q, w in widths]
            print(f"{robots:>6} {with_obstacles!s:>9} " + " ".join(cells))

    print("\n== engine: wall s per sim s (stepping, lidar 5 Hz, fast camera 10 Hz, clearance 10 Hz), median of rounds ==")
    print(f"{'robots':>6} {'old':>9} {'new':>9} {'x':>5}  same motion  scan rays differing")
    for robots in (1, 2, 3):
        old_runs, new_runs = [], []
        same, differing, rays = True, 0, 0
        for _ in range(rounds):
            with old_geometry():
                cost_old, events_old, scans_old = engine_run(robots, sim_seconds)
            cost_new, events_new, scans_new = engine_run(robots, sim_seconds)
            old_runs.append(cost_old)
            new_runs.append(cost_new)
            same = same and events_old == events_new
            differing += sum(a != b for u, v in zip(scans_old, scans_new, strict=True) for a, b in zip(u, v, strict=True))
            rays += sum(len(u) for u in scans_old)
        old, new = statistics.median(old_runs), statistics.median(new_runs)
        print(f"{robots:>6} {old:9.4f} {new:9.4f} {old / new:5.1f}  {same!s:>11}  {differing} of {rays}")
        if not same:
            print("old and new runs differ", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
