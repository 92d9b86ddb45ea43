"""Windowed camera rendering: render only the parts of the camera image where items can be.

The render-mode detector finds items by colour, and nothing in the arena but the items passes
its colour thresholds (floor, obstacles and sky are grey or white, zero saturation; walls,
home patch and robots are yellow, cyan and magenta, OpenCV hues 30, 90 and 150, outside the
red 0-10/170-180, green 45-85 and blue 110-130 bands, at every shade). So a frame with no item
in view is not rendered at all; otherwise only rectangles around the items' exact image
bounding boxes (plus a margin) are, each through an off-centre projection matrix that puts
the full frame's pixels of that rectangle into the window, drawing only the items whose image
lies in it (the renderer pays for every body it draws and every pixel one covers). The
detector's colour masks are computed on the windows alone and traced in their bounding
rectangle, which gives what `detection.detect_items` gives on the windows pasted on a
floor-grey canvas (`Frame.image`). `render_frame` checks that no item-coloured pixel lies on a
window edge inside the image (a blob cut by a window edge could pass for a whole one); if one
does, it renders the full frame. Pure numpy and OpenCV; the caller supplies the renderer
(`Arena.item_detections`).
"""
from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from bus_schema import world
from bus_schema.messages import Colour
from simulator import detection

W, H = world.CAMERA_WIDTH, world.CAMERA_HEIGHT
F = world.FOCAL_LENGTH  # [px]
MARGIN = 4  # [px] around each item's image bounding box
MERGE_SLACK = 4000  # [px²] extra area worth rendering to save one render call (~0.35 ms each)
FULL_FRAME_SHARE = 0.6  # render the full frame when the windows would cover more of it
NEAR_CLEARANCE = 0.02  # [m] a sphere this close to the camera plane is bounded by a full frame
# pybullet draws a sphere as a polyhedron inside it (inradius about 0.956 of the radius) and
# TinyRenderer culls back faces, so from well inside a sphere none of it shows: a robot parked
# over an item does not see that item.
INSIDE_INVISIBLE = 0.8  # [sphere radii] camera to sphere centre
# pybullet's polyhedron holds the ball of about 0.956 of the sphere's radius; less, to be safe.
INRADIUS_SHARE = 0.9
CUT_BEYOND = 2.0  # [px] how far beyond the image border a sphere's image must reach to count as cut
MIN_FILL = 4000  # [px²] an inner rectangle left unrendered must pay for the three more render calls
INNER_MARGIN = 2  # [px] an inner rectangle's clearance from the drawn sphere's edge
CANVAS_GREY = 128  # outside the windows: the floor's grey, zero saturation, never an item

Image = npt.NDArray[np.uint8]


@dataclass(frozen=True)
class Rect:
    """Pixel rectangle [x0, x1) x [y0, y1) of the camera image (row 0 at the top)."""

    x0: int
    y0: int
    x1: int
    y1: int

    @property
    def width(self) -> int:
        return self.x1 - self.x0

    @property
    def height(self) -> int:
        return self.y1 - self.y0

    @property
    def area(self) -> int:
        return self.width * self.height

    def union(self, other: Rect) -> Rect:
        return Rect(min(self.x0, other.x0), min(self.y0, other.y0), max(self.x1, other.x1), max(self.y1, other.y1))

    def touches(self, other: Rect) -> bool:
        """Overlapping or sharing an edge or corner (a blob could run from one to the other)."""
        return self.x0 <= other.x1 and other.x0 <= self.x1 and self.y0 <= other.y1 and other.y0 <= self.y1


FULL = Rect(0, 0, W, H)


