"""Windowed camera rendering: render only the parts of the camera image where items can be.

The render-mode detector finds items by colour, and nothing in the arena but the items passes
its colour thresholds (floor, obstacles and sky are grey or white, zero saturation; walls,
home patch and robots are yellow, cyan and magenta, OpenCV hues 30, 90 and 150, outside the
red 0-10/170-180, green 45-85 and blue 110-130 bands, at every shade). So a frame with no item
in view is not rendered at all; otherwise only rectangles around the items' exact image
bounding boxes (plus a margin) are, each through an off-centre projection matrix that puts
the full frame's pixels of that rectangle into the window, and pasted onto a floor-grey canvas
for the unchanged `detection.detect_items`. `windowed_image` checks that no item-coloured
pixel lies on a window edge inside the image (a blob cut by a window edge could pass for a
whole one); if one does, it renders the full frame. Pure numpy and OpenCV; the caller supplies
the renderer (`Arena.render_items`).
"""

from __future__ import annotations

import math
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
    """Window per sphere (world centres N x 3, common radius [m]) that holds its image plus
    `margin` [px], clipped to the image; spheres out of view or around the camera (see
    INSIDE_INVISIBLE) get none. None when a sphere near the camera plane could be in view: only
    the full frame bounds it then.

    The bounds are exact, not a projected disc's: image u depends only on left/forward, so its
    extremes over the sphere are those over its footprint disc in the horizontal plane (the
    tangent bearings from the camera); likewise v with up/forward."""
    if len(centres) == 0:
        return []
    pc = detection.to_camera(camera, centres)
    half_h, half_v = math.atan(W / 2 / F), math.atan(H / 2 / F)
    ch, sh, cv, sv = math.cos(half_h), math.sin(half_h), math.cos(half_v), math.sin(half_v)
    rects: list[Rect] = []
    for fwd, left, up in pc.tolist():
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
            if outside:
                continue
            return None  # at the camera and maybe in view: no finite window bounds it
        lo_l, hi_l = _tan_range(fwd, left, radius)
        lo_u, hi_u = _tan_range(fwd, up, radius)
        # Pixel-index coordinates as in detection.project_spheres (PIXEL_OFFSET included).
        u0, u1 = W / 2 - F * hi_l + detection.PIXEL_OFFSET[0], W / 2 - F * lo_l + detection.PIXEL_OFFSET[0]
        v0, v1 = H / 2 - F * hi_u + detection.PIXEL_OFFSET[1], H / 2 - F * lo_u + detection.PIXEL_OFFSET[1]
        x0, x1 = max(0, math.floor(u0) - margin), min(W, math.ceil(u1) + 1 + margin)
        y0, y1 = max(0, math.floor(v0) - margin), min(H, math.ceil(v1) + 1 + margin)
        if x0 < x1 and y0 < y1:
            rects.append(Rect(x0, y0, x1, y1))
    return rects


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


def plan_windows(camera: tuple[float, float, float, float], centres: npt.NDArray[np.float64], radius: float) -> list[Rect] | None:
    """The windows to render for items at `centres`: [] when none can be in view, None when the
    full frame is needed (a sphere at the camera, or windows covering most of the image)."""
    rects = sphere_rects(camera, centres, radius)
    if rects is None:
        return None
    windows = merge_rects(rects)
    if sum(r.area for r in windows) > FULL_FRAME_SHARE * W * H:
        return None
    return windows


def item_coloured(rgb: Image) -> npt.NDArray[np.bool_]:
    """Pixels any of the detector's colour masks lets through."""
    hsv: Image = np.asarray(cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV), dtype=np.uint8)
    mask = np.zeros(rgb.shape[:2], dtype=bool)
    for colour in (Colour.RED, Colour.GREEN, Colour.BLUE):
        mask |= detection.colour_mask(hsv, colour) > 0
    return mask


def edge_clear(window: Image, rect: Rect) -> bool:
    """No item-coloured pixel on the window's outermost rows and columns, except those on the
    image border (where `detect_items` drops a touching blob either way)."""
    edges = [
        line
        for inside, line in (
            (rect.y0 > 0, window[0]),
            (rect.y1 < H, window[-1]),
            (rect.x0 > 0, window[:, 0]),
            (rect.x1 < W, window[:, -1]),
        )
        if inside
    ]
    return not edges or not item_coloured(np.concatenate(edges)[None, :, :]).any()


@dataclass
class RenderStats:
    """What the windowed camera did, for benchmarks: frames by outcome, pixels rendered."""

    skipped: int = 0  # no item in view: nothing rendered
    windowed: int = 0
    full: int = 0  # planned full frames (an item at the camera, windows covering most of it)
    fallback: int = 0  # a window edge cut an item-coloured blob: the full frame was rendered
    windows: int = 0
    pixels: int = 0
    seconds: float = 0.0  # CPU time of the calling thread, rendering and detecting [s]

    @property
    def frames(self) -> int:
        return self.skipped + self.windowed + self.full + self.fallback

    @property
    def pixel_share(self) -> float:
        """Pixels rendered over those full frames would have taken."""
        return self.pixels / (self.frames * FULL.area) if self.frames else 0.0


def windowed_image(
    camera: tuple[float, float, float, float],
    centres: npt.NDArray[np.float64],
    radius: float,
    render: Callable[[Rect], Image],
    stats: RenderStats | None = None,
) -> Image | None:
    """The image `detect_items` needs for items at `centres` (sphere `radius` [m]): None when no
    item can be in view (the detector would find nothing), else a W x H canvas holding the
    rendered windows on floor grey, or the full frame `render(FULL)` where windows do not pay
    or a window's edge check failed."""
    stats = stats if stats is not None else RenderStats()
    windows = plan_windows(camera, centres, radius)
    if windows is not None and not windows:
        stats.skipped += 1
        return None
    if windows is not None:
        canvas = np.full((H, W, 3), CANVAS_GREY, dtype=np.uint8)
        for n, rect in enumerate(windows):
            window = render(rect)
            stats.pixels += rect.area
            if not edge_clear(window, rect):
                stats.windows += n + 1
                stats.fallback += 1
                break
            canvas[rect.y0 : rect.y1, rect.x0 : rect.x1] = window
        else:
            stats.windows += len(windows)
            stats.windowed += 1
            return canvas
    else:
        stats.full += 1
    stats.pixels += FULL.area
    return render(FULL)
