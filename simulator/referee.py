"""The referee: every simulator step it checks the arena's rules on the simulator's own state
(robot bodies in the pybullet arena, the item holders and the tally) and counts contacts and
violations; it also records the ground truth (`truth.jsonl`) that `auro referee` re-checks offline.

Rules (names as in `summary.json`'s `referee.by_rule`):
- `penetration`: a robot body overlaps a wall, an obstacle or another robot by more than
  PENETRATION_TOLERANCE (pybullet closest points; bodies closer than CONTACT_DISTANCE count as a contact);
- `outside_arena`: a corner of a robot body lies outside the free interior;
- `two_holders`: an item is held by two robots, or the holder records disagree;
- `item_count`: the number of items changed;
- `score_unexplained`: the tally changed by other than the deliveries seen (a holder that let go of
  its item strictly inside the home zone);
- `drop_outside_home`: a robot let go of its item, holding nothing, outside the home zone.

A condition that lasts (a body stuck in an obstacle) counts once, when it starts. Only robots that
moved are measured again, and pybullet is asked only about the bodies that the broad phase
(`simulator.broadphase`) cannot rule out within the watched distance (the worst clearance so far),
so a step far from everything costs a few microseconds.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import pybullet as pb

from bus_schema import world
from bus_schema.messages import ITEM_VALUES, Colour
from simulator import broadphase

if TYPE_CHECKING:
    from simulator.arena import Arena
    from simulator.engine import Simulation

Pose = tuple[float, float, float]

RULES = ("penetration", "outside_arena", "two_holders", "item_count", "score_unexplained", "drop_outside_home")
CONTACT_DISTANCE = 0.0  # [m] bodies this close or overlapping touch (Bullet's own contact criterion)
PENETRATION_TOLERANCE = 1e-3  # [m] deeper overlap is a violation; Bullet's box distances are good to ~0.5 mm
CLEARANCE_REACH = 0.1  # [m] the worst clearance is measured up to this (reported as this when nothing came closer)
FIRST_MAX = 10  # violation descriptions kept for the summary
COLOURS = tuple(Colour)
POSE_DIGITS = 5  # truth.jsonl pose rounding [m, rad]: 0.01 mm, far below the tolerance


@dataclass(frozen=True)
class Violation:
    stamp: float  # sim time [s]
    rule: str
    text: str


class TruthLog:
    """`truth.jsonl`: one JSON object per line, written and flushed at once, so a crash loses no
    whole line already written. Kinds (`k`): start, poses, hold, score, items, violation, end."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._file: IO[str] | None = path.open("w", encoding="utf-8")
        self.lines = 0

    def write(self, record: Mapping[str, Any]) -> None:
        if self._file is None:
            return
        self._file.write(json.dumps(record, separators=(",", ":")) + "\n")
        self._file.flush()
        self.lines += 1

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


