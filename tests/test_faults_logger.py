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
from conftest import ROOT, stop_group

from bus_schema import keys
from bus_schema.bus import Bus
from bus_schema.messages import ItemLog

pytestmark = [pytest.mark.faults, pytest.mark.timeout(300)]


def item_log(tick: int) -> ItemLog:
    n = tick // 20  # one red delivery every 2 s of sim time
    return ItemLog(stamp=round(tick * 0.1, 1), red_count=n, green_count=0, blue_count=0, total_count=n,
                   red_value=5 * n, green_value=0, blue_value=0, total_value=5 * n)  # fmt: skip


def start_logger(out: Path, env: dict[str, str]) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "services.logger", "--out", str(out)],
        cwd=ROOT, env=env, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip


def rows_in(path: Path) -> int:
    """Data rows in a log.csv so far (0 before it exists)."""
    if not path.exists():
        return 0
    return max(0, len(path.read_text(encoding="utf-8").splitlines()) - 1)


class TestLoggerKilled:
    # Known defect, open: in about 1 run in 4 to 10 on this machine the rows published while no
    # logger ran (ticks 60-119) never reach the restarted logger, not even after 30 s. Likely
    # cause (not confirmed): zenoh-ext's AdvancedSubscriber delivers the first live sample before
    # the publisher cache's history reply and then drops the older replayed samples; subscribing
    # 1 s after the session opens did not help (1 failure in 10). Rows already written are never
    # lost, and every run that gets the replay writes it in order. A non-strict xfail, reported
    # in the README's Reliability section, until the logger has a replay that cannot race.
    @pytest.mark.xfail(reason="zenoh-ext history replay can lose the race with live samples", strict=False)
    async def test_restarted_logger_writes_every_row_in_order(self, bus: Bus, proc_env: dict[str, str], tmp_path: Path) -> None:
        """Kill -9 the logger halfway; after its restart log.csv holds every tick once, in order."""
        alive = bus.alive(keys.alive("logger"))
        logger = start_logger(tmp_path, proc_env)
        tick = 0
        try:
            await alive.wait_for(lambda t: keys.alive("logger") in t, 60)
            await asyncio.sleep(0.5)
            for tick in range(60):  # like the simulator: every 0.1 s of sim time
                bus.publish_kept(keys.ITEM_LOG, item_log(tick), history=1000)
                await asyncio.sleep(0.01)
            await asyncio.sleep(1.0)  # the logger's reorder window lets these rows land
            os.killpg(logger.pid, signal.SIGKILL)
            logger.wait(10)
            await alive.wait_for(lambda t: keys.alive("logger") not in t, 30)
            for tick in range(60, 120):  # while no logger runs
                bus.publish_kept(keys.ITEM_LOG, item_log(tick), history=1000)
                await asyncio.sleep(0.01)
            logger = start_logger(tmp_path, proc_env)
            await alive.wait_for(lambda t: keys.alive("logger") in t, 60)
            for tick in range(120, 180):
                bus.publish_kept(keys.ITEM_LOG, item_log(tick), history=1000)
                await asyncio.sleep(0.02)
            # The replay of ticks 60-119 may come after the live ones (the logger holds those up
            # to its REPLAY_WAIT of 15 s): wait for the file to be complete, within a bound.
            deadline = asyncio.get_running_loop().time() + 30.0
            while rows_in(tmp_path / "log.csv") < 180 and asyncio.get_running_loop().time() < deadline:  # noqa: ASYNC110
                await asyncio.sleep(0.2)
        finally:
            code = stop_group(logger)
        assert code == 0
        with (tmp_path / "log.csv").open(newline="") as f:
            rows = list(csv.DictReader(f))
        assert [int(r["counter"]) for r in rows] == list(range(1, len(rows) + 1))
        assert [float(r["sim_time"]) for r in rows] == [round(t * 0.1, 1) for t in range(180)]
        assert rows[-1]["total_value"] == str(item_log(179).total_value)
