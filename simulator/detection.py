"""Item detection from the robot camera, in the original assessment's pixel convention.

`detect_items` is the original sensor's OpenCV pipeline on a rendered RGB image: HSV
thresholds per colour, external contours kept when their 1 %-of-perimeter polygon is convex
with more than 8 vertices and they do not touch the image border, then minEnclosingCircle.
`project_spheres` + `resolve_overlaps` give the same output analytically (the "fast" camera):
each sphere's silhouette is projected through the pinhole model and enclosed the same way,
spheres that would touch the border, be too small to pass the polygon test, or be partly hidden
behind a nearer item are dropped. Occlusion by walls, obstacles and robots is left to the
caller's ray tests. Pure numpy and OpenCV; no bus.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np
import numpy.typing as npt

from bus_schema import world
from bus_schema.messages import ITEM_VALUES, Colour

W, H = world.CAMERA_WIDTH, world.CAMERA_HEIGHT
F = world.FOCAL_LENGTH  # [px]

# OpenCV hue is 0..180. Saturation and value bounds are shared by every colour.
HUE_RANGES: dict[Colour, tuple[tuple[int, int], ...]] = {
    Colour.RED: ((0, 10), (170, 180)),
    Colour.GREEN: ((45, 85),),
    Colour.BLUE: ((110, 130),),
}
S_RANGE = (100, 255)
V_RANGE = (20, 255)
MIN_VERTICES = 9  # "more than 8"
POLY_EPSILON = 0.01  # of the contour perimeter

# Calibrated against the render pipeline over random placements (tests/test_sim_detection.py):
# the rasterised contour runs through boundary pixel centres, so its enclosing circle is about
# 0.6 px smaller than the true silhouette's; pybullet's image puts a continuous image point
# (u, v) at pixel index (u, v - 1); and discs under about 11.75 px radius come out of the
# 1 %-perimeter polygon non-convex (pixel steps), so the original pipeline drops them, which
# limits detection to about 3.4 m.
CONTOUR_INSET = 0.6  # [px]
PIXEL_OFFSET = (0.0, -1.0)  # render pixel index minus continuous image coordinate [px]
MIN_SILHOUETTE_RADIUS = 11.75  # [px]
SILHOUETTE_POINTS = 32
_PHI = np.linspace(0.0, 2.0 * math.pi, SILHOUETTE_POINTS, endpoint=False)
_COS, _SIN = np.cos(_PHI), np.sin(_PHI)


@dataclass(frozen=True)
class Detection:
    x: int  # int(320 - cx) [px], positive = left of centre
    y: int  # int(240 - cy) [px], positive = above centre
    diameter: int  # 2 * int(r) [px]
    colour: Colour

    @property
    def value(self) -> int:
        return ITEM_VALUES[self.colour]


def _detection(cx: float, cy: float, r: float, colour: Colour) -> Detection:
    return Detection(int(W / 2 - cx), int(H / 2 - cy), 2 * int(r), colour)


# --- render pipeline ---------------------------------------------------------------------


COLOURS = (Colour.RED, Colour.GREEN, Colour.BLUE)  # the order detections come in

Mask = npt.NDArray[np.uint8]


def colour_mask(hsv: npt.NDArray[np.uint8], colour: Colour) -> Mask:
    """255 where `hsv` passes `colour`'s thresholds, else 0 (the union of its hue bands)."""
    mask: Mask | None = None
    for lo, hi in HUE_RANGES[colour]:
        band = np.asarray(cv2.inRange(hsv, (lo, S_RANGE[0], V_RANGE[0]), (hi, S_RANGE[1], V_RANGE[1])), dtype=np.uint8)
        mask = band if mask is None else np.asarray(cv2.bitwise_or(mask, band), dtype=np.uint8)
    assert mask is not None
    return mask


def colour_masks(rgb: npt.NDArray[np.uint8]) -> tuple[Mask, ...]:
    """The detector's threshold mask of each of COLOURS for an RGB image (or part of one)."""
    hsv: npt.NDArray[np.uint8] = np.asarray(cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV), dtype=np.uint8)
    return tuple(colour_mask(hsv, colour) for colour in COLOURS)