def window_projection(projection: Sequence[float], rect: Rect) -> list[float]:
    """The OpenGL projection matrix (column-major, as pybullet takes it) that renders `rect` of
    the image `projection` renders at W x H, at the same pixel scale: the frustum's side planes
    moved onto the rectangle's edges (an off-centre, asymmetric frustum). Depth is unchanged."""
    p = np.asarray(projection, dtype=np.float64).reshape(4, 4).T  # row-major
    sx, sy = rect.width / W, rect.height / H
    cx = (rect.x0 + rect.x1) / W - 1.0  # window centre in normalised device coordinates
    cy = 1.0 - (rect.y0 + rect.y1) / H  # NDC y grows upwards, rows downwards
    ndc = np.array([[1 / sx, 0, 0, -cx / sx], [0, 1 / sy, 0, -cy / sy], [0, 0, 1, 0], [0, 0, 0, 1]])
    return [float(v) for v in (ndc @ p).T.reshape(-1)]


def _tan_range(forward: float, side: float, radius: float) -> tuple[float, float]:
    """Extreme values of side/forward over a disc of `radius` centred (forward, side) that lies
    wholly ahead of the camera (forward > radius): the slopes of its tangents from the camera."""
    dist = math.hypot(forward, side)
    bearing, half = math.atan2(side, forward), math.asin(radius / dist)
    return math.tan(bearing - half), math.tan(bearing + half)


def sphere_rects(
    camera: tuple[float, float, float, float], centres: npt.NDArray[np.float64], radius: float, margin: int = MARGIN
) -> list[Rect] | None:
    """`indexed_rects` without the sphere indices."""
    indexed = indexed_rects(camera, centres, radius, margin)
    return None if indexed is None else [rect for _, rect in indexed]


def indexed_rects(
    camera: tuple[float, float, float, float], centres: npt.NDArray[np.float64], radius: float, margin: int = MARGIN
) -> list[tuple[int, Rect]] | None:
    """`split_rects`' rectangles, or None when a sphere near the camera plane could be in view:
    no finite window bounds that one."""
    split = split_rects(camera, centres, radius, margin)
    return None if split.near else split.rects


@dataclass(frozen=True)
class Split:
    """The spheres of a frame by how they can be rendered (indices into the caller's centres)."""

    rects: list[tuple[int, Rect]]  # (sphere, the window holding its image)
    near: list[int]  # near the camera plane, maybe in view: no finite window holds the image
    cut: list[int]  # of those with a window: the drawn sphere's image certainly crosses the image border


def split_rects(
    camera: tuple[float, float, float, float], centres: npt.NDArray[np.float64], radius: float, margin: int = MARGIN
) -> Split:
    """(index into `centres`, window) per sphere (world centres N x 3, common radius [m]) that
    holds its image plus `margin` [px], clipped to the image; the spheres near the camera plane
    that could be in view; and the windowed ones whose drawn polyhedron (holding the ball of
    INRADIUS_SHARE * radius) has an image reaching more than CUT_BEYOND px beyond the image
    border. Spheres out of view or around the camera (see INSIDE_INVISIBLE) are in none.

    The bounds are exact, not a projected disc's: image u depends only on left/forward, so its
    extremes over the sphere are those over its footprint disc in the horizontal plane (the
    tangent bearings from the camera); likewise v with up/forward."""
    rects: list[tuple[int, Rect]] = []
    near: list[int] = []
    cut: list[int] = []
    if len(centres) == 0:
        return Split(rects, near, cut)
    pc = detection.to_camera(camera, centres)
    half_h, half_v = math.atan(W / 2 / F), math.atan(H / 2 / F)
    ch, sh, cv, sv = math.cos(half_h), math.sin(half_h), math.cos(half_v), math.sin(half_v)
    for index, (fwd, left, up) in enumerate(pc.tolist()):
        if fwd * fwd + left * left + up * up < (INSIDE_INVISIBLE * radius) ** 2:
            continue
        if fwd <= radius + NEAR_CLEARANCE:
            # Wholly behind the camera or outside one of the frustum's side planes?
            outside = (
                fwd < -radius
                or left * ch - fwd * sh > radius
                or -left * ch - fwd * sh > radius
                or up * cv - fwd * sv > radius
                or -up * cv - fwd * sv > radius
            )
            if not outside:
                near.append(index)
            continue
        lo_l, hi_l = _tan_range(fwd, left, radius)
        lo_u, hi_u = _tan_range(fwd, up, radius)
        # Pixel-index coordinates as in detection.project_spheres (PIXEL_OFFSET included).
        u0, u1 = W / 2 - F * hi_l + detection.PIXEL_OFFSET[0], W / 2 - F * lo_l + detection.PIXEL_OFFSET[0]
        v0, v1 = H / 2 - F * hi_u + detection.PIXEL_OFFSET[1], H / 2 - F * lo_u + detection.PIXEL_OFFSET[1]
        x0, x1 = max(0, math.floor(u0) - margin), min(W, math.ceil(u1) + 1 + margin)
        y0, y1 = max(0, math.floor(v0) - margin), min(H, math.ceil(v1) + 1 + margin)
        if x0 < x1 and y0 < y1:
            rects.append((index, Rect(x0, y0, x1, y1)))
            lo_l, hi_l = _tan_range(fwd, left, INRADIUS_SHARE * radius)
            lo_u, hi_u = _tan_range(fwd, up, INRADIUS_SHARE * radius)
            u0, u1 = W / 2 - F * hi_l + detection.PIXEL_OFFSET[0], W / 2 - F * lo_l + detection.PIXEL_OFFSET[0]
            v0, v1 = H / 2 - F * hi_u + detection.PIXEL_OFFSET[1], H / 2 - F * lo_u + detection.PIXEL_OFFSET[1]
            if min(u0, v0) < -CUT_BEYOND or u1 > W - 1 + CUT_BEYOND or v1 > H - 1 + CUT_BEYOND:
                cut.append(index)
    return Split(rects, near, cut)


