"""An append-only CSV of the item log that survives restarts and crashes.

The columns are the original assessment's data logger's plus `sim_time`. A logger that starts on
an existing file appends: it keeps the header and every complete row and continues the counter
after the last row. A crash can leave a torn last line (no newline); that fragment is not a row,
so it is moved to `<name>.torn` (kept for inspection, never silently lost) and cut from the CSV
before appending, which keeps every line of the CSV a whole row. Rows are flushed one by one;
fsync runs at most every `fsync_period` seconds of wall time (durability against power loss is
a wall-clock matter, unlike everything that happens in the mission) and on close.

A restarted logger also receives the simulator's cached item logs again (zenoh-ext history, so
the rows it missed while down are written): `skip_reason` tells those already in the file (older
than the last row, or equal to the trailing rows) and implausible messages (totals that are not
the sum of their colours, or that go down) from new ones.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path
from typing import IO

from bus_schema.messages import ItemLog

COLUMNS = (
    "counter", "red_count", "green_count", "blue_count", "total_count",
    "red_value", "green_value", "blue_value", "total_value", "sim_time",
)  # fmt: skip
HEADER = ",".join(COLUMNS)

log = logging.getLogger("auro.logger")


class LogFormatError(RuntimeError):
    """The existing file is not an item log this logger may append to."""


def format_row(counter: int, msg: ItemLog) -> str:
    return (
        f"{counter},{msg.red_count},{msg.green_count},{msg.blue_count},{msg.total_count},"
        f"{msg.red_value},{msg.green_value},{msg.blue_value},{msg.total_value},{msg.stamp:.3f}"
    )


_STAMP_EPS = 5e-4  # [s] rows keep the stamp to 1 ms
DUPLICATE = "duplicate"  # skip_reason: the same stamp and totals as the last row


def _row_key(msg: ItemLog) -> tuple[int, ...]:
    return (msg.red_count, msg.green_count, msg.blue_count, msg.total_count,
            msg.red_value, msg.green_value, msg.blue_value, msg.total_value)  # fmt: skip


def _tail(lines: list[str]) -> tuple[float | None, tuple[int, ...] | None, int]:
    """Stamp and values of the last complete row, and how many trailing rows repeat them."""
    stamp: float | None = None
    values: tuple[int, ...] | None = None
    repeats = 0
    for line in reversed(lines):
        fields = line.strip().split(",")
        try:
            row_values, row_stamp = tuple(int(v) for v in fields[1:9]), float(fields[9])
        except (ValueError, IndexError):
            continue
        if stamp is None:
            stamp, values = row_stamp, row_values
        elif abs(row_stamp - stamp) > _STAMP_EPS or row_values != values:
            break
        repeats += 1
    return stamp, values, repeats


def _last_counter(lines: list[str]) -> int:
    """The counter of the last complete row (0 when there is none)."""
    for line in reversed(lines):
        first = line.split(",", 1)[0].strip()
        if first.isdigit():
            return int(first)
    return 0


class CsvLog:
    """The item log file at `path`; `open()` recovers an existing file, `append()` writes a row."""

    def __init__(self, path: Path, fsync_period: float = 1.0) -> None:
        self.path = path
        self.fsync_period = fsync_period  # wall [s]
        self.counter = 0  # counter of the last row written
        self.torn: str | None = None  # fragment recovered on open, if any
        self.last_stamp: float | None = None  # sim time of the last row [s]
        self._last_values: tuple[int, ...] | None = None
        self._replayed = 0  # trailing rows of a recovered file that a history replay repeats
        self._file: IO[str] | None = None
        self._last_fsync = 0.0
        self._dirty = False

    def open(self) -> CsvLog:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        needs_header = True
        if self.path.exists() and self.path.stat().st_size > 0:
            needs_header = self._recover()
        self._file = self.path.open("a", encoding="utf-8", newline="")
        if needs_header:
            self._file.write(HEADER + "\n")
            self._file.flush()
            self._dirty = True
        return self

    def _recover(self) -> bool:
        """Prepare an existing file for appending; returns True when it still needs the header."""
        data = self.path.read_bytes()
        end = data.rfind(b"\n") + 1
        if end < len(data):
            fragment = data[end:]
            self.torn = fragment.decode("utf-8", "replace")
            with self.path.with_name(self.path.name + ".torn").open("ab") as keep:
                keep.write(fragment + b"\n")
            with self.path.open("r+b") as f:
                f.truncate(end)
                f.flush()
                os.fsync(f.fileno())
            log.warning("%s ended in a torn line %r; moved it to %s.torn", self.path, self.torn[:80], self.path.name)
        lines = data[:end].decode("utf-8", "replace").splitlines()
        if not lines:
            return True
        if lines[0].strip() != HEADER:
            raise LogFormatError(f"{self.path} does not start with the item log header {HEADER!r}")
        self.counter = _last_counter(lines[1:])
        self.last_stamp, self._last_values, self._replayed = _tail(lines[1:])
        log.info("appending to %s after row %d", self.path, self.counter)
        return False

    def skip_reason(self, msg: ItemLog) -> str | None:
        """Why `msg` must not become a row (None: append it). "logged" means the file already
        holds it (a history replay after a restart), DUPLICATE that it repeats the last row (stamp and
        totals); anything else is an implausible message."""
        if msg.total_count != msg.red_count + msg.green_count + msg.blue_count:
            return f"total_count {msg.total_count} is not the sum of the colour counts"
        if msg.total_value != msg.red_value + msg.green_value + msg.blue_value:
            return f"total_value {msg.total_value} is not the sum of the colour values"
        if self.last_stamp is None:
            return None
        if msg.stamp < self.last_stamp - _STAMP_EPS:
            return "logged"
        if abs(msg.stamp - self.last_stamp) <= _STAMP_EPS and _row_key(msg) == self._last_values:
            if self._replayed:
                self._replayed -= 1
                return "logged"
            # The simulator publishes its final state once more when the mission ends, at the
            # stamp of its last tick: the same row again, which the file already holds.
            return DUPLICATE
        if self._last_values is not None:
            down = [f"{c} {a} < {b}" for c, a, b in zip(COLUMNS[1:9], _row_key(msg), self._last_values, strict=True) if a < b]
            if down:
                return f"totals go down from the row at sim {self.last_stamp:.3f} s ({', '.join(down)})"
        return None

    @property
    def last_values(self) -> tuple[int, ...] | None:
        """The totals of the last row (counts, then values), None before the first."""
        return self._last_values

    def append(self, msg: ItemLog) -> str:
        """Write one row for `msg` and flush it; returns the row."""
        if self._file is None:
            raise RuntimeError("CsvLog.append before open")
        self.counter += 1
        row = format_row(self.counter, msg)
        self.last_stamp, self._last_values, self._replayed = round(msg.stamp, 3), _row_key(msg), 0
        self._file.write(row + "\n")
        self._file.flush()
        self._dirty = True
        now = time.monotonic()
        if now - self._last_fsync >= self.fsync_period:
            self.sync()
        return row

    def sync(self) -> None:
        if self._file is not None and self._dirty:
            os.fsync(self._file.fileno())
            self._dirty = False
            self._last_fsync = time.monotonic()

    def close(self) -> None:
        if self._file is not None:
            self._file.flush()
            self.sync()
            self._file.close()
            self._file = None

    def __enter__(self) -> CsvLog:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()
