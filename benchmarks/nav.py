"""Navigation costs on the arena map: global planning per query (p50 / p99 over random start/goal
pairs, cold = costmap changed so the graph and the Dijkstra tree are rebuilt, warm = same goal
again), the 20 Hz control tick, the obstacle-layer update per scan, the same update against the full
recompute it replaced (one run, the same scans, alternating), the other robots' layer per redraw
against its previous plan band (the same robots, alternating) and the localiser per scan.

`.venv/bin/python -m benchmarks.nav [--queries N] [--seed S]`
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from bus_schema import world
from services.nav.controller import arc
from services.nav.costmap import INSCRIBED, Costmap
from services.nav.geometry import compose, wrap
from services.nav.localiser import Localiser
from services.nav.navigator import GoalSpec, Navigator
from services.nav.planner import Planner
from services.nav.raycast import raycast, scan_angles
from services.nav.robots_layer import F64, U8, OtherRobot, RobotsLayer


def free_point(cm: Costmap, rng: np.random.Generator) -> tuple[float, float]:
    while True:
        x, y = rng.uniform(-3.9, 2.9), rng.uniform(-2.9, 2.9)
        if cm.cost_at(x, y) < INSCRIBED:
            return float(x), float(y)


def pct(values: list[float]) -> str:
    a = np.asarray(values) * 1e3
    return f"p50 {np.percentile(a, 50):7.3f} ms   p99 {np.percentile(a, 99):7.3f} ms   max {a.max():7.3f} ms"


def bench_planner(queries: int, rng: np.random.Generator) -> None:
    cm = Costmap(world.occupancy_grid())
    planner = Planner(cm)
    cold: list[float] = []
    warm: list[float] = []
    lengths: list[float] = []
    for _ in range(queries):
        start, goal = free_point(cm, rng), free_point(cm, rng)
        cm.version += 1  # as after a scan changed the obstacle layer: rebuild everything
        t0 = time.perf_counter()
        plan = planner.plan(start, goal, 0.25)
        cold.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        planner.plan(free_point(cm, rng), goal, 0.25)  # replanning from elsewhere to the same goal
        warm.append(time.perf_counter() - t0)
        if plan.ok:
            lengths.append(plan.length)
    print(f"global plan, cold ({queries} random pairs):  {pct(cold)}")
    print(f"global plan, warm (same goal, same costmap): {pct(warm)}")
    print(f"  paths found {len(lengths)}/{queries}, mean length {np.mean(lengths):.2f} m")


def bench_control() -> None:
    grid = world.occupancy_grid()
    nav = Navigator(Costmap(grid))
    angles = scan_angles()
    pose = world.start_pose("robot1", 1)
    ticks: list[float] = []
    plan_ticks: list[float] = []
    scans: list[float] = []
    t, done = 0.0, 0
    goals = [(2.0, 2.0), (2.0, -2.0), (-2.0, -2.0), (0.0, 0.0), (-2.0, 2.0), (-3.5, 0.0)]
    nav.accept(GoalSpec("g0", *goals[0], None, 0.1), t)
    while done < len(goals) and t < 600.0:
        if round(t / 0.05) % 4 == 0:
            lidar = compose(pose, (world.LIDAR_POSITION[0], 0.0, 0.0))
            ranges = raycast(grid, lidar, angles)
            t0 = time.perf_counter()
            nav.on_scan(lidar, angles, ranges, 0.12, 3.5)
            scans.append(time.perf_counter() - t0)
        planned_before = nav.active.last_plan if nav.active else None
        t0 = time.perf_counter()
        res = nav.step(t, pose, t)
        dt = time.perf_counter() - t0
        (plan_ticks if nav.active is not None and nav.active.last_plan != planned_before else ticks).append(dt)
        x, y, th = arc(pose, res.linear, res.angular, np.array([0.05]))[0]
        pose = (float(x), float(y), wrap(float(th)))
        t = round(t + 0.05, 6)
        if any(s.state.value != "ACTIVE" for s in res.statuses):
            done += 1
            if done < len(goals):
                nav.accept(GoalSpec(f"g{done}", *goals[done], None, 0.1), t)
    print(f"control tick without replanning ({len(ticks)} ticks): {pct(ticks)}")
    print(f"control tick with a replan ({len(plan_ticks)} ticks):     {pct(plan_ticks)}")
    print(f"obstacle layer + inflation per scan ({len(scans)}):     {pct(scans)}")
    share = (sum(ticks) + sum(plan_ticks) + sum(scans)) / max(t, 1e-9)
    print(f"  {done} goals in {t:.0f} s sim; navigation CPU per sim second: {share * 1e3:.1f} ms ({share * 100:.2f} % of a core)")


class FullRecompute(Costmap):
    """The obstacle layer's previous update: clearance and costs of the whole grid at every change."""

    def _recompute(self, changed: object = None) -> None:
        self.lethal = self.static_lethal | self.obstacles
        self.clearance = self._static_clearance if not self.obstacles.any() else self._clearance_of(self.lethal)
        self.cost = self._costs(self.clearance, self.lethal, self._keep_out_mask, self.robots)
        self.version += 1


