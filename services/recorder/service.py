"""The recorder service: the rerun recording of a mission (`services.recorder.recorder`), drained
from its inbox until the service stops, then flushed and closed."""

from __future__ import annotations

import asyncio
import contextlib
import logging

from bus_schema.bus import Bus
from services.recorder.recorder import Recorder, RecorderSettings

PROCESS = "recorder"
DRAIN_PERIOD = 0.05  # [wall s] between drains of the recorder's inbox
log = logging.getLogger("auro.recorder")


async def run(bus: Bus, settings: RecorderSettings, stop: asyncio.Event) -> None:
    """Record until `stop` is set (or the runtime cancels us), then flush and close the file."""
    recorder = Recorder(bus, settings)
    try:
        recorder.start()
        log.info("recording to %s", recorder.path)
        while not stop.is_set():
            recorder.inbox.drain()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), DRAIN_PERIOD)
    finally:
        recorder.inbox.drain()
        recorder.close()
        log.info("closed %s (%s)", recorder.path, ", ".join(f"{k}: {v}" for k, v in sorted(recorder.logged.items())))
