"""A logger SIGKILLed mid-stream loses no row: the restarted process replays the publisher's
cached item logs, skips those already in log.csv and writes the rest in sim-time order."""

from __future__ import annotations

import asyncio
import csv
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT, stop_group, wait_matching

from bus_schema import keys
from bus_schema.bus import Bus
from bus_schema.messages import ItemLog, ItemLogHistory, ItemLogHistoryRequest

pytestmark = [pytest.mark.faults, pytest.mark.timeout(300)]


def item_log(tick: int) -> ItemLog:
    n = tick // 20  # one red delivery every 2 s of sim time
    return ItemLog(stamp=round(tick * 0.1, 1), red_count=n, green_count=0, blue_count=0, total_count=n,
                   red_value=5 * n, green_value=0, blue_value=0, total_value=5 * n)  # fmt: skip


def start_logger(out: Path, env: dict[str, str]) -> subprocess.Popen[bytes]:
    with (out / "logger.err").open("ab") as err:  # both runs' logs, for a failing assertion
        return subprocess.Popen(
            [sys.executable, "-m", "services.logger", "--out", str(out)],
            cwd=ROOT, env=env, start_new_session=True, stdout=subprocess.DEVNULL, stderr=err,
        )  # fmt: skip


def rows_in(path: Path) -> int:
    """Data rows in a log.csv so far (0 before it exists)."""
    if not path.exists():
        return 0
    return max(0, len(path.read_text(encoding="utf-8").splitlines()) - 1)


class TestLoggerKilled:
    async def test_restarted_logger_writes_every_row_in_order(self, bus: Bus, proc_env: dict[str, str], tmp_path: Path) -> None:
        """Kill -9 the logger halfway; after its restart log.csv holds every tick once, in order.

        The test bus plays the simulator: a kept publisher for the item log and the
        `sim/item_log_history` queryable. Without the queryable, the cache's replay alone lost
        the ticks published while no logger ran in about 1 run in 4 to 10 (its history can lose
        the race with live samples); the logger now asks the simulator while the gap stays."""
        published: list[ItemLog] = []

        def history(request: ItemLogHistoryRequest) -> ItemLogHistory:
            later = [m for m in published if m.stamp > request.after]
            return ItemLogHistory(items=later[: request.limit], more=len(later) > request.limit)

        bus.serve(keys.SIM_ITEM_LOG_HISTORY, ItemLogHistoryRequest, history)

        def put(tick: int) -> None:
            published.append(item_log(tick))
            bus.publish_kept(keys.ITEM_LOG, published[-1], history=1000)

        alive = bus.alive(keys.alive("logger"))
        logger = start_logger(tmp_path, proc_env)
        tick = 0
        try:
            await alive.wait_for(lambda t: keys.alive("logger") in t, 60)
            await wait_matching(bus, keys.ITEM_LOG)
            for tick in range(60):  # like the simulator: every 0.1 s of sim time
                put(tick)
                await asyncio.sleep(0.01)
            await asyncio.sleep(1.0)  # the logger's reorder window lets these rows land
            os.killpg(logger.pid, signal.SIGKILL)
            logger.wait(10)
            await alive.wait_for(lambda t: keys.alive("logger") not in t, 30)
            for tick in range(60, 120):  # while no logger runs
                put(tick)
                await asyncio.sleep(0.01)
            logger = start_logger(tmp_path, proc_env)
            await alive.wait_for(lambda t: keys.alive("logger") in t, 60)
            for tick in range(120, 180):
                put(tick)
                await asyncio.sleep(0.02)
            # The replay of ticks 60-119 may come after the live ones (the logger holds those):
            # wait for the file to be complete, within a bound.
            deadline = asyncio.get_running_loop().time() + 30.0
            while rows_in(tmp_path / "log.csv") < 180 and asyncio.get_running_loop().time() < deadline:  # noqa: ASYNC110
                await asyncio.sleep(0.2)
        finally:
            code = stop_group(logger)
        assert code == 0
        with (tmp_path / "log.csv").open(newline="") as f:
            rows = list(csv.DictReader(f))
        assert [int(r["counter"]) for r in rows] == list(range(1, len(rows) + 1))
        logs = (tmp_path / "logger.err").read_text(encoding="utf-8", errors="replace")
        assert [float(r["sim_time"]) for r in rows] == [round(t * 0.1, 1) for t in range(180)], logs[-3000:]
        assert rows[-1]["total_value"] == str(item_log(179).total_value)