def detect_in_masks(masks: Sequence[Mask], origin: tuple[int, int] = (0, 0), size: tuple[int, int] = (W, H)) -> list[Detection]:
    """`detect_items` from the colour masks of a `size` (width, height) image, or of the part of
    it at `origin` (x, y) [px] outside which every mask is empty: findContours traces the same
    contours there (raster order is kept within the part) at the same image coordinates."""
    width, height = size
    found: list[Detection] = []
    for colour, mask in zip(COLOURS, masks, strict=True):
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE, offset=origin)
        for contour in contours:
            bx, by, bw, bh = cv2.boundingRect(contour)
            if bx <= 0 or by <= 0 or bx + bw >= width or by + bh >= height:
                continue
            approx = cv2.approxPolyDP(contour, POLY_EPSILON * cv2.arcLength(contour, True), True)
            if len(approx) < MIN_VERTICES or not cv2.isContourConvex(approx):
                continue
            (cx, cy), r = cv2.minEnclosingCircle(contour)
            found.append(_detection(cx, cy, r, colour))
    return found


def detect_items(rgb: npt.NDArray[np.uint8]) -> list[Detection]:
    """Items seen in an RGB image (H x W x 3, row 0 at the top), in colour order RED, GREEN, BLUE."""
    height, width = rgb.shape[:2]
    return detect_in_masks(colour_masks(rgb), (0, 0), (width, height))


# --- analytic ("fast") pipeline ------------------------------------------------------------


@dataclass(frozen=True)
class Projection:
    """One sphere's image: centre (cx, cy) and radius r in pixel-index coordinates [px]."""

    index: int  # into the caller's sphere array
    colour: Colour
    depth: float  # camera to sphere centre [m]
    cx: float
    cy: float
    r: float
    clean: bool = True  # False when an occluder cuts into it

    def detection(self) -> Detection:
        return _detection(self.cx, self.cy, self.r, self.colour)


def to_camera(camera: tuple[float, float, float, float], points: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """World points (N x 3) in the camera frame: x forward, y left, z up [m]."""
    x, y, z, yaw = camera
    c, s = math.cos(yaw), math.sin(yaw)
    d = points - np.array([x, y, z])
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)


