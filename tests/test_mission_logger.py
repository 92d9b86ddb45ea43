"""Tests of the item log CSV: format, append on restart, torn-line recovery, and the process."""

from __future__ import annotations

import asyncio
import csv
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT, settle, stop_group

from bus_schema import keys
from bus_schema.bus import Bus
from bus_schema.messages import ItemLog
from services.logger.csvlog import HEADER, CsvLog, LogFormatError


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
                await settle()
                bus.publish(keys.ITEM_LOG, item_log(1.0 + round_, red=round_ + 1))
                bus.put_raw(keys.ITEM_LOG, b'{"stamp": "garbage"}')
                bus.publish(keys.ITEM_LOG, item_log(2.0 + round_, red=round_ + 1, green=1))
                found = await wait_rows(tmp_path / "log.csv", 2 * (round_ + 1))
            finally:
                code = stop_group(proc)
                await alive.wait_for(lambda t: keys.alive("logger") not in t, timeout=15)
            assert code == 0, proc.stderr.read().decode() if proc.stderr else ""
        assert [r["counter"] for r in found] == ["1", "2", "3", "4"]
        assert [r["total_value"] for r in found] == ["5", "15", "10", "20"]
        assert (tmp_path / "log.csv").read_text().count("counter,") == 1

    def test_refuses_a_file_as_out(self, tmp_path: Path) -> None:
        """--out naming a regular file is refused with a message."""
        target = tmp_path / "file"
        target.write_text("x")
        command = [sys.executable, "-m", "services.logger", "--out", str(target)]
        result = subprocess.run(command, cwd=ROOT, capture_output=True, timeout=30, check=False)
        assert result.returncode == 2
        assert b"not a directory" in result.stderr
