"""The query round-trip probe of `auro bench profile`: its statistics, and real round trips to a
real item assessment process on the test router."""

from __future__ import annotations

import asyncio
import subprocess
import sys
from collections.abc import Iterator

import pytest
import zenoh
from conftest import ROOT, stop_group

from bus_schema import keys
from bus_schema.bus import Bus
from bus_schema.zconfig import ZenohSettings, build_config
from deploy.bench.latency import QueryProbe, percentiles


def test_percentiles_are_nearest_rank() -> None:
    samples = [0.001 * k for k in range(1, 101)]  # 1 .. 100 ms
    stats = percentiles(samples)
    assert stats == {"n": 100, "p50": samples[49], "p90": samples[89], "p99": samples[98], "max": samples[99]}
    assert percentiles([0.004]) == {"n": 1, "p50": 0.004, "p90": 0.004, "p99": 0.004, "max": 0.004}
    assert percentiles([]) == {"n": 0, "p50": None, "p90": None, "p99": None, "max": None}


@pytest.fixture
def item_assessment(proc_env: dict[str, str]) -> Iterator[subprocess.Popen[bytes]]:
    proc = subprocess.Popen([sys.executable, "-m", "services.item_assessment"], cwd=ROOT, env=proc_env, start_new_session=True)
    yield proc
    stop_group(proc)


async def test_round_trips_to_a_live_item_assessment(
    bus: Bus, zsettings: ZenohSettings, namespace: str, item_assessment: subprocess.Popen[bytes]
) -> None:
    """Every query gets its reply (none lost) and each round trip is timed; nothing is timed
    while the probe is not active."""
    session = await asyncio.to_thread(zenoh.open, build_config(zsettings))
    probe = QueryProbe(session, namespace, period=0.02)
    try:
        watch = bus.alive(keys.ALL_ALIVE)
        await watch.wait_for(lambda tokens: keys.alive("item_assessment") in tokens, timeout=30)
        probe.start()
        await asyncio.sleep(0.3)
        assert probe.rtts == [] and probe.lost_sent == []  # inactive: no query sent
        probe.active.set()
        for _ in range(200):
            if len(probe.rtts) >= 20:
                break
            await asyncio.sleep(0.05)
        probe.active.clear()
    finally:
        await asyncio.to_thread(probe.stop)
        await asyncio.to_thread(session.close)
    assert len(probe.rtts) >= 20 and probe.lost_sent == []
    assert all(0.0 < rtt < 2.0 for rtt in probe.rtts)