def bench_obstacle_layer(scans: int) -> None:
    """A robot watches another drive past it (a 0.3 m box on a circle 1 m away), one scan per
    position, into two costmaps: the current windowed update and the full recompute before it.
    Each scan goes to both, in alternating order; their costs are compared after every scan."""
    grid = world.occupancy_grid()
    current, full = Costmap(grid), FullRecompute(grid)
    angles = scan_angles()
    lidar = compose(world.start_pose("robot1", 1), (world.LIDAR_POSITION[0], 0.0, 0.0))
    times: dict[str, list[float]] = {"current": [], "full": []}
    equal = True
    half = round(0.15 / grid.resolution)
    for k in range(scans):
        a = 2 * math.pi * k / 60
        r, c = grid.cell_of(lidar[0] + 1.0 * math.cos(a) + 0.5, lidar[1] + 1.0 * math.sin(a))
        seen = grid.data.copy()
        seen[max(r - half, 0) : r + half + 1, max(c - half, 0) : c + half + 1] = 100
        ranges = raycast(world.OccupancyGrid(seen, grid.resolution, grid.origin), lidar, angles)
        order = (("current", current), ("full", full)) if k % 2 == 0 else (("full", full), ("current", current))
        for name, cm in order:
            t0 = time.perf_counter()
            cm.update_scan(lidar, angles, ranges, 0.12, 3.5)
            times[name].append(time.perf_counter() - t0)
        equal = equal and bool(np.array_equal(current.cost, full.cost) and np.array_equal(current.clearance, full.clearance))
    cur, old = np.median(times["current"]), np.median(times["full"])
    print(f"obstacle layer per scan, full recompute ({scans}):  {pct(times['full'])}")
    print(f"obstacle layer per scan, windowed ({scans}):        {pct(times['current'])}")
    print(f"  median ratio full / windowed {old / cur:.2f}; costs and clearance equal after every scan: {equal}")


class PairsBand(RobotsLayer):
    """The plan band's previous rasterisation: each point against the square of cells round it,
    scattered into the layer with `np.maximum.at`, distances by `hypot`."""

    def _stamp_band(self, out: U8, xy: F64, reach: float, weights: F64) -> None:
        cm = self.costmap
        n = math.ceil(reach / cm.resolution) + 1
        off = np.arange(-n, n + 1)
        row0, col0 = cm.cells_of(xy)
        rows = row0[:, None, None] + off[None, :, None]
        cols = col0[:, None, None] + off[None, None, :]
        cx = cm.origin[0] + (cols + 0.5) * cm.resolution
        cy = cm.origin[1] + (rows + 0.5) * cm.resolution
        near = np.hypot(cx - xy[:, 0, None, None], cy - xy[:, 1, None, None]) < reach
        near &= (rows >= 0) & (rows < cm.height) & (cols >= 0) & (cols < cm.width)
        rr, cc = np.broadcast_arrays(rows, cols)
        cost = np.broadcast_to(np.minimum(weights, float(INSCRIBED)).astype(np.uint8)[:, None, None], near.shape)
        np.maximum.at(out, (rr[near], cc[near]), cost[near])


def bench_robots_layer(redraws: int, rng: np.random.Generator) -> None:
    """Two other robots, each at a random free place with a random 1.5 m plan ahead of it: the
    other robots' layer drawn by the current band and by the previous one (PairsBand), in
    alternating order; the two layers are compared after every redraw."""
    cm = Costmap(world.occupancy_grid())
    layers = {"current": RobotsLayer(cm), "pairs": PairsBand(cm)}
    times: dict[str, list[float]] = {name: [] for name in layers}
    equal = True
    for k in range(redraws):
        others = []
        for name in ("robot2", "robot3"):
            x, y = free_point(cm, rng)
            heading = rng.uniform(-math.pi, math.pi)
            s = np.linspace(0.0, 1.5, 16)
            plan = np.column_stack([x + np.cos(heading) * s, y + np.sin(heading) * s])
            others.append(OtherRobot(name, x, y, plan))
        drawn = {}
        for name in sorted(layers, reverse=k % 2 == 1):
            t0 = time.perf_counter()
            drawn[name] = layers[name].costs(others)
            times[name].append(time.perf_counter() - t0)
        equal = equal and bool(np.array_equal(drawn["current"], drawn["pairs"]))
    cur, old = np.median(times["current"]), np.median(times["pairs"])
    print(f"robots layer per redraw, previous band ({redraws}):  {pct(times['pairs'])}")
    print(f"robots layer per redraw, current band ({redraws}):   {pct(times['current'])}")
    print(f"  median ratio previous / current {old / cur:.2f}; layers equal after every redraw: {equal}")


def bench_localiser(rng: np.random.Generator) -> None:
    grid = world.occupancy_grid()
    angles = scan_angles()
    loc = Localiser(grid, (-3.5, 0.0, 0.0))
    cm = Costmap(grid)
    times = []
    for _ in range(200):
        x, y = free_point(cm, rng)
        truth = (x, y, float(rng.uniform(-math.pi, math.pi)))
        ranges = raycast(grid, compose(truth, (world.LIDAR_POSITION[0], 0.0, 0.0)), angles)
        ranges = np.where(ranges < 3.5, ranges, np.nan)
        loc.map_from_odom = (truth[0] + 0.03, truth[1] - 0.03, truth[2] + 0.02)
        t0 = time.perf_counter()
        loc.update((0.0, 0.0, 0.0), ranges, angles, 0.12, 3.5)
        times.append(time.perf_counter() - t0)
    print(f"localiser, scan registration (200 scans):   {pct(times)}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.nav", description=__doc__)
    parser.add_argument("--queries", type=int, default=300, help="random start/goal pairs")
    parser.add_argument("--scans", type=int, default=300, help="scans of the moving-obstacle comparison")
    parser.add_argument("--redraws", type=int, default=300, help="redraws of the robots-layer comparison")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    bench_planner(args.queries, rng)
    bench_control()
    bench_obstacle_layer(args.scans)
    bench_robots_layer(args.redraws, rng)
    bench_localiser(rng)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
