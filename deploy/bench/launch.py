"""Running many missions: each one is an `auro up` subprocess (the real CLI and runner, so a
benchmark measures exactly what users run) on its own free router port, at most `jobs` at
once, with a progress display read from each run's log.csv as it grows.

`auro up` is started in its own process group and stopped with SIGTERM to that group (it stops
its own children cleanly); a benchmark interrupted by SIGINT/SIGTERM stops every mission it
started before it exits.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import signal
import socket
import sys
import time
from collections.abc import Callable, Coroutine, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from rich.console import Console
from rich.progress import BarColumn, Progress, TaskID, TextColumn, TimeElapsedColumn

from bus_schema.world import DEFAULT_STRATEGY
from deploy.runner import port_free

log = logging.getLogger("auro.bench")

STOP_GRACE = 20.0  # [s] wall for `auro up` to stop its mission after SIGTERM


@dataclass(frozen=True)
class MissionSpec:
    """One `auro up` invocation; `out` is its run folder."""

    name: str
    out: Path
    robots: int
    seed: int
    duration: float  # [sim s]
    strategy: str = DEFAULT_STRATEGY
    speed: str = "max"
    camera: str = "fast"
    extra: tuple[str, ...] = ()

    def argv(self, port: int) -> list[str]:
        return [
            sys.executable, "-m", "deploy.cli", "up",
            "--robots", str(self.robots), "--duration", f"{self.duration:g}", "--seed", str(self.seed),
            "--speed", self.speed, "--camera", self.camera, "--strategy", self.strategy,
            "--out", str(self.out), "--port", str(port), *self.extra,
        ]  # fmt: skip


@dataclass
class Outcome:
    spec: MissionSpec
    returncode: int
    wall: float  # [s] the whole `auro up`, startup included
    port: int
    summary: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.returncode == 0


class PortPool:
    """Free loopback ports, never handing out one already given to a running mission."""

    def __init__(self) -> None:
        self._taken: set[int] = set()

    def take(self) -> int:
        for _ in range(200):
            with socket.socket() as s:
                s.bind(("127.0.0.1", 0))
                port = int(s.getsockname()[1])
            if port not in self._taken and port_free(port):
                self._taken.add(port)
                return port
        raise RuntimeError("no free loopback port found")

    def give_back(self, port: int) -> None:
        self._taken.discard(port)


def last_sim_time(log_csv: Path) -> tuple[float, int]:
    """(sim time [s], score) of the newest complete line of a growing log.csv; (0, 0) if none."""
    try:
        with log_csv.open("rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - 512))
            data = f.read().decode("utf-8", "replace")
    except OSError:
        return 0.0, 0
    lines = data.split("\n")[:-1]  # the text after the last newline may be a partial line
    for line in reversed(lines):
        parts = line.split(",")
        if len(parts) == 10:
            try:
                return float(parts[9]), int(parts[8])
            except ValueError:
                continue
    return 0.0, 0


# --- progress displays --------------------------------------------------------------------------


class BenchDisplay:
    """Rich progress on a terminal: one bar for the whole benchmark, one per running mission."""

    def __init__(self, console: Console, total: int) -> None:
        self._progress = Progress(
            TextColumn("{task.description:<22}"),
            BarColumn(),
            TextColumn("{task.fields[info]}"),
            TimeElapsedColumn(),
            console=console,
        )
        self._overall = self._progress.add_task("benchmark", total=total, info=f"0/{total} runs")
        self._tasks: dict[str, TaskID] = {}
        self._done = 0
        self._total = total

    def start(self) -> None:
        self._progress.start()

    def stop(self) -> None:
        self._progress.stop()

    def started(self, spec: MissionSpec, port: int) -> None:
        self._tasks[spec.name] = self._progress.add_task(spec.name, total=spec.duration, info=f"port {port}")

    def update(self, spec: MissionSpec, sim: float, score: int) -> None:
        task = self._tasks.get(spec.name)
        if task is not None:
            self._progress.update(task, completed=min(sim, spec.duration), info=f"sim {sim:6.1f} s  score {score}")

    def finished(self, outcome: Outcome, note: str) -> None:
        task = self._tasks.pop(outcome.spec.name, None)
        if task is not None:
            self._progress.remove_task(task)
        self._done += 1
        self._progress.update(self._overall, completed=self._done, info=f"{self._done}/{self._total} runs")
        self._progress.console.print(note)


class PlainBenchDisplay:
    """Plain lines when stdout is not a terminal: each start and end, and a status every 30 s."""

    period = 30.0

    def __init__(self, stream: IO[str], total: int) -> None:
        self._stream = stream
        self._total = total
        self._done = 0
        self._running: dict[str, tuple[float, int]] = {}
        self._last = time.monotonic()

    def _write(self, line: str) -> None:
        self._stream.write(f"{time.strftime('%H:%M:%S')} {line}\n")
        self._stream.flush()

    def start(self) -> None:
        pass

    def stop(self) -> None:
        pass

    def started(self, spec: MissionSpec, port: int) -> None:
        self._running[spec.name] = (0.0, 0)
        self._write(f"start {spec.name} (port {port})")

    def update(self, spec: MissionSpec, sim: float, score: int) -> None:
        self._running[spec.name] = (sim, score)
        if time.monotonic() - self._last >= self.period:
            self._last = time.monotonic()
            running = ", ".join(f"{n} sim {s:.0f} s score {v}" for n, (s, v) in self._running.items())
            self._write(f"{self._done}/{self._total} done; running: {running}")

    def finished(self, outcome: Outcome, note: str) -> None:
        self._running.pop(outcome.spec.name, None)
        self._done += 1
        self._write(f"[{self._done}/{self._total}] {note}")


Display = BenchDisplay | PlainBenchDisplay


def make_display(total: int) -> Display:
    if sys.stdout.isatty():
        return BenchDisplay(Console(), total)
    return PlainBenchDisplay(sys.stdout, total)


# --- running ----------------------------------------------------------------------------------------


def _killpg(pid: int, sig: signal.Signals) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pid, sig)


async def _stop(proc: asyncio.subprocess.Process) -> None:
    if proc.returncode is None:
        _killpg(proc.pid, signal.SIGTERM)
        try:
            await asyncio.wait_for(proc.wait(), STOP_GRACE)
        except TimeoutError:
            _killpg(proc.pid, signal.SIGKILL)
            await proc.wait()


OnPort = Callable[[MissionSpec, int], Coroutine[Any, Any, None]]


async def run_mission(
    spec: MissionSpec,
    ports: PortPool,
    display: Display | None = None,
    on_port: OnPort | None = None,
) -> Outcome:
    """Run one `auro up` to its end; its console output goes to OUT/bench.log. `on_port`, when
    given, runs concurrently with the mission once its router port is known (e.g. a watcher or
    a load probe); it is cancelled when the mission ends."""
    spec.out.mkdir(parents=True, exist_ok=True)
    port = ports.take()
    started = time.monotonic()
    helper: asyncio.Task[None] | None = None
    proc: asyncio.subprocess.Process | None = None
    try:
        with (spec.out / "bench.log").open("wb") as console_log:
            proc = await asyncio.create_subprocess_exec(
                *spec.argv(port),
                stdin=asyncio.subprocess.DEVNULL,
                stdout=console_log,
                stderr=asyncio.subprocess.STDOUT,
                start_new_session=True,
            )
        if display is not None:
            display.started(spec, port)
        if on_port is not None:
            helper = asyncio.create_task(on_port(spec, port))
        waiter = asyncio.ensure_future(proc.wait())
        while not waiter.done():
            await asyncio.wait({waiter}, timeout=0.5)
            if display is not None:
                sim, score = last_sim_time(spec.out / "log.csv")
                display.update(spec, sim, score)
        code = waiter.result()
    finally:
        if helper is not None:
            helper.cancel()
            await asyncio.gather(helper, return_exceptions=True)
        if proc is not None:
            await _stop(proc)
        ports.give_back(port)
    outcome = Outcome(spec, code, time.monotonic() - started, port)
    with contextlib.suppress(OSError, json.JSONDecodeError):
        outcome.summary = json.loads((spec.out / "summary.json").read_text(encoding="utf-8"))
    return outcome


def describe(outcome: Outcome) -> str:
    s = outcome.summary
    if not outcome.ok:
        reason = s.get("exit_reason", "no summary") if s else "no summary"
        return f"FAILED {outcome.spec.name}: exit {outcome.returncode} ({reason}); see {outcome.spec.out / 'bench.log'}"
    return (
        f"done {outcome.spec.name}: score {s.get('score')}  sim {s.get('sim_seconds')} s in "
        f"{s.get('wall_seconds')} s (x{s.get('real_time_factor')}), {outcome.wall:.0f} s in all"
    )


async def run_all(
    specs: Sequence[MissionSpec], jobs: int, display: Display | None = None, on_port: OnPort | None = None
) -> list[Outcome]:
    """Run `specs` with at most `jobs` at once; outcomes in the order of `specs`. SIGINT/SIGTERM
    cancel the benchmark, which stops the missions still running."""
    ports = PortPool()
    gate = asyncio.Semaphore(jobs)

    async def one(spec: MissionSpec) -> Outcome:
        async with gate:
            outcome = await run_mission(spec, ports, display, on_port)
        if display is not None:
            display.finished(outcome, describe(outcome))
        else:
            log.info("%s", describe(outcome))
        return outcome

    loop = asyncio.get_running_loop()
    main = asyncio.ensure_future(asyncio.gather(*(one(s) for s in specs)))
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, main.cancel)
    if display is not None:
        display.start()
    try:
        return list(await main)
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
        if display is not None:
            display.stop()
