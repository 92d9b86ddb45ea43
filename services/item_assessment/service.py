"""The Item Assessment queryable: `svc/item_assessment` answers each request with `assess.assess`."""

from __future__ import annotations

import asyncio
import logging

from bus_schema import keys
from bus_schema.bus import Bus
from bus_schema.messages import ItemAssessmentReply, ItemAssessmentRequest
from services.item_assessment.assess import Camera, assess

PROCESS = "item_assessment"
log = logging.getLogger("auro.item_assessment")


async def run(bus: Bus, camera: Camera, stop: asyncio.Event) -> None:
    """Answer ItemAssessmentRequest queries with `camera`'s geometry until `stop` is set."""

    def handle(request: ItemAssessmentRequest) -> ItemAssessmentReply:
        return assess(request, camera)

    bus.serve(keys.SVC_ITEM_ASSESSMENT, ItemAssessmentRequest, handle)
    log.info("serving %s (f=%.1f px, item diameter %.3f m)", keys.SVC_ITEM_ASSESSMENT, camera.focal_length, camera.item_diameter)
    await stop.wait()
