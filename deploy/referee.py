"""`auro referee OUT`: re-check a finished run offline from its recorded ground truth
(`OUT/truth.jsonl`, written by the simulator's referee) and compare with `summary.json`'s
`referee` block. The geometry here is its own (exact 2-D distances between the robots' body
boxes and the `bus_schema.world` shapes; no pybullet) and so is the item bookkeeping (a replay
of the recorded holder and tally changes; nothing of the simulator's item rules).

It exits 0 when the run broke no rule and both referees agree, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from bus_schema import world
from bus_schema.messages import ITEM_VALUES, Colour

FloatArray = npt.NDArray[np.float64]

# The rule names of the simulator's referee (summary.json's `referee.by_rule`).
RULES = ("penetration", "outside_arena", "two_holders", "item_count", "score_unexplained", "drop_outside_home")
BLOCK_FIELDS = ("steps", "contacts", "violations", "worst_clearance_m", "by_rule", "first")
CLEARANCE_SLACK = 1e-3  # [m] pybullet's distances against the exact ones here
COLOURS = [c.value for c in Colour]


class RefereeError(Exception):
    """The folder holds no run this command can check; the message says why."""


def load_block(out: Path) -> dict[str, Any] | None:
    """The `referee` block for summary.json from the simulator's `OUT/referee.json` (its last
    atomic write), or None when there is none or it is unreadable."""
    try:
        data = json.loads((out / "referee.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or any(k not in data for k in BLOCK_FIELDS):
        return None
    return {k: data[k] for k in BLOCK_FIELDS}


# --- geometry ------------------------------------------------------------------------------


def body_boxes(poses: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Centres (..., 2), yaws (...) and corners (..., 4, 2) [m] of robot body boxes at `poses` (..., 3)."""
    x, y, yaw = poses[..., 0], poses[..., 1], poses[..., 2]
    c, s = np.cos(yaw), np.sin(yaw)
    centre = np.stack([x + c * world.BODY_OFFSET_X, y + s * world.BODY_OFFSET_X], axis=-1)
    return centre, yaw, box_corners(centre, yaw, world.BODY_SIZE[0] / 2, world.BODY_SIZE[1] / 2)


def box_corners(centre: FloatArray, yaw: FloatArray, hx: float, hy: float) -> FloatArray:
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    lx = np.array([-hx, hx, hx, -hx])
    ly = np.array([-hy, -hy, hy, hy])
    return np.stack([centre[..., 0:1] + c * lx - s * ly, centre[..., 1:2] + s * lx + c * ly], axis=-1)


def box_sdf(points: FloatArray, centre: FloatArray, yaw: FloatArray, hx: float, hy: float) -> FloatArray:
    """Signed distance [m] from points (..., K, 2) to boxes (centre (..., 2), yaw (...)); negative inside."""
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    dx, dy = points[..., 0] - centre[..., None, 0], points[..., 1] - centre[..., None, 1]
    lx, ly = np.abs(c * dx + s * dy) - hx, np.abs(-s * dx + c * dy) - hy
    return np.asarray(np.hypot(np.maximum(lx, 0), np.maximum(ly, 0)) + np.minimum(np.maximum(lx, ly), 0), dtype=np.float64)


def box_box(
    a: tuple[FloatArray, FloatArray, FloatArray, float, float], b: tuple[FloatArray, FloatArray, FloatArray, float, float]
) -> FloatArray:
    """Signed distance [m] between boxes a and b (each centre, yaw, corners, hx, hy; leading dims
    broadcast): the gap when apart (attained at a corner of one of them, both being convex), minus
    the penetration depth (the shortest separating push over the four edge normals) when they overlap."""
    ca, ya, pa, hxa, hya = a
    cb, yb, pb_, hxb, hyb = b
    gap = np.minimum(box_sdf(pa, cb, yb, hxb, hyb).min(axis=-1), box_sdf(pb_, ca, ya, hxa, hya).min(axis=-1))
    overlap = np.full(gap.shape, np.inf)
    for yaw in (ya, ya + math.pi / 2, yb, yb + math.pi / 2):
        n = np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)[..., None, :]
        qa, qb = (pa * n).sum(axis=-1), (pb_ * n).sum(axis=-1)
        # The shortest push along this axis that separates them (either way; it covers containment).
        overlap = np.minimum(overlap, np.minimum(qa.max(-1) - qb.min(-1), qb.max(-1) - qa.min(-1)))
    return np.where(overlap > 0, -overlap, gap)