def project_spheres(
    camera: tuple[float, float, float, float],
    centres: npt.NDArray[np.float64],
    radius: float,
    colours: Sequence[Colour],
    *,
    min_radius: float = MIN_SILHOUETTE_RADIUS,
    clip_border: bool = True,
) -> list[Projection]:
    """Image discs of spheres (world centres N x 3, common radius [m]) with a silhouette radius
    of at least `min_radius` [px]. With `clip_border` discs touching the frame's border are
    left out; without, they are kept (marked not clean) if any part is in the frame."""
    if len(centres) == 0:
        return []
    pc = to_camera(camera, centres)
    dist = np.linalg.norm(pc, axis=1)
    # Cheap cull: in front of the camera, outside the sphere, roughly within the field of view.
    half = math.atan(W / 2 / F)
    keep = (pc[:, 0] > radius + 0.02) & (dist > radius * 1.01)
    bearing = np.abs(np.arctan2(pc[:, 1], pc[:, 0]))
    keep &= bearing < half + np.arcsin(np.minimum(1.0, radius / np.maximum(dist, 1e-9)))
    idx = np.flatnonzero(keep)
    if idx.size == 0:
        return []
    c, d = pc[idx], dist[idx]
    # Silhouette: the circle where the tangent cone from the camera touches each sphere.
    k = 1.0 - (radius / d) ** 2
    centre, rho = c * k[:, None], radius * np.sqrt(k)
    a = c / d[:, None]
    # e1 = axis x up (or axis x y for a sphere nearly overhead), e2 = axis x e1: written out,
    # since np.cross on tiny arrays costs more than the rest of the projection.
    up = np.abs(a[:, 2]) < 0.9
    e1 = np.where(up[:, None], np.stack([a[:, 1], -a[:, 0], np.zeros_like(d)], axis=1),
                  np.stack([-a[:, 2], np.zeros_like(d), a[:, 0]], axis=1))  # fmt: skip
    e1 /= np.linalg.norm(e1, axis=1)[:, None]
    e2 = np.stack(
        [
            a[:, 1] * e1[:, 2] - a[:, 2] * e1[:, 1],
            a[:, 2] * e1[:, 0] - a[:, 0] * e1[:, 2],
            a[:, 0] * e1[:, 1] - a[:, 1] * e1[:, 0],
        ],
        axis=1,
    )
    rim = centre[:, None, :] + rho[:, None, None] * (_COS[None, :, None] * e1[:, None, :] + _SIN[None, :, None] * e2[:, None, :])
    ahead = np.all(rim[:, :, 0] > 1e-3, axis=1)
    depth = np.where(rim[:, :, 0] > 1e-3, rim[:, :, 0], 1.0)
    # Pinhole projection into render pixel-index coordinates.
    u = W / 2 - F * rim[:, :, 1] / depth + PIXEL_OFFSET[0]
    v = H / 2 - F * rim[:, :, 2] / depth + PIXEL_OFFSET[1]
    umin, umax, vmin, vmax = u.min(axis=1), u.max(axis=1), v.min(axis=1), v.max(axis=1)
    inside = ahead & (umax >= 0) & (vmax >= 0) & (umin <= W - 1) & (vmin <= H - 1)
    touches = (umin < 0.5) | (vmin < 0.5) | (umax > W - 1.5) | (vmax > H - 1.5)
    out: list[Projection] = []
    for n in np.flatnonzero(inside & ~touches if clip_border else inside):
        (cx, cy), r = cv2.minEnclosingCircle(np.stack([u[n], v[n]], axis=1).astype(np.float32))
        if r < min_radius:
            continue
        i = int(idx[n])
        # A blob touching the border is never reported, but it still merges with its neighbours.
        out.append(Projection(i, colours[i], float(d[n]), cx, cy, r - CONTOUR_INSET, clean=not bool(touches[n])))
    return out


# Horizontal offsets (fractions of the radius) of the occlusion samples across a sphere. Walls,
# obstacles and robot bodies have vertical edges in the image, so one row of samples tells how
# much of the disc is cut off, and from which side.
OCCLUSION_SAMPLES = np.linspace(-0.9, 0.9, 9)


def occlusion_points(
    camera: tuple[float, float, float, float], centre: npt.NDArray[np.float64], radius: float
) -> npt.NDArray[np.float64]:
    """World points across the sphere's horizontal silhouette diameter, from image left to
    right (the order of OCCLUSION_SAMPLES): ray-test them from the camera for occlusion."""
    dx, dy = centre[0] - camera[0], centre[1] - camera[1]
    norm = math.hypot(dx, dy) or 1.0
    left = np.array([-dy / norm, dx / norm, 0.0])  # horizontal, to the camera's left
    # Image u grows to the right, so the leftmost image sample is the most-left world point.
    return np.asarray(centre[None, :] + radius * (-OCCLUSION_SAMPLES)[:, None] * left[None, :], dtype=np.float64)


def clip_projection(p: Projection, visible: Sequence[bool]) -> Projection | None:
    """The disc given which occlusion samples (left to right) can be seen: unchanged when all
    can, None when none can, otherwise marked not clean. A disc cut by a wall, obstacle or
    robot edge almost always fails the render pipeline's polygon test (the straight cut and
    its pixel steps break convexity or leave too few vertices), so it is not reported, but it
    still spoils any same-colour blob it touches."""
    flags = list(visible)
    if all(flags):
        return p
    if not any(flags):
        return None
    return replace(p, clean=False)