def merge_rects(rects: Sequence[Rect], slack: int = MERGE_SLACK) -> list[Rect]:
    """Disjoint, non-adjacent windows covering `rects`: touching ones are always merged into
    their bounding rectangle, others when that costs at most `slack` [px²] of extra area."""
    out = list(rects)
    merged = True
    while merged:
        merged = False
        for i in range(len(out)):
            for j in range(i + 1, len(out)):
                a, b = out[i], out[j]
                both = a.union(b)
                if a.touches(b) or both.area <= a.area + b.area + slack:
                    out[i] = both
                    del out[j]
                    merged = True
                    break
            if merged:
                break
    return sorted(out, key=lambda r: (r.y0, r.x0))


@dataclass(frozen=True)
class Window:
    """A rectangle to render and the spheres (indices into the caller's centres) whose image
    lies in it: no other sphere has a pixel there, so only these need drawing."""

    rect: Rect
    items: tuple[int, ...]


def plan(camera: tuple[float, float, float, float], centres: npt.NDArray[np.float64], radius: float) -> list[Window] | None:
    """The windows to render for spheres at `centres`: [] when none can be in view, None when
    the full frame is needed (a sphere at the camera, or windows covering most of the image)."""
    return _plan(split_rects(camera, centres, radius))


def _plan(split: Split) -> list[Window] | None:
    if split.near:
        return None
    indexed = split.rects
    rects = merge_rects([rect for _, rect in indexed])
    if sum(r.area for r in rects) > FULL_FRAME_SHARE * W * H:
        return None
    # Touching rectangles were merged, so each sphere's lies in exactly one window.
    return [Window(w, tuple(i for i, r in indexed if r.touches(w))) for w in rects]


def plan_without(split: Split, skip: set[int]) -> list[Window]:
    """Windows for the spheres of `split` with a rectangle, except those in `skip`."""
    indexed = [(i, r) for i, r in split.rects if i not in skip]
    rects = merge_rects([rect for _, rect in indexed])
    return [Window(w, tuple(i for i, r in indexed if r.touches(w))) for w in rects]


def plan_windows(camera: tuple[float, float, float, float], centres: npt.NDArray[np.float64], radius: float) -> list[Rect] | None:
    """`plan`'s rectangles."""
    windows = plan(camera, centres, radius)
    return None if windows is None else [w.rect for w in windows]