def distances(poses: FloatArray, obstacles: bool) -> tuple[FloatArray, list[str]]:
    """Signed distances [m] (N, R, S + R) from each robot body to each static shape then each robot
    (itself: inf), for poses (N, R, 3); and the bodies' names."""
    shapes = world.static_shapes(obstacles)
    n, r = poses.shape[0], poses.shape[1]
    centre, yaw, corners = body_boxes(poses)
    hx, hy = world.BODY_SIZE[0] / 2, world.BODY_SIZE[1] / 2
    out = np.full((n, r, len(shapes) + r), np.inf)
    for k, shape in enumerate(shapes):
        if isinstance(shape, world.Cylinder):
            at = np.array([[shape.cx, shape.cy]])
            d = box_sdf(np.broadcast_to(at, (n, r, 1, 2)), centre, yaw, hx, hy)[..., 0] - shape.radius
        else:
            sc = np.broadcast_to(np.array([shape.cx, shape.cy]), (n, r, 2))
            sy = np.full((n, r), shape.yaw)
            d = box_box((centre, yaw, corners, hx, hy), (sc, sy, box_corners(sc, sy, shape.hx, shape.hy), shape.hx, shape.hy))
        out[:, :, k] = d
    for i in range(r):
        for j in range(r):
            if i != j:
                a = (centre[:, i], yaw[:, i], corners[:, i], hx, hy)
                b = (centre[:, j], yaw[:, j], corners[:, j], hx, hy)
                out[:, i, len(shapes) + j] = box_box(a, b)
    return out, [s.name for s in shapes]


def outside(poses: FloatArray, tolerance: float) -> npt.NDArray[np.bool_]:
    """(N, R): a body corner lies outside the free interior by more than `tolerance` [m]."""
    corners = body_boxes(poses)[2]
    (x0, x1), (y0, y1) = world.INTERIOR_X, world.INTERIOR_Y
    x, y = corners[..., 0], corners[..., 1]
    bad = (x < x0 - tolerance) | (x > x1 + tolerance) | (y < y0 - tolerance) | (y > y1 + tolerance)
    return np.asarray(bad.any(axis=-1))


# --- the run ---------------------------------------------------------------------------------


@dataclass
class Truth:
    start: dict[str, Any]
    records: list[dict[str, Any]]
    end: dict[str, Any] | None
    truncated: bool  # the last line was cut short (the simulator died while writing it)


def read_truth(path: Path) -> Truth:
    """Parse `truth.jsonl`; raises RefereeError when it is missing or malformed."""
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise RefereeError(f"{path} does not exist: not a run folder, or a run made before the referee") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise RefereeError(f"{path} cannot be read: {exc}") from None
    records: list[dict[str, Any]] = []
    truncated = False
    for number, line in enumerate(lines, 1):
        try:
            record = json.loads(line)
            if (
                not isinstance(record, dict)
                or not isinstance(record.get("k"), str)
                or not isinstance(record.get("t"), float | int)
            ):
                raise ValueError("not a record with kind `k` and stamp `t`")
        except ValueError as exc:
            if number == len(lines):
                truncated = True
                break
            raise RefereeError(f"{path}:{number}: {exc}") from None
        records.append(record)
    if not records or records[0]["k"] != "start":
        raise RefereeError(f"{path} does not begin with a start record")
    start = records[0]
    try:
        robots = [str(r) for r in start["robots"]]
        [Colour(c) for c in start["items"]]
        bool(start["obstacles"])
    except (KeyError, TypeError, ValueError) as exc:
        raise RefereeError(f"{path}: bad start record ({exc})") from None
    if not 1 <= len(robots) <= world.MAX_ROBOTS:
        raise RefereeError(f"{path}: {len(robots)} robots in the start record")
    end = records[-1] if records[-1]["k"] == "end" else None
    return Truth(start, records[1:], end, truncated)


@dataclass
class Verdict:
    steps: int | None
    contacts: int = 0
    worst_clearance: float = math.inf
    by_rule: dict[str, int] = field(default_factory=lambda: dict.fromkeys(RULES, 0))
    first: list[str] = field(default_factory=list)

    @property
    def violations(self) -> int:
        return sum(self.by_rule.values())

    def add(self, stamp: float, rule: str, text: str) -> None:
        self.by_rule[rule] += 1
        if len(self.first) < 10:
            self.first.append(f"t={stamp:.2f} s {rule}: {text}")


