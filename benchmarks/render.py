"""The render camera's cost per frame, before and after on the same frames: the windowed path
as of f191486 (`Before`: every item drawn in every window, windows pasted on a full canvas, the
detector run on all of it, poses read back from pybullet and copied to the item scene each
frame) against the current `Arena.item_detections`, split into sync (item positions, the item
scene), planning (sphere projection, windows), renderer calls (count, pixels), paste and
detection (colour masks, edge checks, contours). After also leaves out the items whose blobs the
detector drops anyway (at the camera plane or cut by the image border, hidden by nothing).

Frames come from 3 robots in the real arena: wandering under a 10 Hz driver (as in
`benchmarks.sim`: about a sixth of the frames see no item) and aimed at items from 0.15-3 m
(every frame has items in view). Times are CPU ms of this thread per frame; before and after
run on each frame in turn, alternating which goes first, so both meet the same load.

Run: `.venv/bin/python -m benchmarks.render [--frames N] [--reference] [--truth OUT/truth.jsonl]`
(--truth: also the frames of a recorded mission, its poses replayed). Fails if before and
after detect differently; with --reference also counts frames where after differs from the
full-frame render (the agreement test's reference).
"""

from __future__ import annotations

import argparse
import json
import math
import random
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pybullet as pb

from bus_schema import world
from simulator import detection, render
from simulator.arena import Arena
from simulator.engine import SimConfig, Simulation
from simulator.render import FULL, Rect, RenderStats

RADIUS = world.ITEM_DIAMETER / 2
Image = npt.NDArray[np.uint8]


class Before:
    """The windowed path as it was (f191486), with the same stats: `detect(pose)` is the old
    `detect_items(Arena.render_items(pose))`."""

    MERGE_SLACK = 4000  # [px²]
    FULL_FRAME_SHARE = 0.6

    def __init__(self, arena: Arena) -> None:
        self.arena = arena
        self.stats = RenderStats(timed=True)
        scene = Arena(len(arena.robot_ids), arena.with_obstacles)
        c = scene.client
        keep = set(scene.robot_ids)
        keep.update(
            i for i, s in zip(scene.static_ids, world.static_shapes(arena.with_obstacles), strict=True) if s not in world.walls()
        )
        for uid in [pb.getBodyUniqueId(n, physicsClientId=c) for n in range(pb.getNumBodies(physicsClientId=c))]:
            if uid not in keep:
                pb.removeBody(uid, physicsClientId=c)
        for item_id, colour in arena._item_colour.items():
            scene.add_item(item_id, colour)
        self.scene = scene

    def close(self) -> None:
        self.scene.close()

    def _centres(self) -> npt.NDArray[np.float64]:
        a = self.arena
        centres = [pb.getBasePositionAndOrientation(b, physicsClientId=a.client)[0] for b in a.item_bodies.values()]
        out = np.array(centres, dtype=np.float64).reshape(-1, 3)
        return out[out[:, 2] > -2.5]

    def _sync(self) -> None:
        a, scene = self.arena, self.scene
        pairs = (*zip(a.robot_ids, scene.robot_ids, strict=True), *((a.item_bodies[k], b) for k, b in scene.item_bodies.items()))
        for mine, theirs in pairs:
            pos, orn = pb.getBasePositionAndOrientation(mine, physicsClientId=a.client)
            pb.resetBasePositionAndOrientation(theirs, pos, orn, physicsClientId=scene.client)

    def _plan(self, camera: tuple[float, float, float, float], centres: npt.NDArray[np.float64]) -> list[Rect] | None:
        rects = render.sphere_rects(camera, centres, RADIUS)
        if rects is None:
            return None
        windows = render.merge_rects(rects, self.MERGE_SLACK)
        return None if sum(r.area for r in windows) > self.FULL_FRAME_SHARE * FULL.area else windows

    @staticmethod
    def _edge_clear(window: Image, rect: Rect) -> bool:
        edges = [
            line
            for inside, line in (
                (rect.y0 > 0, window[0]),
                (rect.y1 < FULL.height, window[-1]),
                (rect.x0 > 0, window[:, 0]),
                (rect.x1 < FULL.width, window[:, -1]),
            )
            if inside
        ]
        return not edges or not render.item_coloured(np.concatenate(edges)[None, :, :]).any()

    def detect(self, pose: tuple[float, float, float]) -> list[detection.Detection]:
        s = self.stats
        t0 = time.thread_time()
        self._sync()
        centres = self._centres()
        t1 = time.thread_time()
        windows = self._plan(self.arena.camera_pose(pose), centres)
        t2 = time.thread_time()
        s.sync, s.planning = s.sync + t1 - t0, s.planning + t2 - t1
        if windows is not None and not windows:
            s.skipped += 1
            return []
        image: Image | None = None
        if windows is not None:
            parts = []
            for n, rect in enumerate(windows):
                t = time.thread_time()
                window = self.scene.render(pose, rect)
                t3 = time.thread_time()
                clear = self._edge_clear(window, rect)
                s.rendering, s.detecting = s.rendering + t3 - t, s.detecting + time.thread_time() - t3
                s.calls, s.pixels = s.calls + 1, s.pixels + rect.area
                if not clear:
                    s.windows, s.fallback = s.windows + n + 1, s.fallback + 1
                    break
                parts.append((rect, window))
            else:
                s.windows, s.windowed = s.windows + len(windows), s.windowed + 1
                t = time.thread_time()
                image = np.full((FULL.height, FULL.width, 3), render.CANVAS_GREY, dtype=np.uint8)
                for rect, window in parts:
                    image[rect.y0 : rect.y1, rect.x0 : rect.x1] = window
                s.pasting += time.thread_time() - t
        else:
            s.full += 1
        if image is None:
            t = time.thread_time()
            image = self.scene.render(pose, FULL)
            s.rendering, s.calls, s.pixels = s.rendering + time.thread_time() - t, s.calls + 1, s.pixels + FULL.area
        t = time.thread_time()
        found = detection.detect_items(image)
        s.detecting += time.thread_time() - t
        return found


