"""Item assessment as a pure function: distance by similar triangles, nearest qualifying item.

The report's Item Assessment node: distance = f * actual_diameter / image_diameter (pinhole
camera, Szeliski ch. 2), bearing = atan2(x, f) from the image column offset. Among the items worth
more than `value_threshold` (and, after a failed retrieval, worth more than `previous_value`) the
nearest wins. Items with a zero or negative pixel diameter cannot be ranged and are skipped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from bus_schema import world
from bus_schema.messages import Item, ItemAssessmentReply, ItemAssessmentRequest


@dataclass(frozen=True)
class Camera:
    """focal_length: pinhole focal length [px]; item_diameter: true item diameter [m]."""

    focal_length: float = world.FOCAL_LENGTH
    item_diameter: float = world.ITEM_DIAMETER

    def __post_init__(self) -> None:
        if not (math.isfinite(self.focal_length) and self.focal_length > 0):
            raise ValueError(f"focal length must be a positive number of pixels, got {self.focal_length}")
        if not (math.isfinite(self.item_diameter) and self.item_diameter > 0):
            raise ValueError(f"item diameter must be a positive length in metres, got {self.item_diameter}")


def item_distance(item: Item, camera: Camera) -> float | None:
    """Distance [m] from the camera to the item, or None when its pixel diameter is not positive."""
    if item.diameter <= 0:
        return None
    return camera.focal_length * camera.item_diameter / item.diameter


def item_bearing(item: Item, camera: Camera) -> float:
    """Angle [rad] of the item off the optical axis, left positive (item.x > 0 is left)."""
    return math.atan2(item.x, camera.focal_length)


def assess(request: ItemAssessmentRequest, camera: Camera | None = None) -> ItemAssessmentReply:
    """The nearest item worth more than the threshold (and than previous_value when set)."""
    camera = camera or Camera()
    best: tuple[float, Item] | None = None
    for item in request.items:
        if item.value <= request.value_threshold:
            continue
        if request.previous_value > 0 and item.value <= request.previous_value:
            continue
        distance = item_distance(item, camera)
        if distance is None or not math.isfinite(distance):
            continue
        if best is None or distance < best[0]:
            best = (distance, item)
    if best is None:
        return ItemAssessmentReply(found=False)
    distance, item = best
    return ItemAssessmentReply(
        found=True, item=item, distance=distance, bearing=item_bearing(item, camera), value=item.value
    )