def item_coloured(rgb: Image) -> npt.NDArray[np.bool_]:
    """Pixels any of the detector's colour masks lets through."""
    hsv: Image = np.asarray(cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV), dtype=np.uint8)
    mask = np.zeros(rgb.shape[:2], dtype=bool)
    for colour in (Colour.RED, Colour.GREEN, Colour.BLUE):
        mask |= detection.colour_mask(hsv, colour) > 0
    return mask


def edge_clear(masks: Sequence[detection.Mask], rect: Rect) -> bool:
    """No pixel of the window's colour `masks` on its outermost rows and columns, except those
    on the image border (where `detect_items` drops a touching blob either way)."""
    union = masks[0]
    for mask in masks[1:]:
        union = np.asarray(cv2.bitwise_or(union, mask), dtype=np.uint8)
    sides = ((rect.y0 > 0, np.s_[0]), (rect.y1 < H, np.s_[-1]), (rect.x0 > 0, np.s_[:, 0]), (rect.x1 < W, np.s_[:, -1]))
    return not any(union[edge].any() for inside, edge in sides if inside)


@dataclass
class RenderStats:
    """What the windowed camera did, for benchmarks: frames by outcome, render calls and pixels,
    and the calling thread's CPU time by phase [s]."""

    skipped: int = 0  # no item in view: nothing rendered
    windowed: int = 0
    full: int = 0  # planned full frames (an item at the camera, windows covering most of it)
    fallback: int = 0  # a window edge cut an item-coloured blob: the full frame was rendered
    around: int = 0  # windowed around items at the camera or cut by the border (blobs dropped anyway)
    windows: int = 0
    calls: int = 0  # renderer calls, windows and full frames
    pixels: int = 0
    filled: int = 0  # pixels surely showing an unhidden item, filled with its colour instead
    seconds: float = 0.0  # CPU time of the calling thread, rendering and detecting [s]
    # CPU time by phase, only when `timed` (reading the thread's clock costs about 20 us here):
    timed: bool = False
    sync: float = 0.0  # [s] item positions and the render scene brought up to date
    planning: float = 0.0  # [s] projecting the spheres, planning windows
    rendering: float = 0.0  # [s] renderer calls
    pasting: float = 0.0  # [s] windows into the detector's input
    detecting: float = 0.0  # [s] colour masks, edge checks, contours

    def clock(self) -> float:
        """The calling thread's CPU time [s] when timing phases, else 0."""
        return time.thread_time() if self.timed else 0.0

    @property
    def frames(self) -> int:
        return self.skipped + self.windowed + self.full + self.fallback + self.around

    @property
    def pixel_share(self) -> float:
        """Pixels rendered over those full frames would have taken."""
        return self.pixels / (self.frames * FULL.area) if self.frames else 0.0


# (rect, the spheres to draw: indices into the centres, None for all) -> the rect's RGB pixels
Renderer = Callable[[Rect, Sequence[int] | None], Image]


@dataclass(frozen=True)
class SceneHints:
    """What the scene tells `render_frame` so it can render less for the same detections.

    `skippable(split)` names those of the spheres near the camera plane (`Split.near`) and of
    the cut ones (`Split.cut`) whose drawn image is certainly one convex region reaching
    beyond the image border and hidden by nothing: then every blob holding one of their pixels
    touches the border. `render(rect, items, skipped)` draws a rectangle with spheres `items`
    and `skipped` and says which of its pixels show a skipped sphere. `unhidden(i, split)`:
    nothing can hide a part of sphere i; `colour(i)`: its RGB, which passes its colour's thresholds."""

    skippable: Callable[[Split], set[int]]
    render: Callable[[Rect, Sequence[int], Sequence[int]], tuple[Image, npt.NDArray[np.bool_]]]
    unhidden: Callable[[int, Split], bool]
    colour: Callable[[int], tuple[int, int, int]]