def free_pose(rng: random.Random, taken: Sequence[tuple[float, float, float]]) -> tuple[float, float, float]:
    while True:
        x, y = rng.uniform(-3.8, 2.8), rng.uniform(-2.8, 2.8)
        if world.distance_to_static(x, y) > 0.3 and all(math.hypot(x - a, y - b) > 0.5 for a, b, _ in taken):
            return (x, y, rng.uniform(-math.pi, math.pi))


def wandering(sim: Simulation, frames: int) -> Iterator[str]:
    """Robot ids to take a frame of, the robots wandering under a 10 Hz driver, frames at 10 Hz."""
    k = taken = 0
    while taken < frames:
        if k % 10 == 0:
            for i, rid in enumerate(sim.robot_ids):
                sim.command(rid, 0.22, 0.9 * math.sin(0.05 * k + i))
        sim.step()
        if k % 10 == 0:
            for rid in sim.robot_ids:
                yield rid
                taken += 1
        k += 1


def aimed(sim: Simulation, frames: int, seed: int) -> Iterator[str]:
    """Robot ids to take a frame of, each robot placed 0.15-3 m from an item, looking near it."""
    rng = random.Random(seed)
    free = [i for i in sim.rules.items if i.held_by is None]
    for _ in range(0, frames, len(sim.robot_ids)):
        taken: list[tuple[float, float, float]] = []
        for rid in sim.robot_ids:
            for _ in range(50):
                item = rng.choice(free)
                dist, bearing = rng.uniform(0.15, 3.0), rng.uniform(-math.pi, math.pi)
                x, y = item.x - dist * math.cos(bearing), item.y - dist * math.sin(bearing)
                inside = world.INTERIOR_X[0] + 0.3 < x < world.INTERIOR_X[1] - 0.3 and abs(y) < world.INTERIOR_Y[1] - 0.3
                if inside and world.distance_to_static(x, y) > 0.3 and all(math.hypot(x - a, y - b) > 0.5 for a, b, _ in taken):
                    break
            else:
                x, y, _ = free_pose(rng, taken)
            taken.append((x, y, bearing + rng.uniform(-0.4, 0.4)))
            sim.teleport(rid, taken[-1])
        yield from sim.robot_ids


def replayed(sim: Simulation, truth: Path, frames: int) -> Iterator[str]:
    """Robot ids to take a frame of, the robots at the poses a mission's truth.jsonl recorded
    (10 Hz; the item rules run on them, as in the mission)."""
    taken = 0
    for line in truth.read_text().splitlines():
        record = json.loads(line)
        if record["k"] != "poses" or taken >= frames:
            continue
        for rid, (x, y, yaw) in zip(sim.robot_ids, record["p"], strict=True):
            sim.teleport(rid, (x, y, yaw))
        if sim.rules.check(record["t"], {r.robot_id: (r.pose[0], r.pose[1]) for r in sim.robots}):
            sim._sync_items()
        for rid in sim.robot_ids:
            yield rid
            taken += 1