def _onsets(flags: npt.NDArray[np.bool_]) -> npt.NDArray[np.bool_]:
    """Where a condition (N, ...) over records starts: true now and not in the record before."""
    before = np.zeros_like(flags)
    before[1:] = flags[:-1]
    return np.asarray(flags & ~before)


def check_bodies(truth: Truth, verdict: Verdict) -> None:
    start = truth.start
    robots = list(start["robots"])
    poses_records = [r for r in truth.records if r["k"] == "poses"]
    if not poses_records:
        return
    stamps = np.array([float(r["t"]) for r in poses_records])
    try:
        poses = np.array([r["p"] for r in poses_records], dtype=np.float64).reshape(len(poses_records), len(robots), 3)
    except (ValueError, TypeError) as exc:
        raise RefereeError(f"bad poses record: {exc}") from None
    contact = float(start.get("contact_distance", 0.0))
    tolerance = float(start.get("penetration_tolerance", 1e-3))
    reach = float(start.get("clearance_reach", 0.25))
    d, names = distances(poses, bool(start["obstacles"]))
    names = names + robots
    s = len(names) - len(robots)
    # A pair of robots is one pair: keep i < j only.
    for i in range(len(robots)):
        for j in range(i + 1):
            d[:, i, s + j] = np.inf
    verdict.worst_clearance = min(reach, float(d.min()))
    verdict.contacts = int(_onsets(d <= contact).sum())
    for n, i, k in zip(*np.nonzero(_onsets(d < -tolerance)), strict=True):
        verdict.add(stamps[n], "penetration", f"{robots[i]} {-d[n, i, k] * 1e3:.1f} mm into {names[k]}")
    for n, i in zip(*np.nonzero(_onsets(outside(poses, tolerance))), strict=True):
        x, y, yaw = poses[n, i]
        verdict.add(stamps[n], "outside_arena", f"{robots[i]} body outside the arena at ({x:.3f}, {y:.3f}, {yaw:.2f})")


def _by_stamp(records: Iterable[dict[str, Any]]) -> list[tuple[float, list[dict[str, Any]]]]:
    groups: dict[float, list[dict[str, Any]]] = defaultdict(list)
    for r in records:
        groups[float(r["t"])].append(r)
    return sorted(groups.items())


def check_items(truth: Truth, verdict: Verdict) -> None:
    robots = list(truth.start["robots"])
    colours = [Colour(c) for c in truth.start["items"]]
    count = len(colours)
    holding: dict[str, int | None] = dict.fromkeys(robots)
    tally_counts = dict.fromkeys(COLOURS, 0)
    tally_values = dict.fromkeys(COLOURS, 0)
    doubled: set[int] = set()
    wrong_count = False
    for stamp, group in _by_stamp(r for r in truth.records if r["k"] in ("hold", "score", "items")):
        credit_counts = dict.fromkeys(COLOURS, 0)
        credit_values = dict.fromkeys(COLOURS, 0)
        for r in group:
            if r["k"] == "items":
                bad = int(r["n"]) != len(colours)
                if bad and not wrong_count:
                    verdict.add(stamp, "item_count", f"{r['n']} items, not {len(colours)}")
                wrong_count = bad
                count = int(r["n"])
            elif r["k"] == "hold":
                robot, item = str(r["robot"]), r["item"]
                before = holding.get(robot)
                x, y = float(r["x"]), float(r["y"])
                if before is not None and before != item:
                    if world.in_home_zone(x, y):
                        colour = colours[before] if 0 <= before < len(colours) else None
                        if colour is not None:
                            credit_counts[colour.value] += 1
                            credit_values[colour.value] += ITEM_VALUES[colour]
                    elif item is None:
                        verdict.add(stamp, "drop_outside_home", f"{robot} let go of item {before} at ({x:.2f}, {y:.2f})")
                holding[robot] = None if item is None else int(item)
        owners: dict[int, list[str]] = defaultdict(list)
        for robot, item in holding.items():
            if item is not None:
                owners[item].append(robot)
        bad_items = {i for i, rs in owners.items() if len(rs) > 1 or not 0 <= i < count}
        for i in sorted(bad_items - doubled):
            verdict.add(stamp, "two_holders", f"item {i} held by {' and '.join(owners[i])}")
        doubled = bad_items
        score = next((r for r in group if r["k"] == "score"), None)
        new_counts = {c: int(score["counts"][c]) for c in COLOURS} if score else tally_counts
        new_values = {c: int(score["values"][c]) for c in COLOURS} if score else tally_values
        for c in COLOURS:
            dc, dv = new_counts[c] - tally_counts[c], new_values[c] - tally_values[c]
            if dc != credit_counts[c] or dv != credit_values[c]:
                verdict.add(stamp, "score_unexplained", f"{c} tally +{dc} (+{dv}) but deliveries in home +{credit_counts[c]}")
        tally_counts, tally_values = new_counts, new_values