def write_json_atomic(path: Path, data: Mapping[str, Any]) -> None:
    """Write `data` to `path` through a temporary file and a rename: readers see the old or the new file, whole."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
    tmp.replace(path)


class Referee:
    """Counts contacts and rule violations of one run; see the module docstring."""

    def __init__(
        self,
        arena: Arena,
        robot_ids: Sequence[str],
        item_colours: Sequence[Colour],
        *,
        truth: TruthLog | None = None,
        seed: int | None = None,
        dt: float | None = None,
    ) -> None:
        self.arena = arena
        self.robot_ids = list(robot_ids)
        self.truth = truth
        self.steps = 0
        self.contacts = 0
        self.violations = 0
        self.by_rule: dict[str, int] = dict.fromkeys(RULES, 0)
        self.first: list[Violation] = []
        self.worst_clearance = CLEARANCE_REACH  # [m]
        self.seconds = 0.0  # [s] wall time spent in checks (perf_counter: cheap; thread_time costs microseconds a call here)
        self._shapes = world.static_shapes(arena.with_obstacles)
        self._bounds = broadphase.StaticBounds(arena.with_obstacles)
        self._last: list[Pose | None] = [None] * len(self.robot_ids)
        self._centres: list[tuple[float, float]] = [(math.inf, math.inf)] * len(self.robot_ids)
        r = broadphase.BODY_RADIUS
        (x0, x1), (y0, y1) = world.INTERIOR_X, world.INTERIOR_Y
        self._inner = (x0 + r, x1 - r, y0 + r, y1 - r)  # body centres in here have every corner inside
        self._touching: set[tuple[int, int]] = set()  # (robot index, body order) pairs now in contact
        self._flagged: set[tuple[int, int]] = set()  # pairs now in contact or penetration
        self._active: dict[str, set[Any]] = {rule: set() for rule in RULES}  # lasting conditions now true
        self._changed = False  # a lasting condition started or ended in this step
        self._item_count = len(item_colours)
        self._seen_count = len(item_colours)
        self._poses_at = -math.inf  # sim time of the last poses record [s]
        self._held: dict[str, tuple[int, Colour | None] | None] = dict.fromkeys(self.robot_ids)
        self._counts: dict[Colour, int] = dict.fromkeys(COLOURS, 0)
        self._values: dict[Colour, int] = dict.fromkeys(COLOURS, 0)
        names = [s.name for s in self._shapes] + self.robot_ids
        self._names = names  # by body order: static shapes, then robots
        if truth is not None:
            truth.write(
                {
                    "k": "start", "t": 0.0, "robots": self.robot_ids, "obstacles": arena.with_obstacles,
                    "items": [c.value for c in item_colours], "seed": seed, "dt": dt,
                    "contact_distance": CONTACT_DISTANCE, "penetration_tolerance": PENETRATION_TOLERANCE,
                    "clearance_reach": CLEARANCE_REACH,
                }
            )  # fmt: skip

    # --- the rules ------------------------------------------------------------------------

    def check(self, sim: Simulation) -> None:
        """Check one step of `sim`: bodies always, items on the steps that ran the item rules."""
        start = time.perf_counter()
        poses = [r.pose for r in sim.robots]
        self.bodies(sim.time, poses)
        if sim.rules_checked:
            rules = sim.rules
            self.items(
                sim.time,
                poses,
                held=rules.held,
                item_holders=[i.held_by for i in rules.items],
                item_colours=[i.colour for i in rules.items],
                counts=rules.tally.counts,
                values=rules.tally.values,
            )
        self.seconds += time.perf_counter() - start

    def bodies(self, stamp: float, poses: Sequence[Pose]) -> None:
        """The body rules at sim time `stamp` [s] for robot poses `poses` (map frame, robot order),
        which the arena's bodies are placed at."""
        self.steps += 1
        self._changed = False
        last = self._last
        moved = [i for i, p in enumerate(poses) if p != last[i]]
        if moved:
            watch = max(self.worst_clearance, CONTACT_DISTANCE)
            radius = broadphase.BODY_RADIUS
            limit = watch + radius + broadphase.SLACK
            statics = len(self._shapes)
            flagged = self._flagged
            outside = self._active["outside_arena"]
            x0, x1, y0, y1 = self._inner
            for i in moved:
                pose = last[i] = poses[i]
                cx, cy = self._centres[i] = broadphase.body_centre(*pose)
                # Only a body within its circumradius of the interior's edge can have a corner out.
                edge = not (x0 <= cx <= x1 and y0 <= cy <= y1)
                if edge or i in outside:
                    out = edge and self._outside(pose)
                    text = f"{self.robot_ids[i]} body outside the arena at ({pose[0]:.3f}, {pose[1]:.3f}, {pose[2]:.2f})"
                    self._condition(stamp, "outside_arena", i, out, text)
                near = self._bounds.within(cx, cy, limit)
                for _, k in near:
                    self._pair(stamp, i, k, self._distance(i, self.arena.static_ids[k], watch))
                if flagged:
                    # A pair flagged before and out of reach now ends its contact / penetration.
                    near_set = {k for _, k in near}
                    for key in [key for key in flagged if key[0] == i and key[1] < statics and key[1] not in near_set]:
                        self._pair(stamp, i, key[1], math.inf)
            n = len(poses)
            reach = watch + broadphase.SLACK + 2 * radius
            for i in range(n):
                for j in range(i + 1, n):
                    if i not in moved and j not in moved:
                        continue
                    (ax, ay), (bx, by) = self._centres[i], self._centres[j]
                    if math.hypot(ax - bx, ay - by) <= reach:
                        self._pair(stamp, i, statics + j, self._distance(i, self.arena.robot_ids[j], watch))
                    elif (i, statics + j) in flagged:
                        self._pair(stamp, i, statics + j, math.inf)
        if self.truth is not None and (self._changed or self.steps == 1):
            self._write_poses(stamp, poses)

    def items(
        self,
        stamp: float,
        poses: Sequence[Pose],
        *,
        held: Mapping[str, int | None],
        item_holders: Sequence[str | None],
        item_colours: Sequence[Colour],
        counts: Mapping[Colour, int],
        values: Mapping[Colour, int],
    ) -> None:
        """The item rules at sim time `stamp` [s]: `held` maps robot to item id, `item_holders`
        and `item_colours` are per item id, `counts` / `values` the cumulative tally."""
        if self.truth is not None:
            self._write_poses(stamp, poses)
        n = len(item_holders)
        if n != self._seen_count:
            self._seen_count = n
            if self.truth is not None:
                self.truth.write({"k": "items", "t": stamp, "n": n})
        self._condition(stamp, "item_count", "count", n != self._item_count, f"{n} items, not {self._item_count}")
        owners: dict[int, list[str]] = {}
        for robot, item in held.items():
            if item is not None:
                owners.setdefault(item, []).append(robot)
        bad: dict[int, str] = {}
        for item, robots in owners.items():
            if len(robots) > 1:
                bad[item] = f"item {item} held by {' and '.join(robots)}"
            elif not 0 <= item < n or item_holders[item] != robots[0]:
                bad[item] = f"{robots[0]} holds item {item}, which is not held by it"
        for item, holder in enumerate(item_holders):
            if holder is not None and held.get(holder) != item and item not in bad:
                bad[item] = f"item {item} says {holder} holds it; {holder} holds {held.get(holder)}"
        for item in self._active["two_holders"] - set(bad):
            self._condition(stamp, "two_holders", item, False, "")
        for item, text in bad.items():
            self._condition(stamp, "two_holders", item, True, text)

        credit_counts = dict.fromkeys(COLOURS, 0)
        credit_values = dict.fromkeys(COLOURS, 0)
        for index, robot in enumerate(self.robot_ids):
            now_id = held.get(robot)
            before = self._held[robot]
            if (before[0] if before else None) == now_id:
                continue
            x, y, _ = poses[index]
            if before is not None:
                if world.in_home_zone(x, y):
                    if before[1] is not None:
                        credit_counts[before[1]] += 1
                        credit_values[before[1]] += ITEM_VALUES[before[1]]
                elif now_id is None:
                    self._event(stamp, "drop_outside_home", f"{robot} let go of item {before[0]} at ({x:.2f}, {y:.2f})")
            colour = item_colours[now_id] if now_id is not None and 0 <= now_id < n else None
            self._held[robot] = None if now_id is None else (now_id, colour)
            if self.truth is not None:
                self.truth.write(
                    {"k": "hold", "t": stamp, "robot": robot, "item": now_id, "colour": colour.value if colour else None,
                     "x": round(x, POSE_DIGITS), "y": round(y, POSE_DIGITS)}
                )  # fmt: skip
        if any(counts[c] != self._counts[c] or values[c] != self._values[c] for c in COLOURS) or any(credit_counts.values()):
            for c in COLOURS:
                dc, dv = counts[c] - self._counts[c], values[c] - self._values[c]
                if dc != credit_counts[c] or dv != credit_values[c]:
                    self._event(
                        stamp, "score_unexplained",
                        f"{c.value} tally +{dc} (+{dv}) but deliveries in home +{credit_counts[c]} (+{credit_values[c]})",
                    )  # fmt: skip
            self._counts, self._values = dict(counts), dict(values)
            if self.truth is not None:
                self.truth.write(
                    {"k": "score", "t": stamp, "counts": {c.value: counts[c] for c in COLOURS},
                     "values": {c.value: values[c] for c in COLOURS}}
                )  # fmt: skip

    # --- helpers --------------------------------------------------------------------------

    def _distance(self, index: int, other: int, watch: float) -> float:
        """pybullet's smallest distance [m] between robot `index`'s body and body `other` (inf beyond `watch`)."""
        points = pb.getClosestPoints(self.arena.robot_ids[index], other, watch, physicsClientId=self.arena.client)
        return min((float(p[8]) for p in points), default=math.inf)

    @staticmethod
    def _outside(pose: Pose) -> bool:
        """Whether a corner of the body at `pose` lies outside the free interior by more than the tolerance."""
        x, y, yaw = pose
        c, s = math.cos(yaw), math.sin(yaw)
        hx, hy = world.BODY_SIZE[0] / 2, world.BODY_SIZE[1] / 2
        (x0, x1), (y0, y1) = world.INTERIOR_X, world.INTERIOR_Y
        tol = PENETRATION_TOLERANCE
        for ax in (world.BODY_OFFSET_X - hx, world.BODY_OFFSET_X + hx):
            for ay in (-hy, hy):
                px, py = x + c * ax - s * ay, y + s * ax + c * ay
                if not (x0 - tol <= px <= x1 + tol and y0 - tol <= py <= y1 + tol):
                    return True
        return False

    def _pair(self, stamp: float, index: int, order: int, distance: float) -> None:
        self.worst_clearance = min(self.worst_clearance, distance)
        key = (index, order)
        touching = distance <= CONTACT_DISTANCE
        if touching != (key in self._touching):
            self._changed = True
            if touching:
                self._touching.add(key)
                self.contacts += 1
            else:
                self._touching.discard(key)
        deep = distance < -PENETRATION_TOLERANCE
        if deep or key in self._active["penetration"]:
            text = f"{self.robot_ids[index]} {-distance * 1e3:.1f} mm into {self._names[order]}" if deep else ""
            self._condition(stamp, "penetration", key, deep, text)
        if touching or deep:
            self._flagged.add(key)
        else:
            self._flagged.discard(key)

    def _condition(self, stamp: float, rule: str, key: Any, bad: bool, text: str) -> None:
        """A lasting condition: a violation when it starts, none while it lasts."""
        active = self._active[rule]
        if bad == (key in active):
            return
        self._changed = True
        if bad:
            active.add(key)
            self._event(stamp, rule, text)
        else:
            active.discard(key)

    def _event(self, stamp: float, rule: str, text: str) -> None:
        self.violations += 1
        self.by_rule[rule] += 1
        violation = Violation(stamp, rule, text)
        if len(self.first) < FIRST_MAX:
            self.first.append(violation)
        if self.truth is not None:
            self.truth.write({"k": "violation", "t": stamp, "rule": rule, "text": text})

    def _write_poses(self, stamp: float, poses: Sequence[Pose]) -> None:
        assert self.truth is not None
        if stamp == self._poses_at:
            return
        self._poses_at = stamp
        self.truth.write({"k": "poses", "t": stamp, "p": [[round(v, POSE_DIGITS) for v in p] for p in poses]})

    # --- results --------------------------------------------------------------------------

    def block(self) -> dict[str, Any]:
        """The `referee` block of summary.json."""
        return {
            "steps": self.steps,
            "contacts": self.contacts,
            "violations": self.violations,
            "worst_clearance_m": round(self.worst_clearance, 6),
            "by_rule": dict(self.by_rule),
            "first": [f"t={v.stamp:.2f} s {v.rule}: {v.text}" for v in self.first],
        }

    def finish(self, stamp: float) -> None:
        """Close the truth log with its end record (the run got to its end)."""
        if self.truth is not None:
            self.truth.write({"k": "end", "t": stamp, "steps": self.steps})
            self.truth.close()