def inner_rect(camera: tuple[float, float, float, float], centre: npt.NDArray[np.float64], radius: float) -> Rect | None:
    """Pixels surely showing the drawn sphere at `centre` (world [m]) where nothing hides it: a
    rectangle inside the image of the ball its polyhedron holds (INRADIUS_SHARE * `radius`),
    less INNER_MARGIN px on each side; None when smaller than MIN_FILL. That image is the image
    of a cone, a convex region, so a rectangle whose corners lie in it does too."""
    fwd, left, up = (float(v) for v in detection.to_camera(camera, centre[None, :])[0])
    dist, ball = math.sqrt(fwd * fwd + left * left + up * up), INRADIUS_SHARE * radius
    if fwd <= ball + NEAR_CLEARANCE:
        return None
    cos_cone = math.sqrt(dist * dist - ball * ball) / dist
    uc, vc = W / 2 - F * left / fwd, H / 2 - F * up / fwd

    def in_cone(u: float, v: float) -> bool:
        a, b = W / 2 - u, H / 2 - v  # the pixel's ray is (F, a, b) in (forward, left, up)
        return (F * fwd + a * left + b * up) >= cos_cone * dist * math.sqrt(F * F + a * a + b * b)

    half = 0.7 * F * ball / math.sqrt(dist * dist - ball * ball)
    for _ in range(10):
        if all(in_cone(uc + su * half, vc + sv * half) for su in (-1, 1) for sv in (-1, 1)):
            break
        half *= 0.85
    else:
        return None
    ox, oy = detection.PIXEL_OFFSET
    x0, x1 = max(1, math.ceil(uc - half + ox) + INNER_MARGIN), min(W - 1, math.floor(uc + half + ox) - INNER_MARGIN + 1)
    y0, y1 = max(1, math.ceil(vc - half + oy) + INNER_MARGIN), min(H - 1, math.floor(vc + half + oy) - INNER_MARGIN + 1)
    if x1 <= x0 or y1 <= y0 or (x1 - x0) * (y1 - y0) < MIN_FILL:
        return None
    return Rect(x0, y0, x1, y1)


def _fill(
    camera: tuple[float, float, float, float],
    centres: npt.NDArray[np.float64],
    radius: float,
    window: Window,
    *,
    hints: SceneHints | None,
    split: Split,
) -> tuple[Rect, tuple[int, int, int]] | None:
    """The inner rectangle of the window's biggest unhidden sphere, worth not rendering, and
    that sphere's colour; None if there is none."""
    if hints is None:
        return None
    best: tuple[int, Rect] | None = None
    rects = dict(split.rects)
    for i in window.items:
        if rects[i].area < MIN_FILL:
            continue  # the inner rectangle lies in the sphere's own
        q = inner_rect(camera, centres[i], radius)
        if q is not None and (best is None or q.area > best[1].area):
            best = (i, q)
    if best is None or not hints.unhidden(best[0], split):
        return None
    w, q = window.rect, best[1]
    q = Rect(max(q.x0, w.x0 + 1), max(q.y0, w.y0 + 1), min(q.x1, w.x1 - 1), min(q.y1, w.y1 - 1))
    if q.x1 <= q.x0 or q.y1 <= q.y0 or q.area < MIN_FILL:
        return None
    return q, hints.colour(best[0])


def _assemble(
    rect: Rect,
    fill: tuple[Rect, tuple[int, int, int]] | None,
    part: Callable[[Rect], tuple[Image, npt.NDArray[np.bool_] | None]],
    stats: RenderStats,
) -> tuple[Image, npt.NDArray[np.bool_] | None]:
    """The pixels of `rect` (and which are marked) from `part`, rendered around `fill`'s inner
    rectangle (as up to four bands) and filled there with its colour when given."""
    if fill is None:
        stats.calls += 1
        stats.pixels += rect.area
        return part(rect)
    q, colour = fill
    bands = [
        Rect(rect.x0, rect.y0, rect.x1, q.y0),
        Rect(rect.x0, q.y1, rect.x1, rect.y1),
        Rect(rect.x0, q.y0, q.x0, q.y1),
        Rect(q.x1, q.y0, rect.x1, q.y1),
    ]
    pixels = np.empty((rect.height, rect.width, 3), dtype=np.uint8)
    marked: npt.NDArray[np.bool_] | None = None
    for band in bands:
        if band.area == 0:
            continue
        got, mark = part(band)
        rows, cols = slice(band.y0 - rect.y0, band.y1 - rect.y0), slice(band.x0 - rect.x0, band.x1 - rect.x0)
        pixels[rows, cols] = got
        if mark is not None:
            if marked is None:
                marked = np.zeros((rect.height, rect.width), dtype=bool)
            marked[rows, cols] = mark
        stats.calls += 1
        stats.pixels += band.area
    pixels[q.y0 - rect.y0 : q.y1 - rect.y0, q.x0 - rect.x0 : q.x1 - rect.x0] = colour
    stats.filled += q.area
    return pixels, marked