def check_run(out: Path) -> tuple[Verdict, Truth]:
    """The offline verdict on run folder `out`; raises RefereeError for a folder it cannot check."""
    if not out.is_dir():
        raise RefereeError(f"{out} is not a folder")
    truth = read_truth(out / "truth.jsonl")
    verdict = Verdict(steps=int(truth.end["steps"]) if truth.end else None)
    check_bodies(truth, verdict)
    check_items(truth, verdict)
    return verdict, truth


def disagreements(verdict: Verdict, block: dict[str, Any] | None) -> list[str]:
    """Where the simulator's block and the offline verdict differ (empty: they agree)."""
    if block is None:
        return ["summary.json has no referee block"]
    problems = []
    by_rule = block.get("by_rule", {})
    for rule in RULES:
        if int(by_rule.get(rule, 0)) != verdict.by_rule[rule]:
            problems.append(f"{rule}: simulator {by_rule.get(rule, 0)}, offline {verdict.by_rule[rule]}")
    if int(block.get("violations", -1)) != verdict.violations:
        problems.append(f"violations: simulator {block.get('violations')}, offline {verdict.violations}")
    if int(block.get("contacts", -1)) != verdict.contacts:
        problems.append(f"contacts: simulator {block.get('contacts')}, offline {verdict.contacts}")
    if verdict.steps is not None and int(block.get("steps", -1)) != verdict.steps:
        problems.append(f"steps: simulator {block.get('steps')}, truth.jsonl {verdict.steps}")
    # The offline check sees poses only at the recorded stamps: never closer than every step did.
    # (Not compared once bodies overlap: Bullet's depth of a deep overlap is no exact figure.)
    online = float(block.get("worst_clearance_m", math.inf))
    if min(online, verdict.worst_clearance) >= 0.0 and verdict.worst_clearance < online - CLEARANCE_SLACK:
        problems.append(f"worst clearance: simulator {block.get('worst_clearance_m')} m, offline {verdict.worst_clearance:.6f} m")
    return problems


# --- the command -----------------------------------------------------------------------------


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "referee",
        help="re-check a finished run's rules offline from OUT/truth.jsonl and compare with summary.json",
        description=__doc__,
    )
    p.add_argument("out", type=Path, help="the run folder (auro up --out)")
    p.set_defaults(func=cmd_referee, subparser=p)


def cmd_referee(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    out: Path = args.out
    summary_path = out / "summary.json"
    try:
        verdict, truth = check_run(out)
        summary = json.loads(summary_path.read_text(encoding="utf-8"))
        if not isinstance(summary, dict):
            raise RefereeError(f"{summary_path} is not a JSON object")
    except FileNotFoundError:
        parser.error(f"OUT: {summary_path} does not exist")
    except ValueError as exc:
        parser.error(f"OUT: {summary_path}: {exc}")
    except RefereeError as exc:
        parser.error(f"OUT: {exc}")
    block = summary.get("referee")
    write = sys.stdout.write
    ended = (
        f"ends at t={truth.end['t']} s"
        if truth.end
        else f"has no end record (the simulator did not finish{', last line cut' if truth.truncated else ''})"
    )
    write(f"truth.jsonl: {len(truth.records)} records, {len(truth.start['robots'])} robot(s); it {ended}\n")
    worst = verdict.worst_clearance
    write(f"offline:   {verdict.violations} violations, {verdict.contacts} contacts, worst clearance {worst:.4f} m\n")
    for rule in RULES:
        if verdict.by_rule[rule]:
            write(f"  {rule}: {verdict.by_rule[rule]}\n")
    for text in verdict.first:
        write(f"  {text}\n")
    if isinstance(block, dict):
        write(
            f"simulator: {block.get('violations')} violations, {block.get('contacts')} contacts, "
            f"worst clearance {block.get('worst_clearance_m')} m, {block.get('steps')} steps\n"
        )
    problems = disagreements(verdict, block if isinstance(block, dict) else None)
    for problem in problems:
        write(f"DISAGREE {problem}\n")
    if not problems:
        write("the offline check agrees with summary.json\n")
    ok = not problems and verdict.violations == 0
    write("OK: no rule broken\n" if ok else "FAILED\n")
    return 0 if ok else 1
