"""The lidar's ray test replayed in numpy: the hit fractions pybullet's `rayTestBatch` reports
for the lidar's fan of level rays, for a fraction of its cost.

Bullet does not intersect rays with shapes analytically. pybullet's batch ray test runs
`btGjkConvexCast`: from the ray start it advances along the ray by the GJK distance to the
shape over the approach speed (conservative advancement) and reports the first step that comes
within 1 mm, if the ray still approaches there. GJK sees a box as its core (the half extents
less the 1 mm collision margin) swept by a sphere of that margin, so edges are rounded; and a
ray is only tested against shapes whose broadphase box (`Boxes.cull_half`) it crosses. For
boxes GJK's distances are exact, so replaying the same steps with exact distances gives
Bullet's fractions to rounding error. Between the boxes' rounded bottom and top edges the
distances and normals do not depend on height, so for the lidar the replay is planar.

Cylinders are not replayed: GJK stops refining once a new support point lies within 1 cm of
an old one, so its cylinder distances are off by up to ~5e-5 m, which moves the 1 mm stopping
point, by centimetres on grazing rays. `near_cylinders` says which rays are Bullet's to answer.

A ray starting inside a box's core does not see that box (Bullet's GJK has no answer there and
usually reports nothing; at some poses it reports a hit at the start instead, which this replay
does not imitate).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from bus_schema import world
from bus_schema.angles import wrap

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]

MARGIN = 1e-3  # collision margin of pybullet's createCollisionShape boxes and cylinders [m]
STOP = 1e-3  # btGjkConvexCast stops advancing this close to a shape [m]
MAX_STEPS = 64  # btGjkConvexCast's iteration limit in double precision
NEAR_CYLINDER = 2e-3  # rays that come this close to a cylinder are Bullet's to answer [m]
_NO_SLOPE = 1e30  # Bullet's BT_LARGE_FLOAT, its inverse of a zero ray direction component


@dataclass(frozen=True)
class Boxes:
    """Vertical boxes as Bullet's ray test sees them from the side: a core (GJK's shape, to be
    rounded by MARGIN) and a cull box about the same centre (where Bullet's broadphase finds
    the body: its world AABB for a static body; the box itself, in the robot's frame, for a
    robot's compound child)."""

    centre: FloatArray  # (B, 2) [m]
    cos: FloatArray  # (B,) cos(yaw)
    sin: FloatArray  # (B,) sin(yaw)
    core: FloatArray  # (B, 2) core half extents [m]
    cull_cos: FloatArray  # (B,) the cull box's axes
    cull_sin: FloatArray  # (B,)
    cull_half: FloatArray  # (B, 2) cull box half extents [m]
    height: FloatArray  # (B,) the boxes stand on the floor [m]

    def __len__(self) -> int:
        return len(self.cos)

    def __add__(self, other: Boxes) -> Boxes:
        return Boxes(*(np.concatenate([a, b]) for a, b in zip(self._fields(), other._fields(), strict=True)))

    def _fields(self) -> tuple[FloatArray, ...]:
        return (self.centre, self.cos, self.sin, self.core, self.cull_cos, self.cull_sin, self.cull_half, self.height)


@dataclass(frozen=True)
class Cylinders:
    """Vertical cylinders: centres (C, 2) [m] and radii (C,) [m]."""

    centre: FloatArray
    radius: FloatArray


Row = tuple[float, float, float, float, float, float]  # cx, cy, hx, hy [m], yaw [rad], height [m]


def boxes(static: list[Row], robots: list[Row]) -> Boxes:
    """Static bodies' boxes (cull box: the world AABB), then robots' (cull box: the box)."""
    rows = []
    for k, (cx, cy, hx, hy, yaw, height) in enumerate(static + robots):
        c, s = math.cos(yaw), math.sin(yaw)
        cull = (1.0, 0.0, abs(c) * hx + abs(s) * hy, abs(s) * hx + abs(c) * hy) if k < len(static) else (c, s, hx, hy)
        rows.append((cx, cy, c, s, hx - MARGIN, hy - MARGIN, *cull, height))
    a = np.array(rows, dtype=np.float64).reshape(-1, 11)
    return Boxes(a[:, 0:2], a[:, 2], a[:, 3], a[:, 4:6], a[:, 6], a[:, 7], a[:, 8:10], a[:, 10])


def wall_rows() -> list[Row]:
    return [(b.cx, b.cy, b.hx, b.hy, b.yaw, b.height) for b in world.walls()]


def obstacle_rows(with_obstacles: bool) -> list[Row]:
    shapes = world.obstacles() if with_obstacles else []
    return [(b.cx, b.cy, b.hx, b.hy, b.yaw, b.height) for b in shapes if isinstance(b, world.Box)]


def robot_rows(poses: list[tuple[float, float, float]]) -> list[Row]:
    """Robot body boxes at map poses (x [m], y [m], yaw [rad])."""
    off, (bx, by) = world.BODY_OFFSET_X, world.BODY_SIZE
    return [(x + math.cos(t) * off, y + math.sin(t) * off, bx / 2, by / 2, t, world.BODY_HEIGHT) for x, y, t in poses]


def cylinders(with_obstacles: bool) -> Cylinders:
    shapes = [s for s in world.obstacles() if isinstance(s, world.Cylinder)] if with_obstacles else []
    return Cylinders(np.array([(s.cx, s.cy) for s in shapes]).reshape(-1, 2), np.array([s.radius for s in shapes]))


def lidar_rays(pose: tuple[float, float, float], angles: npt.NDArray[np.floating[Any]]) -> tuple[FloatArray, FloatArray]:
    """Start and end points (N x 3) [m] of the lidar's rays from a robot at `pose`; the ray of
    index i points at yaw + angles[i]."""
    x, y, yaw = pose
    lx, ly, lz = world.LIDAR_POSITION
    c, s = math.cos(yaw), math.sin(yaw)
    ox, oy = x + c * lx - s * ly, y + s * lx + c * ly
    rmax = world.LIDAR_RANGE[1]
    a = angles + yaw
    n = a.size
    starts = np.empty((n, 3))
    starts[:, 0], starts[:, 1], starts[:, 2] = ox, oy, lz
    ends = np.empty((n, 3))
    ends[:, 0] = ox + rmax * np.cos(a)
    ends[:, 1] = oy + rmax * np.sin(a)
    ends[:, 2] = lz
    return starts, ends


def _to_frame(v: FloatArray, cos: FloatArray | float, sin: FloatArray | float) -> FloatArray:
    """Planar vectors (..., 2) in frames rotated by yaw."""
    out = np.empty(v.shape if v.ndim > np.ndim(cos) else (*np.shape(cos), 2))
    out[..., 0] = cos * v[..., 0] + sin * v[..., 1]
    out[..., 1] = cos * v[..., 1] - sin * v[..., 0]
    return out


def _distance(p: FloatArray, core: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Distance [m] from box-frame points (..., 2) to the rounded boxes with these cores, the
    unit normal there (nan inside the core, where GJK gives no answer), and the distance to
    the core (0 inside)."""
    e = np.maximum(np.abs(p) - core, 0.0)
    dc = np.hypot(e[..., 0], e[..., 1])
    with np.errstate(invalid="ignore", divide="ignore"):
        return dc - MARGIN, np.copysign(e, p) / dc[..., None], dc


def _crosses(o: FloatArray, r: FloatArray, half: FloatArray) -> npt.NDArray[np.bool_]:
    """Bullet's btRayAabb2 for level rays o + t r (t in [0, 1]) and boxes [-half, half], all
    (K, 2); the boxes' height spans the rays'."""
    length = np.hypot(r[:, 0], r[:, 1])
    with np.errstate(invalid="ignore", divide="ignore"):
        u = r / length[:, None]
        inv = np.where(u == 0.0, _NO_SLOPE, 1.0 / u)
    near = np.copysign(half, -inv)
    lo, hi = (near - o) * inv, (-near - o) * inv
    ok = (lo[:, 0] <= hi[:, 1]) & (lo[:, 1] <= hi[:, 0])
    return np.asarray(ok & (np.maximum(lo[:, 0], lo[:, 1]) < length) & (np.minimum(hi[:, 0], hi[:, 1]) > 0.0))


def _extent(o: tuple[float, float], boxes: Boxes, k: int) -> tuple[float, float, float] | None:
    """Box k's cull box seen from o: a reference direction [rad] and the angles [rad] of its
    extent either side of it; None if o lies in it."""
    cx, cy = boxes.centre[k].tolist()
    c, s = float(boxes.cull_cos[k]), float(boxes.cull_sin[k])
    hx, hy = boxes.cull_half[k].tolist()
    ox, oy = o[0] - cx, o[1] - cy
    if abs(c * ox + s * oy) <= hx + 1e-9 and abs(c * oy - s * ox) <= hy + 1e-9:
        return None
    ref = math.atan2(-oy, -ox)  # towards the centre; seen from outside, the corners lie within pi
    rel = [
        wrap(math.atan2(u * s * hx + v * c * hy - oy, u * c * hx - v * s * hy - ox) - ref)
        for u, v in ((1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0))
    ]
    return ref, min(rel), max(rel)


def _fan_window(extent: tuple[float, float, float] | None, yaw: float, n: int) -> IntArray:
    """Indices of a fan's rays (ray i at angle yaw + 2 pi i / n) that can cross a box with
    this extent: an index range widened by a ray each side; all if the start is in the box."""
    if extent is None:
        return np.arange(n)
    ref, lo, hi = extent
    step = 2.0 * math.pi / n
    return np.arange(math.floor((ref + lo - yaw) / step) - 1, math.ceil((ref + hi - yaw) / step) + 2) % n


def _advance(state: FloatArray, lam: FloatArray, d: FloatArray) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
    """The rest of btGjkConvexCast for (ray, box) pairs after their first step: `state` (K, 6)
    holds each pair's start and ray (t in [0, 1]) in the box frame and the box core; `lam` is
    the first step's fraction and `d` the distance [m] it started from. Returns the hit
    fractions (inf for none) and which hits end off the rounded box (maybe past an edge, where
    the ray may miss the cull box)."""
    frac = np.full(len(lam), np.inf)
    unsure = np.zeros(len(lam), dtype=bool)
    pair = np.arange(len(lam))
    for _ in range(MAX_STEPS):
        if pair.size == 0:
            break
        r = state[:, 2:4]
        d_new, normal, _ = _distance(state[:, 0:2] + lam[:, None] * r, state[:, 4:6])
        w = np.einsum("ij,ij->i", normal, r)
        # Bullet keeps the smallest distance seen: a step that came no closer has passed the
        # shape, and Bullet then steps on until it leaves the ray or runs out of steps.
        closer = d_new < d
        hit = closer & ((d_new < 0.0) | ((d_new <= STOP) & (w < 0.0)))
        frac[pair[hit]] = lam[hit]
        unsure[pair[hit & (d_new > 1e-9)]] = True
        with np.errstate(invalid="ignore", divide="ignore"):
            nxt = lam - d_new / w
        go = np.flatnonzero(closer & (d_new > STOP) & (nxt > lam) & (nxt <= 1.0))
        pair, lam, d, state = pair[go], nxt[go], d_new[go], state[go]
    return frac, unsure


def _outside(o: tuple[float, float], boxes: Boxes) -> list[tuple[float, float, float, float]]:
    """Per box: the start's distance [m] to the rounded box and the unit normal there (world
    frame); inf and no normal (0, 0) for a start inside the core. Plain floats: boxes are few."""
    out = []
    for (cx, cy), c, s, (kx, ky) in zip(
        boxes.centre.tolist(), boxes.cos.tolist(), boxes.sin.tolist(), boxes.core.tolist(), strict=True
    ):
        dx, dy = o[0] - cx, o[1] - cy
        lx, ly = c * dx + s * dy, c * dy - s * dx
        ex, ey = max(abs(lx) - kx, 0.0), max(abs(ly) - ky, 0.0)
        dc = math.hypot(ex, ey)
        if dc == 0.0:
            out.append((math.inf, 0.0, 0.0, 0.0))
            continue
        nx, ny = math.copysign(ex, lx) / dc, math.copysign(ey, ly) / dc
        out.append((dc - MARGIN, c * nx - s * ny, s * nx + c * ny, dc))
    return out


def fan_fractions(starts: FloatArray, ends: FloatArray, yaw: float, walls: Boxes, boxes: Boxes) -> FloatArray:
    """Bullet's hit fractions for a lidar fan over the walls and other boxes; 1.0 where nothing
    is hit. The rays start at one point, level, ray i pointing at yaw + 2 pi i / N (as
    `lidar_rays` builds them)."""
    n = len(starts)
    ox, oy, oz = starts[0].tolist()
    if not MARGIN < oz < min(walls.height.min(), boxes.height.min(initial=math.inf)) - MARGIN:
        raise ValueError("fan_fractions takes rays at a height where boxes show their sides")
    o, r = starts[0, :2], ends[:, :2] - starts[:, :2]
    (x0, x1), (y0, y1) = world.INTERIOR_X, world.INTERIOR_Y
    out = np.ones(n)
    first = _outside((ox, oy), walls)
    if x0 < ox < x1 and y0 < oy < y1 and all(f[0] > STOP for f in first):
        # From inside the walls a ray's first step onto the wall it leaves by lands on that
        # wall's face, which is Bullet's hit; the other walls' first steps land beyond it.
        d, nx, ny, _ = np.array(first).T
        v = r[:, :1] * nx + r[:, 1:] * ny  # (n, 4) approach speeds
        with np.errstate(invalid="ignore", divide="ignore"):
            lam = np.where(v < 0.0, -d / v, np.inf).min(axis=1)
        out = np.where(lam < 1.0, lam, 1.0)
        others = boxes
    else:
        others = walls + boxes
    first = _outside((ox, oy), others)
    seen = [k for k, f in enumerate(first) if f[3] > 0.0]  # a ray starting inside a core misses it
    windows = [_fan_window(_extent((ox, oy), others, k), yaw, n) for k in seen]
    if not windows:
        return out
    ray = np.concatenate(windows)
    box = np.repeat(np.array(seen, dtype=np.intp), [w.size for w in windows])
    # The first step, from the shared start's distance and normal to each box.
    d0, nx, ny, _ = np.array(first).T
    d, rr = d0[box], r[ray]
    v = rr[:, 0] * nx[box] + rr[:, 1] * ny[box]
    with np.errstate(invalid="ignore", divide="ignore"):
        lam = -d / v
    frac = np.where((d <= STOP) & (v < 0.0), 0.0, np.inf)  # starts within 1 mm, heading in
    unsure = frac == 0.0
    # Pairs that go on; a first step beyond the wall hit cannot end before it.
    go = np.flatnonzero((d > STOP) & (lam > 0.0) & (lam <= 1.0) & (lam < out[ray]))
    c, s = others.cos[box[go]], others.sin[box[go]]
    state = np.empty((go.size, 6))
    state[:, 0:2] = _to_frame(o - others.centre, others.cos, others.sin)[box[go]]
    state[:, 2:4] = _to_frame(rr[go], c, s)
    state[:, 4:6] = others.core[box[go]]
    frac[go], unsure[go] = _advance(state, lam[go], d[go])
    check = np.flatnonzero(unsure)
    if check.size:
        cb, kb = ray[check], box[check]
        cc, cs = others.cull_cos[kb], others.cull_sin[kb]
        crosses = _crosses(_to_frame(o - others.centre[kb], cc, cs), _to_frame(r[cb], cc, cs), others.cull_half[kb])
        frac[check[~crosses]] = np.inf
    per_box = np.full((len(others), n), np.inf)
    per_box[box, ray] = frac
    return np.asarray(np.minimum(out, per_box.min(axis=0)), dtype=np.float64)


def near_cylinders(starts: FloatArray, ends: FloatArray, cyl: Cylinders) -> FloatArray:
    """For rays sharing their start: a fraction before which each ray stays over NEAR_CYLINDER
    from every cylinder, seen from above (inf if it always does), so Bullet's cylinder hits
    lie beyond it."""
    best = np.full(len(starts), np.inf)
    ox, oy = starts[0, :2].tolist()
    r = ends[:, :2] - starts[:, :2]
    a = r[:, 0] * r[:, 0] + r[:, 1] * r[:, 1]
    longest = math.sqrt(float(a.max(initial=0.0)))
    for (cx, cy), radius in zip(cyl.centre.tolist(), cyl.radius.tolist(), strict=True):
        reach, dist = radius + NEAR_CYLINDER, math.hypot(cx - ox, cy - oy)
        if dist - reach > longest * (1.0 + 1e-9):
            continue
        if dist <= reach:
            return np.zeros(len(starts))
        half_b = (ox - cx) * r[:, 0] + (oy - cy) * r[:, 1]
        disc = half_b * half_b - a * (dist * dist - reach * reach)
        with np.errstate(invalid="ignore", divide="ignore"):
            root = np.sqrt(disc)
            t0, t1 = (-half_b - root) / a, (-half_b + root) / a
        meets = (disc >= 0.0) & (t1 >= 0.0) & (t0 <= 1.0)
        best = np.minimum(best, np.where(meets, np.maximum(t0, 0.0), np.inf))
    return best


def round_ranges(values: FloatArray, digits: int = 4) -> FloatArray:
    """`round(v, digits)` of each value, as Python rounds it (the double nearest the correctly
    rounded decimal), for a fraction of the cost: rint of the scaled value agrees with Python's
    choice except within rounding error of a tie, and those few go to Python."""
    scale = 10.0**digits
    scaled = values * scale
    out = np.rint(scaled) / scale
    near_tie = np.flatnonzero(np.abs(scaled - np.floor(scaled) - 0.5) < 1e-6)
    if near_tie.size:
        out[near_tie] = [round(v, digits) for v in values[near_tie].tolist()]
    return out
