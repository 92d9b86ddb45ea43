"""Tests of the item log CSV: format, append on restart, torn-line recovery, and the process."""

from __future__ import annotations

import asyncio
import csv
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT, stop_group, wait_matching

from bus_schema import keys
from bus_schema.bus import Bus
from bus_schema.messages import ItemLog
from services.logger.csvlog import DUPLICATE, HEADER, CsvLog, LogFormatError
from services.logger.screen import Verdict, screen, totals


def item_log(stamp: float, red: int = 0, green: int = 0, blue: int = 0) -> ItemLog:
    return ItemLog(
        stamp=stamp, red_count=red, green_count=green, blue_count=blue, total_count=red + green + blue,
        red_value=5 * red, green_value=10 * green, blue_value=15 * blue, total_value=5 * red + 10 * green + 15 * blue,
    )  # fmt: skip


def rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


class TestCsvLog:
    def test_header_and_rows(self, tmp_path: Path) -> None:
        """A new file gets the exact header and one numbered row per message."""
        path = tmp_path / "log.csv"
        with CsvLog(path) as log:
            log.append(item_log(1.5, red=1))
            log.append(item_log(3.25, red=1, blue=1))
        lines = path.read_text().splitlines()
        assert lines[0] == (
            "counter,red_count,green_count,blue_count,total_count,red_value,green_value,blue_value,total_value,sim_time"
        )
        assert lines[1:] == ["1,1,0,0,1,5,0,0,5,1.500", "2,1,0,1,2,5,0,15,20,3.250"]

    def test_rows_are_on_disk_before_close(self, tmp_path: Path) -> None:
        """Each row is flushed as it is written."""
        path = tmp_path / "log.csv"
        log = CsvLog(path).open()
        log.append(item_log(1.0, green=1))
        assert rows(path)[-1]["total_value"] == "10"
        log.close()

    def test_restart_appends(self, tmp_path: Path) -> None:
        """A restarted logger keeps the header once and continues the counter."""
        path = tmp_path / "log.csv"
        with CsvLog(path) as log:
            log.append(item_log(1.0, red=1))
            log.append(item_log(2.0, red=2))
        with CsvLog(path) as log:
            assert log.counter == 2
            log.append(item_log(3.0, red=3))
        text = path.read_text()
        assert text.count(HEADER) == 1
        assert [r["counter"] for r in rows(path)] == ["1", "2", "3"]

    def test_torn_line_is_set_aside(self, tmp_path: Path) -> None:
        """A torn last line is moved to log.csv.torn and the counter continues from the last whole row."""
        path = tmp_path / "log.csv"
        path.write_text(HEADER + "\n1,1,0,0,1,5,0,0,5,1.000\n2,1,0,1,2,5,0")
        with CsvLog(path) as log:
            assert log.torn == "2,1,0,1,2,5,0"
            log.append(item_log(4.0, red=1, blue=1))
        assert [r["counter"] for r in rows(path)] == ["1", "2"]
        assert all(None not in r.values() and len(r) == 10 for r in rows(path))
        assert rows(path)[-1]["total_value"] == "20"
        assert (tmp_path / "log.csv.torn").read_text() == "2,1,0,1,2,5,0\n"

    def test_torn_header_is_rewritten_once(self, tmp_path: Path) -> None:
        """A crash inside the header leaves a file that gets one whole header."""
        path = tmp_path / "log.csv"
        path.write_text("counter,red_co")
        with CsvLog(path) as log:
            log.append(item_log(1.0, red=1))
        assert path.read_text().splitlines() == [HEADER, "1,1,0,0,1,5,0,0,5,1.000"]

    def test_foreign_file_is_refused(self, tmp_path: Path) -> None:
        """A file that is not an item log is not appended to."""
        path = tmp_path / "log.csv"
        path.write_text("a,b,c\n1,2,3\n")
        with pytest.raises(LogFormatError):
            CsvLog(path).open()
        assert path.read_text() == "a,b,c\n1,2,3\n"

    def test_totals_that_go_down_are_refused(self, tmp_path: Path) -> None:
        """A message whose totals are below the last row's is refused, naming the column."""
        with CsvLog(tmp_path / "log.csv") as log:
            log.append(item_log(1.0, red=2, blue=1))
            assert log.skip_reason(item_log(1.1, red=1, blue=1)) == (
                "totals go down from the row at sim 1.000 s (red_count 1 < 2, total_count 2 < 3, red_value 5 < 10, "
                "total_value 20 < 25)"
            )
            assert log.skip_reason(item_log(1.1, red=2, blue=2)) is None

    def test_a_repeat_of_the_last_row_is_a_duplicate(self, tmp_path: Path) -> None:
        """The same stamp and totals as the last row again (the simulator's final publication) is no new row."""
        with CsvLog(tmp_path / "log.csv") as log:
            log.append(item_log(300.0, red=2))
            assert log.skip_reason(item_log(300.0, red=2)) == DUPLICATE
            assert log.skip_reason(item_log(300.0, red=3)) is None  # a changed state at that stamp is kept
            assert log.skip_reason(item_log(300.1, red=2)) is None