def drop_touching(mask: detection.Mask, marked: npt.NDArray[np.bool_]) -> detection.Mask:
    """`mask` without its 8-connected blobs (findContours' connectivity) holding a `marked` pixel."""
    hit = marked & (mask > 0)
    if not hit.any():
        return mask
    _, labels = cv2.connectedComponents(mask, connectivity=8)
    out = mask.copy()
    out[np.isin(labels, np.unique(labels[hit]))] = 0
    return out


@dataclass(frozen=True)
class Frame:
    """One rendered camera frame: `windows` (rect, RGB pixels, colour masks) on floor grey, or
    the `full` image where windows did not serve."""

    windows: tuple[tuple[Rect, Image, tuple[detection.Mask, ...]], ...] = ()
    full: Image | None = None

    def image(self) -> Image:
        if self.full is not None:
            return self.full
        canvas = np.full((H, W, 3), CANVAS_GREY, dtype=np.uint8)
        for rect, window, _ in self.windows:
            canvas[rect.y0 : rect.y1, rect.x0 : rect.x1] = window
        return canvas

    def detections(self, stats: RenderStats | None = None) -> list[detection.Detection]:
        """`detect_items(self.image())`: for windows, their masks pasted into the bounding
        rectangle of all of them (grey is in no mask) and traced there."""
        stats = stats if stats is not None else RenderStats()
        if self.full is not None:
            start = stats.clock()
            found = detection.detect_items(self.full)
            stats.detecting += stats.clock() - start
            return found
        if not self.windows:
            return []
        start = stats.clock()
        box = self.windows[0][0]
        for rect, _, _ in self.windows[1:]:
            box = box.union(rect)
        masks = [np.zeros((box.height, box.width), dtype=np.uint8) for _ in detection.COLOURS]
        for rect, _, window_masks in self.windows:
            for mask, part in zip(masks, window_masks, strict=True):
                mask[rect.y0 - box.y0 : rect.y1 - box.y0, rect.x0 - box.x0 : rect.x1 - box.x0] = part
        pasted = stats.clock()
        found = detection.detect_in_masks(masks, (box.x0, box.y0))
        stats.pasting += pasted - start
        stats.detecting += stats.clock() - pasted
        return found


def _render_around(
    camera: tuple[float, float, float, float],
    centres: npt.NDArray[np.float64],
    radius: float,
    *,
    planned: tuple[list[Window], list[int]],
    split: Split,
    how: SceneHints,
    stats: RenderStats,
) -> Frame | None:
    """The windows of a frame but for the skipped spheres `planned[1]`, each drawn with those
    too, and without the blobs holding their pixels (those touch the image border:
    `how.skippable`); None when a window's edge check fails."""
    windows, near = planned
    done: list[tuple[Rect, Image, tuple[detection.Mask, ...]]] = []
    for window in windows:
        fill = _fill(camera, centres, radius, window, hints=how, split=split)
        start = stats.clock()
        items = window.items

        def part(rect: Rect, items: tuple[int, ...] = items) -> tuple[Image, npt.NDArray[np.bool_] | None]:
            return how.render(rect, items, near)

        pixels, marked = _assemble(window.rect, fill, part, stats)
        assert marked is not None
        checked = stats.clock()
        masks = tuple(drop_touching(m, marked) for m in detection.colour_masks(pixels))
        clear = edge_clear(masks, window.rect)
        stats.rendering += checked - start
        stats.detecting += stats.clock() - checked
        stats.windows += 1
        if not clear:
            stats.fallback += 1
            return None
        done.append((window.rect, pixels, masks))
    stats.around += 1
    return Frame(tuple(done))


