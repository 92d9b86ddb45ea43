"""What `auro up` watches on the bus (sim clock, item log, e-stop) and how it shows it.

`MissionMonitor` subscribes to `clock`, `item_log` and `sim/estop` (the e-stop state the simulator
applied) on the runner's bus; a `Display` renders its state: a rich progress bar on a terminal,
one plain line every few seconds otherwise, and at once when the score or the e-stop changes.
"""

from __future__ import annotations

import asyncio
import time
from typing import IO, Protocol

from rich.console import Console
from rich.progress import BarColumn, Progress, TaskID, TextColumn, TimeElapsedColumn

from bus_schema import keys
from bus_schema.bus import Bus, Envelope, Latest
from bus_schema.messages import Clock, EStopState, ItemLog

COLOURS = ("RED", "GREEN", "BLUE")


class MissionMonitor:
    """The latest sim time and item log, with the wall time of the first clock tick."""

    def __init__(self, duration: float) -> None:
        self.duration = duration  # [sim s]
        self._clock: Latest[Clock] | None = None
        self._log: Latest[ItemLog] | None = None
        self._estop: Latest[EStopState] | None = None
        self.first_tick_wall: float | None = None  # time.monotonic() [s]
        self.last_tick_wall: float | None = None

    def attach(self, bus: Bus) -> None:
        self._clock = bus.latest(keys.CLOCK, Clock)
        self._clock.on_update.append(self._on_clock)
        self._log = bus.latest(keys.ITEM_LOG, ItemLog)
        self._estop = bus.latest(keys.SIM_ESTOP, EStopState)

    def _on_clock(self, env: Envelope[Clock]) -> None:
        if self.first_tick_wall is None:
            self.first_tick_wall = env.received
        self.last_tick_wall = env.received

    @property
    def sim_time(self) -> float:
        """The newest sim time seen [s]; 0 before the first tick."""
        return self._clock.value.stamp if self._clock is not None and self._clock.value is not None else 0.0

    @property
    def item_log(self) -> ItemLog | None:
        return self._log.value if self._log is not None else None

    @property
    def estop(self) -> EStopState | None:
        """The e-stop state the simulator last applied (None before it said)."""
        return self._estop.value if self._estop is not None else None

    @property
    def estop_engaged(self) -> bool:
        return self.estop is not None and self.estop.engaged

    def estop_text(self) -> str:
        """`E-STOP (by SOURCE since sim T s)` while the stop holds, else empty."""
        state = self.estop
        if state is None or not state.engaged:
            return ""
        return f"E-STOP (by {state.source or '?'} since sim {state.since:.1f} s)"

    @property
    def score(self) -> int:
        return self.item_log.total_value if self.item_log is not None else 0

    def real_time_factor(self) -> float:
        """Sim seconds per wall second since the first tick (0 before two ticks)."""
        if self.first_tick_wall is None or self.last_tick_wall is None:
            return 0.0
        wall = self.last_tick_wall - self.first_tick_wall
        return self.sim_time / wall if wall > 0 else 0.0

    def items(self) -> dict[str, dict[str, int]]:
        """Delivered count and value per colour, from the last item log."""
        last = self.item_log
        if last is None:
            return {c: {"count": 0, "value": 0} for c in COLOURS}
        return {
            "RED": {"count": last.red_count, "value": last.red_value},
            "GREEN": {"count": last.green_count, "value": last.green_value},
            "BLUE": {"count": last.blue_count, "value": last.blue_value},
        }

    def line(self) -> str:
        line = f"sim {self.sim_time:7.1f} / {self.duration:g} s  score {self.score:4d}  rtf {self.real_time_factor():5.2f}x"
        stop = self.estop_text()
        return f"{line}  {stop}" if stop else line


def watch_commands(port: int, namespace: str, out: str) -> list[str]:
    """Ready-to-paste commands for the mission on 127.0.0.1:`port`, printed by `auro up` at start:
    the zenoh CLI's client config is fixed to 7447, so `--connect` names the real port."""
    zenoh = f".venv/bin/zenoh --config deploy/zenoh/client.json5 --connect tcp/127.0.0.1:{port}"
    flags = "" if port == 7447 else f" --port {port}"
    env = "" if namespace == "auro" else f"AURO_NAMESPACE={namespace} "
    return [
        f"watch:  {zenoh} subscribe -k '{namespace}/**' --decoder text --line '{{key}}: {{value}}' "
        f"| grep -v '^{namespace}/pace/'",
        f"nodes:  {env}.venv/bin/auro nodes --out {out}",
        f"e-stop: {env}.venv/bin/auro estop on{flags}   (release: {env}.venv/bin/auro estop off{flags})",
        f"view:   .venv/bin/rerun {out}/recording.rrd   (after the end; --web-viewer FILE serves it to a browser)",
    ]


class Display(Protocol):
    def start(self) -> None: ...
    def refresh(self, monitor: MissionMonitor) -> None: ...
    def stop(self) -> None: ...


class RichDisplay:
    """A live progress bar: sim time over duration, score, real-time factor."""

    period = 0.25  # [s] wall between refreshes

    def __init__(self, console: Console, duration: float) -> None:
        self._progress = Progress(
            TextColumn("[bold]mission"),
            BarColumn(),
            TextColumn("sim {task.completed:7.1f} / {task.total:g} s"),
            TextColumn("score [bold green]{task.fields[score]}"),
            TextColumn("rtf {task.fields[rtf]:.2f}x"),
            TimeElapsedColumn(),
            TextColumn("[bold red]{task.fields[estop]}"),
            console=console,
            transient=False,
        )
        self._task: TaskID = self._progress.add_task("mission", total=duration, score=0, rtf=0.0, estop="")

    def start(self) -> None:
        self._progress.start()

    def refresh(self, monitor: MissionMonitor) -> None:
        self._progress.update(
            self._task, completed=min(monitor.sim_time, monitor.duration), score=monitor.score,
            rtf=monitor.real_time_factor(), estop=monitor.estop_text(),
        )  # fmt: skip

    def stop(self) -> None:
        self._progress.stop()


class PlainDisplay:
    """One line every `period` seconds of wall time, and whenever the score or the e-stop changes."""

    period = 5.0

    def __init__(self, stream: IO[str]) -> None:
        self._stream = stream
        self._last_line = 0.0
        self._last_score = 0
        self._last_estop = False

    def start(self) -> None:
        pass

    def refresh(self, monitor: MissionMonitor) -> None:
        now = time.monotonic()
        if monitor.first_tick_wall is None:
            return
        changed = monitor.score != self._last_score or monitor.estop_engaged != self._last_estop
        if now - self._last_line >= self.period or changed:
            self._last_line, self._last_score, self._last_estop = now, monitor.score, monitor.estop_engaged
            self._stream.write(monitor.line() + "\n")
            self._stream.flush()

    def stop(self) -> None:
        pass


async def show(display: Display, monitor: MissionMonitor, period: float) -> None:
    """Refresh `display` until cancelled."""
    display.start()
    try:
        while True:
            display.refresh(monitor)
            await asyncio.sleep(period)
    finally:
        display.refresh(monitor)
        display.stop()