LAST = (1.0, totals(item_log(1.0, red=1)))


class TestScreen:
    def test_a_repeat_of_the_last_totals_one_tick_later_is_written(self) -> None:
        """The common row (nothing changed since the last tick) needs no confirmation."""
        assert screen(item_log(1.1, red=1), LAST, []) == (Verdict.WRITE, "")

    def test_the_first_row_of_a_file_is_written(self) -> None:
        """With no row to compare with, a message is written."""
        assert screen(item_log(0.0), None, []) == (Verdict.WRITE, "")

    def test_a_change_waits_for_a_later_message_that_keeps_it(self) -> None:
        """New totals wait until a message within one tick repeats or raises them."""
        change = item_log(1.1, red=2)
        assert screen(change, LAST, [])[0] is Verdict.WAIT
        assert screen(change, LAST, [(item_log(1.2, red=2), False)])[0] is Verdict.WRITE
        assert screen(change, LAST, [(item_log(1.2, red=2, blue=1), False)])[0] is Verdict.WRITE

    def test_a_change_no_later_message_keeps_is_refused(self) -> None:
        """Totals above every later message are refused once later messages have settled."""
        forged = item_log(1.1, red=1000)
        later = [(item_log(1.2, red=1), True), (item_log(1.3, red=1), True)]
        assert screen(forged, LAST, later[:1])[0] is Verdict.WAIT  # the next tick may yet confirm it
        verdict, why = screen(forged, LAST, later)
        assert verdict is Verdict.REFUSE and "repeats its totals" in why
        assert screen(forged, LAST, [(m, False) for m, _ in later])[0] is Verdict.WAIT

    def test_a_far_future_stamp_is_refused_when_the_logger_stops(self) -> None:
        """Nothing follows a forged far-future message: it waits, and is refused at the end."""
        forged = item_log(3000.0, red=1)
        assert screen(forged, LAST, [])[0] is Verdict.WAIT
        verdict, why = screen(forged, LAST, [], final=True)
        assert verdict is Verdict.REFUSE and "after the last row" in why

    def test_the_last_change_of_a_mission_is_written_at_the_end(self) -> None:
        """A change one tick after the last row, with nothing after it, is written when the logger stops."""
        assert screen(item_log(1.1, red=2), LAST, [], final=True) == (Verdict.WRITE, "")


def rows_if_any(path: Path) -> list[dict[str, str]]:
    return rows(path) if path.exists() else []


def start_logger(out: Path, env: dict[str, str]) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "services.logger", "--out", str(out)],
        cwd=ROOT, env=env, start_new_session=True, stderr=subprocess.PIPE,
    )  # fmt: skip


async def wait_rows(path: Path, count: int, timeout: float = 15.0) -> list[dict[str, str]]:
    """Poll the file (a file has no event to wait on) until it holds `count` rows."""
    deadline = asyncio.get_running_loop().time() + timeout
    while asyncio.get_running_loop().time() < deadline:
        found = rows_if_any(path)
        if len(found) >= count:
            return found
        await asyncio.sleep(0.05)
    raise TimeoutError(f"{path} did not reach {count} rows")