def render_frame(
    camera: tuple[float, float, float, float],
    centres: npt.NDArray[np.float64],
    radius: float,
    render: Renderer,
    stats: RenderStats | None = None,
    *,
    near: SceneHints | None = None,
) -> Frame | None:
    """What `detect_items` needs for spheres at `centres` (`radius` [m]): None when no sphere can
    be in view (the detector would find nothing), else the windows around them, each drawn with
    its own spheres only, or the full frame with all of them where windows do not pay or a
    window's edge check failed. With `near`, the spheres `near.skippable` names are not
    rendered but where they overlap the others' windows (at the camera plane, or cut by the
    image border); the masks then leave out the blobs touching them, so `Frame.image` is not
    what the detector saw). With `near` too, the inside of a big sphere nothing can hide is
    filled with its colour, not rendered (`inner_rect`)."""
    stats = stats if stats is not None else RenderStats()
    start = stats.clock()
    split = split_rects(camera, centres, radius)
    windows = _plan(split)
    around: tuple[list[Window], list[int]] | None = None
    if near is not None and windows != []:
        skip = near.skippable(split) if split.near or split.cut else set()
        if skip and set(split.near) <= skip:
            around = plan_without(split, skip), sorted(skip)
    stats.planning += stats.clock() - start
    fell_back = False
    if around is not None and near is not None:
        frame = _render_around(camera, centres, radius, planned=around, split=split, how=near, stats=stats)
        if frame is not None:
            return frame
        fell_back = True  # a window edge cut a blob: the full frame
    elif windows is not None and not windows:
        stats.skipped += 1
        return None
    if windows is not None:
        done: list[tuple[Rect, Image, tuple[detection.Mask, ...]]] = []
        for n, window in enumerate(windows):
            fill = _fill(camera, centres, radius, window, hints=near, split=split)
            start = stats.clock()
            items = window.items

            def part(rect: Rect, items: tuple[int, ...] = items) -> tuple[Image, npt.NDArray[np.bool_] | None]:
                return render(rect, items), None

            pixels, _ = _assemble(window.rect, fill, part, stats)
            checked = stats.clock()
            masks = detection.colour_masks(pixels)
            clear = edge_clear(masks, window.rect)
            stats.rendering += checked - start
            stats.detecting += stats.clock() - checked
            if not clear:
                stats.windows += n + 1
                stats.fallback += 1
                break
            done.append((window.rect, pixels, masks))
        else:
            stats.windows += len(windows)
            stats.windowed += 1
            return Frame(tuple(done))
    elif not fell_back:
        stats.full += 1
    start = stats.clock()
    full = render(FULL, None)
    stats.rendering += stats.clock() - start
    stats.calls += 1
    stats.pixels += FULL.area
    return Frame(full=full)


def windowed_image(
    camera: tuple[float, float, float, float],
    centres: npt.NDArray[np.float64],
    radius: float,
    render: Renderer,
    stats: RenderStats | None = None,
) -> Image | None:
    """`render_frame`'s image: None when no sphere can be in view, else a W x H canvas holding
    the windows on floor grey, or the full frame."""
    frame = render_frame(camera, centres, radius, render, stats)
    return None if frame is None else frame.image()


def windowed_detections(
    camera: tuple[float, float, float, float],
    centres: npt.NDArray[np.float64],
    radius: float,
    render: Renderer,
    stats: RenderStats | None = None,
    *,
    near: SceneHints | None = None,
) -> list[detection.Detection]:
    """`detect_items` on the full frame, from the windows' colour masks alone."""
    frame = render_frame(camera, centres, radius, render, stats, near=near)
    return [] if frame is None else frame.detections(stats)