def measure(
    source: str, frames: int, seed: int, reference: bool, truth: Path | None = None
) -> tuple[RenderStats, RenderStats, int, int, int]:
    """Before's and after's stats over the same frames; frames where they differ, and (with
    `reference`) where after differs from the full-frame render, and the items it reports."""
    robots = 3 if truth is None else len(json.loads(truth.read_text().splitlines()[0])["robots"])
    sim = Simulation(SimConfig(robots=robots, seed=seed, camera="render"))
    before = Before(sim.arena)
    after = RenderStats(timed=True)
    differ = off = items = 0
    sim.arena.item_detections(sim.robots[0].pose)  # builds the item scene (Before builds its own above)
    try:
        if truth is not None:
            ids = replayed(sim, truth, frames)
        else:
            ids = wandering(sim, frames) if source == "wander" else aimed(sim, frames, seed)
        for n, rid in enumerate(ids):
            pose = sim.robot(rid).pose
            runs = {}
            for which in ("before", "after") if n % 2 == 0 else ("after", "before"):
                start = time.thread_time()
                if which == "before":
                    runs[which] = before.detect(pose)
                    before.stats.seconds += time.thread_time() - start
                else:
                    runs[which] = sim.arena.item_detections(pose, after)
                    after.seconds += time.thread_time() - start
            differ += runs["before"] != runs["after"]
            items += len(runs["after"])
            if reference:
                off += detection.detect_items(sim.render(rid)) != runs["after"]
    finally:
        before.close()
        sim.close()
    return before.stats, after, differ, off, items


def row(label: str, s: RenderStats) -> str:
    ms = 1e3 / s.frames
    return (
        f"{label:>7} {ms * s.seconds:7.2f} {ms * s.sync:6.2f} {ms * s.planning:6.2f} {ms * s.rendering:7.2f} "
        f"{s.calls / s.frames:6.2f} {s.pixels / s.frames / 1e3:7.1f}k {ms * s.pasting:6.2f} {ms * s.detecting:7.2f}   "
        f"{100 * s.skipped / s.frames:4.0f}% {100 * (s.full + s.fallback) / s.frames:4.1f}% {s.fallback:>3} "
        f"{100 * s.around / s.frames:5.1f}%"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.render", description=__doc__)
    parser.add_argument("--frames", type=int, default=600, help="frames per source and seed")
    parser.add_argument("--reference", action="store_true", help="also compare with the full-frame render")
    parser.add_argument("--truth", type=Path, help="also replay the robot poses of a mission's truth.jsonl (auro up --out)")
    args = parser.parse_args(argv)
    print(
        "CPU ms per frame: total = sync + plan + render + paste + detect (+ bookkeeping); calls and pixels per frame; "
        "frames with no item in view, full frames, fallbacks, frames leaving out items at the camera or cut by the border"
    )
    print(
        f"{'':>16} {'':>7} {'total':>7} {'sync':>6} {'plan':>6} {'render':>7} {'calls':>6} {'pixels':>8} {'paste':>6} "
        f"{'detect':>7}   {'none':>5} {'full':>5} {'fb':>3} {'skip':>6}"
    )
    failed = False
    sources: list[tuple[str, int, Path | None]] = [("wander", 1, None), ("wander", 2, None), ("aimed", 3, None)]
    if args.truth is not None:
        sources.append(("replay", int(json.loads(args.truth.read_text().splitlines()[0])["seed"]), args.truth))
    for source, seed, truth in sources:
        old, new, differ, off, items = measure(source, args.frames, seed, args.reference, truth)
        print(f"{source:>6} seed {seed} {new.frames:>4} " + row("before", old).lstrip())
        checks = f"  differ {differ}" + (f", from full frame {off} ({items} items)" if args.reference else "")
        print(f"{'':>16} " + row("after", new).lstrip() + checks)
        print(f"{'':>16} {'gain':>7} {old.seconds / new.seconds:6.2f}x")
        failed = failed or differ > 0
    if failed:
        print("before and after detected differently", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