class TestLoggerProcess:
    async def test_logs_and_appends_across_restarts(self, bus: Bus, proc_env: dict[str, str], tmp_path: Path) -> None:
        """The logger process writes one row per item_log message and a restarted one appends."""
        alive = bus.alive(keys.alive("logger"))
        for round_ in range(2):
            proc = start_logger(tmp_path, proc_env)
            try:
                await alive.wait_for(lambda t: keys.alive("logger") in t, timeout=15)
                await wait_matching(bus, keys.ITEM_LOG)
                base = 1.0 + 0.3 * round_  # one item-log tick (0.1 s) after the last round's last row
                bus.publish(keys.ITEM_LOG, item_log(round(base, 1), red=round_ + 1, green=round_))
                bus.put_raw(keys.ITEM_LOG, b'{"stamp": "garbage"}')
                bus.publish(keys.ITEM_LOG, item_log(round(base + 0.1, 1), red=round_ + 1, green=round_ + 1))
                bus.publish(keys.ITEM_LOG, item_log(round(base + 0.2, 1), red=round_ + 1, green=round_ + 1))
                found = await wait_rows(tmp_path / "log.csv", 3 * (round_ + 1))
            finally:
                code = stop_group(proc)
                await alive.wait_for(lambda t: keys.alive("logger") not in t, timeout=15)
            assert code == 0, proc.stderr.read().decode() if proc.stderr else ""
        assert [r["counter"] for r in found] == ["1", "2", "3", "4", "5", "6"]
        assert [r["total_value"] for r in found] == ["5", "15", "15", "20", "30", "30"]
        assert (tmp_path / "log.csv").read_text().count("counter,") == 1

    async def test_forged_item_logs_cost_no_real_row(self, bus: Bus, proc_env: dict[str, str], tmp_path: Path) -> None:
        """Forged item logs (stamped far ahead, totals far above the real ones, totals going down)
        are refused with a logged reason, and every real row after them is still written."""
        real = [item_log(round(t * 0.1, 1), red=t // 10) for t in range(30)]  # a red delivery every 1 s
        forged = [
            item_log(3000.0),  # far ahead: every later real row would be older than it
            item_log(1.45, red=1000),  # totals no later real row reaches
            item_log(1.0e9, red=7, blue=2),
        ]
        proc = start_logger(tmp_path, proc_env)
        try:
            alive = bus.alive(keys.alive("logger"))
            await alive.wait_for(lambda t: keys.alive("logger") in t, timeout=15)
            await wait_matching(bus, keys.ITEM_LOG)
            for msg in real[:12] + forged:
                bus.publish(keys.ITEM_LOG, msg)
            await wait_rows(tmp_path / "log.csv", 11)
            bus.publish(keys.ITEM_LOG, item_log(1.15))  # totals below the last row's
            for msg in real[12:]:
                bus.publish(keys.ITEM_LOG, msg)
            await wait_rows(tmp_path / "log.csv", len(real))
        finally:
            code = stop_group(proc)
        err = proc.stderr.read().decode() if proc.stderr else ""
        assert code == 0, err
        found = rows(tmp_path / "log.csv")
        assert [(float(r["sim_time"]), int(r["red_count"])) for r in found] == [(m.stamp, m.red_count) for m in real]
        assert "dropped item log" in err

    async def test_the_final_repeat_of_a_mission_is_one_row(self, bus: Bus, proc_env: dict[str, str], tmp_path: Path) -> None:
        """A mission's end publishes the last item log once more at the same stamp: the file ends with
        that state once, not twice (counters 3001 and 3002 both at 300.000 before)."""
        proc = start_logger(tmp_path, proc_env)
        try:
            alive = bus.alive(keys.alive("logger"))
            await alive.wait_for(lambda t: keys.alive("logger") in t, timeout=15)
            await wait_matching(bus, keys.ITEM_LOG)
            for msg in (item_log(299.8), item_log(299.9, blue=1), item_log(300.0, blue=1), item_log(300.0, blue=1)):
                bus.publish(keys.ITEM_LOG, msg)
            await wait_rows(tmp_path / "log.csv", 3)
        finally:
            code = stop_group(proc)
        assert code == 0, proc.stderr.read().decode() if proc.stderr else ""
        found = rows(tmp_path / "log.csv")
        assert [(r["counter"], r["total_value"], r["sim_time"]) for r in found] == [
            ("1", "0", "299.800"), ("2", "15", "299.900"), ("3", "15", "300.000"),
        ]  # fmt: skip

    def test_refuses_a_file_as_out(self, tmp_path: Path) -> None:
        """--out naming a regular file is refused with a message."""
        target = tmp_path / "file"
        target.write_text("x")
        command = [sys.executable, "-m", "services.logger", "--out", str(target)]
        result = subprocess.run(command, cwd=ROOT, capture_output=True, timeout=30, check=False)
        assert result.returncode == 2
        assert b"not a directory" in result.stderr