def hull_perimeter(r1: float, r2: float, gap: float) -> float:
    """Perimeter [px] of the convex hull of two overlapping discs (approxPolyDP's tolerance is
    1 % of the contour's perimeter, which this approximates)."""
    big, small = max(r1, r2), min(r1, r2)
    if gap + small <= big:
        return 2.0 * math.pi * big
    theta = math.asin(min(1.0, (big - small) / gap))
    return 2.0 * math.sqrt(max(0.0, gap * gap - (big - small) ** 2)) + big * (math.pi + 2 * theta) + small * (math.pi - 2 * theta)


def union_notch(r1: float, r2: float, gap: float) -> float:
    """How deep [px] the waist of two overlapping discs' union cuts into its convex hull."""
    big, small = max(r1, r2), min(r1, r2)
    a = (gap * gap + big * big - small * small) / (2.0 * gap)
    h = math.sqrt(max(0.0, big * big - a * a))
    nx = (big - small) / gap
    return big - (nx * a + math.sqrt(max(0.0, 1.0 - nx * nx)) * h)


def _enclose(a: Projection, b: Projection) -> Projection:
    gap = math.hypot(b.cx - a.cx, b.cy - a.cy)
    if gap + b.r <= a.r:
        return a
    if gap + a.r <= b.r:
        return Projection(a.index, a.colour, a.depth, b.cx, b.cy, b.r)
    r = (gap + a.r + b.r) / 2.0
    ux, uy = (b.cx - a.cx) / gap, (b.cy - a.cy) / gap
    return Projection(a.index, a.colour, a.depth, a.cx + (r - a.r) * ux, a.cy + (r - a.r) * uy, r)


def resolve_overlaps(
    projections: Sequence[Projection], min_radius: float = MIN_SILHOUETTE_RADIUS - CONTOUR_INSET
) -> list[Detection]:
    """What the render pipeline makes of discs that overlap in the image (near to far):

    - a disc wholly behind a nearer one is hidden;
    - a disc partly behind a nearer one of another colour has a bite out of it and, like a
      disc cut by an occluder, fails the polygon test;
    - a same-colour disc merges with the nearer one's blob: if the union's waist is shallower
      than the tolerance the blob stays convex and is reported once with the enclosing circle
      of both, otherwise the blob is concave and neither is reported.

    Blobs whose enclosing radius ends under `min_radius` [px] are too small to pass the
    polygon test. Pass every disc, however small, so that small ones still spoil blobs they
    touch. Output in colour order like `detect_items`, nearest first within a colour.
    """
    ordered = sorted(projections, key=lambda p: p.depth)
    blob_of: list[int] = []  # disc -> blob index
    blobs: list[Projection | None] = []  # None: a concave blob, not reported
    for j, far in enumerate(ordered):
        merge_into: set[int] = set()
        lost = not far.clean
        for i, near in enumerate(ordered[:j]):
            gap = math.hypot(far.cx - near.cx, far.cy - near.cy)
            if gap >= far.r + near.r + 1.0:
                continue
            if gap + far.r <= near.r:
                lost = True  # hidden behind it
                continue
            if near.colour != far.colour:
                lost = True
            else:
                merge_into.add(blob_of[i])
                g = max(gap, 1e-6)
                if union_notch(far.r, near.r, g) >= POLY_EPSILON * hull_perimeter(far.r, near.r, g):
                    blobs[blob_of[i]] = None
        if merge_into:
            target = min(merge_into)
            merged: Projection | None = None if lost else far
            for b in sorted(merge_into):
                blob = blobs[b]
                merged = None if blob is None or merged is None else _enclose(blob, merged)
                if b != target:
                    blobs[b] = None
            blobs[target] = merged
            blob_of.append(target)
        else:
            blob_of.append(len(blobs))
            blobs.append(None if lost else far)
    kept = [b for b in blobs if b is not None and b.r >= min_radius]
    rank = {Colour.RED: 0, Colour.GREEN: 1, Colour.BLUE: 2}
    kept.sort(key=lambda p: (rank[p.colour], p.depth))
    return [p.detection() for p in kept]
