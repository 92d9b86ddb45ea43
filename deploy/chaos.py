"""`auro chaos`: a whole mission while processes are killed with SIGKILL at random (seeded) times.

The mission runs exactly as `auro up` runs it (same Procfile, same runner); a chaos task watches
sim time on the runner's bus and, at each planned kill time, SIGKILLs the process group of one
victim (the router or any service; never the simulator, whose exit ends the mission). Each kill
is measured from the runner's own records (`Child.restart_times`): the wall time from the kill
to the new process's start, and until its liveliness token is back on the bus. At the end the
outputs are checked: log.csv monotone (counter contiguous, sim time, counts and values never
decreasing), no item-log tick missing, the last row equal to the last ItemLog and to ground
truth, and `rerun rrd verify` on the recording.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import csv
import json
import logging
import math
import os
import random
import signal
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from bus_schema import keys
from bus_schema.bus import Alive, Bus, Envelope
from bus_schema.messages import SimTruth
from bus_schema.world import ITEM_RULE_PERIOD, MAX_ROBOTS, robot_ids
from bus_schema.zconfig import DEFAULT_PORT
from deploy import procfile
from deploy.progress import MissionMonitor
from deploy.runner import ROUTER, SIMULATOR, Child, Runner, RunnerConfig, RunResult, port_free

log = logging.getLogger("auro.chaos")

RECOVERY_TIMEOUT = 60.0  # [s] wall for a killed process to be back on the bus before moving on
POLL = 0.02  # [s] wall between looks at sim time


@dataclass(frozen=True)
class ChaosOptions:
    """What to run and how to break it. `victims` fixes the order of victims (tests kill each
    kind in turn); otherwise they are drawn at random from the router and every service."""

    out: Path
    duration: float = 60.0  # [sim s]
    kills: int = 3
    robots: int = 1
    seed: int = 0
    port: int = DEFAULT_PORT
    speed: str = "max"
    victims: tuple[str, ...] | None = None
    start_margin: float = 5.0  # no kill before this sim time [s]
    end_margin: float = 12.0  # nor this close to the end [sim s]: the last victim must recover
    procfile: Path = procfile.DEFAULT_PROCFILE
    namespace: str = keys.DEFAULT_NAMESPACE
    verify_recording: bool = True


@dataclass
class Kill:
    process: str
    planned_sim_time: float  # [s]
    sim_time: float = math.nan  # when the SIGKILL was sent [sim s]
    wall: float = math.nan  # time.monotonic() of the SIGKILL [s]
    restart_latency: float | None = None  # [s] wall from the kill to the new process's start
    back_on_bus: float | None = None  # [s] wall from the kill to its liveliness token being back
    pid: int = 0

    @property
    def survived(self) -> bool:
        return self.restart_latency is not None and self.back_on_bus is not None


@dataclass
class LogCheck:
    """What log.csv says about the mission."""

    rows: int = 0
    counter_contiguous: bool = False
    monotone: bool = False
    ticks_expected: int = 0
    rows_lost: int = 0  # item-log ticks (every 0.1 s of sim time) with no row
    duplicate_rows: int = 0  # rows beyond one per tick (the final tick is published twice)
    final: dict[str, int] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)


@dataclass
class ChaosReport:
    kills: list[Kill]
    result: RunResult
    score: int  # the last ItemLog's total value
    truth_score: int | None  # the last SimTruth's score
    sim_seconds: float
    log: LogCheck
    recording_valid: bool | None
    restarts: dict[str, int]
    # [m] per robot in ground truth after the last kill of a robot's process (else the last kill)
    travelled_after_last_kill: dict[str, float] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """Mission complete, every kill survived, log.csv sound and equal to ground truth."""
        return (
            self.result.exit_code == 0
            and all(k.survived for k in self.kills)
            and self.log.counter_contiguous
            and self.log.monotone
            and self.log.rows_lost == 0
            and self.log.final.get("total_value") == self.score == self.truth_score
            and self.recording_valid is not False
        )

    def as_dict(self) -> dict[str, Any]:
        return {
            "ok": self.ok,
            "exit_code": self.result.exit_code,
            "exit_reason": self.result.reason,
            "sim_seconds": round(self.sim_seconds, 3),
            "score": self.score,
            "truth_score": self.truth_score,
            "kills": [asdict(k) | {"survived": k.survived} for k in self.kills],
            "log_csv": asdict(self.log),
            "recording_valid": self.recording_valid,
            "restarts": self.restarts,
            "travelled_after_last_kill": self.travelled_after_last_kill,
        }


# --- analysis of the outputs ----------------------------------------------------------------

_COLUMNS = ("red_count", "green_count", "blue_count", "total_count", "red_value", "green_value", "blue_value", "total_value")


def check_log(path: Path, sim_seconds: float) -> LogCheck:
    """Check log.csv: contiguous counter, monotone, one row per item-log tick up to `sim_seconds`."""
    check = LogCheck()
    if not path.exists():
        check.problems.append(f"{path} does not exist")
        return check
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    check.rows = len(rows)
    if not rows:
        check.problems.append("log.csv has no rows")
        return check
    try:
        counters = [int(r["counter"]) for r in rows]
        stamps = [float(r["sim_time"]) for r in rows]
        values = [[int(r[c]) for c in _COLUMNS] for r in rows]
    except (KeyError, TypeError, ValueError) as exc:
        check.problems.append(f"unreadable row: {exc}")
        return check
    check.counter_contiguous = counters == list(range(1, len(rows) + 1))
    if not check.counter_contiguous:
        check.problems.append("counter is not 1..N")
    regressions = [i for i in range(1, len(rows)) if stamps[i] < stamps[i - 1] or any(
        a < b for a, b in zip(values[i], values[i - 1], strict=True))]  # fmt: skip
    check.monotone = not regressions
    if regressions:
        check.problems.append(f"{len(regressions)} row(s) go backwards, first at counter {counters[regressions[0]]}")
    ticks = round(sim_seconds / ITEM_RULE_PERIOD)
    logged = Counter(round(s / ITEM_RULE_PERIOD) for s in stamps)
    check.ticks_expected = ticks + 1  # 0, 0.1, ..., sim_seconds
    check.rows_lost = sum(1 for k in range(ticks + 1) if logged[k] == 0)
    check.duplicate_rows = sum(n - 1 for n in logged.values() if n > 1)
    if check.rows_lost:
        check.problems.append(f"{check.rows_lost} item-log tick(s) have no row")
    check.final = dict(zip(_COLUMNS, values[-1], strict=True))
    return check


def verify_recording(path: Path) -> bool:
    """`rerun rrd verify` on `path`."""
    if not path.exists():
        return False
    command = [sys.executable, "-m", "rerun", "rrd", "verify", str(path)]
    result = subprocess.run(command, capture_output=True, timeout=120, check=False)
    if result.returncode != 0:
        log.error("rerun rrd verify %s failed: %s", path, result.stderr.decode(errors="replace")[-500:])
    return result.returncode == 0


# --- the chaos task ---------------------------------------------------------------------------


def plan_kills(options: ChaosOptions, candidates: Sequence[str]) -> list[Kill]:
    """Kill times (uniform over the mission's middle, sorted) and victims, from the seed."""
    rng = random.Random(f"chaos-{options.seed}")
    lo = min(options.start_margin, options.duration / 3)
    hi = max(lo, options.duration - options.end_margin)
    times = sorted(rng.uniform(lo, hi) for _ in range(options.kills))
    if options.victims is not None:
        victims = [options.victims[i % len(options.victims)] for i in range(options.kills)]
    else:
        victims = [rng.choice(list(candidates)) for _ in range(options.kills)]
    return [Kill(process=v, planned_sim_time=round(t, 2)) for v, t in zip(victims, times, strict=True)]


class Chaos:
    """Kills the planned victims of a running `Runner` and measures their recovery."""

    def __init__(self, runner: Runner, monitor: MissionMonitor, kills: list[Kill]) -> None:
        self.runner = runner
        self.monitor = monitor
        self.kills = kills
        self.alive: Alive | None = None
        self.truth: SimTruth | None = None
        self.trail: list[tuple[float, dict[str, tuple[float, float]]]] = []  # ground truth, 10 Hz

    def travelled_since(self, stamp: float) -> dict[str, float]:
        """Path length [m] of each robot in ground truth from sim time `stamp` to the end."""
        distance: dict[str, float] = {}
        previous: dict[str, tuple[float, float]] = {}
        for t, robots in self.trail:
            for robot, (x, y) in robots.items():
                if t >= stamp and robot in previous:
                    px, py = previous[robot]
                    distance[robot] = distance.get(robot, 0.0) + math.hypot(x - px, y - py)
                previous[robot] = (x, y)
        return {r: round(d, 3) for r, d in distance.items()}

    def attach(self, bus: Bus) -> None:
        self.monitor.attach(bus)
        self.alive = bus.alive(keys.ALL_ALIVE)

        def on_truth(env: Envelope[SimTruth]) -> None:
            self.truth = env.msg
            self.trail.append((env.msg.stamp, {r.robot_id: (r.x, r.y) for r in env.msg.robots}))

        bus.latest(keys.SIM_TRUTH, SimTruth).on_update.append(on_truth)

    def _child(self, name: str) -> Child:
        for child in self.runner.children:
            if child.name == name:
                return child
        raise KeyError(f"no process {name!r} in this mission")

    def _back(self, name: str) -> bool:
        """Whether `name` is up again on the bus. The router is back once the simulator (never
        killed, so its token only vanishes with the router) is seen through it again."""
        tokens = self.alive.tokens if self.alive is not None else set()
        if name == ROUTER:
            return keys.alive(self.runner.simulator.name) in tokens
        return keys.alive(name) in tokens

    async def run(self) -> None:
        # Polled: sim time, child processes and tokens change on other tasks' schedules, and a
        # 20 ms look costs nothing next to a mission.
        while self.monitor.first_tick_wall is None:  # noqa: ASYNC110
            await asyncio.sleep(POLL)
        watchers: list[asyncio.Task[None]] = []
        try:
            for kill in self.kills:
                while self.monitor.sim_time < kill.planned_sim_time:  # noqa: ASYNC110
                    await asyncio.sleep(POLL)
                watchers.append(await self._inject(kill))
                if kill.process == ROUTER:
                    # Sim time holds while the router is away: the next kills would all land at
                    # once on its return, so let everyone rejoin first.
                    await watchers[-1]
            await asyncio.gather(*watchers)
        finally:
            for task in watchers:
                task.cancel()

    async def _inject(self, kill: Kill) -> asyncio.Task[None]:
        """SIGKILL the victim (once it is up after any earlier kill); returns the task that
        measures its recovery, so that kills of other processes may overlap it."""
        child = self._child(kill.process)
        if child.role == "simulator":
            raise ValueError("the simulator is never killed: its exit ends the mission")
        deadline = time.monotonic() + RECOVERY_TIMEOUT
        while not (child.running and self._back(kill.process)) and time.monotonic() < deadline:  # noqa: ASYNC110
            await asyncio.sleep(POLL)  # still recovering from an earlier kill
        assert child.proc is not None
        restarts_before = len(child.restart_times)
        kill.pid = child.proc.pid
        kill.sim_time = round(self.monitor.sim_time, 3)
        kill.wall = time.monotonic()
        with contextlib.suppress(ProcessLookupError):
            os.killpg(child.proc.pid, signal.SIGKILL)
        log.warning("chaos: SIGKILL %s (pid %d) at sim %.2f s", kill.process, kill.pid, kill.sim_time)
        return asyncio.create_task(self._watch(kill, child, restarts_before))

    async def _watch(self, kill: Kill, child: Child, restarts_before: int) -> None:
        # Wait for the token to vanish first, so that "back" means the new process's token.
        gone_deadline = time.monotonic() + 5.0
        while self._back(kill.process) and time.monotonic() < gone_deadline:  # noqa: ASYNC110
            await asyncio.sleep(POLL)
        deadline = time.monotonic() + RECOVERY_TIMEOUT
        while time.monotonic() < deadline:
            if kill.restart_latency is None and len(child.restart_times) > restarts_before:
                kill.restart_latency = round(child.restart_times[restarts_before][1] - kill.wall, 3)
            if kill.restart_latency is not None and self._back(kill.process):
                kill.back_on_bus = round(time.monotonic() - kill.wall, 3)
                break
            await asyncio.sleep(POLL)
        log.warning(
            "chaos: %s restarted %s s after the kill, back on the bus after %s s",
            kill.process, kill.restart_latency, kill.back_on_bus,
        )  # fmt: skip


async def run_chaos(options: ChaosOptions, extra: Callable[[Bus, Chaos], Awaitable[object]] | None = None) -> ChaosReport:
    """Run one mission with the planned kills; returns what happened. `extra(bus, chaos)`, if
    given, runs alongside on the runner's bus (a fuzzer, a test's probe; `chaos.runner` and
    `chaos.monitor` give the processes and sim time) and is cancelled at the end."""
    out = options.out.expanduser().resolve()
    out.mkdir(parents=True, exist_ok=True)
    from deploy.cli import clean_outputs  # noqa: PLC0415  (deploy.cli imports this module lazily)

    clean_outputs(out)
    params = {
        "robots": str(options.robots), "seed": str(options.seed), "duration": f"{options.duration:g}",
        "speed": options.speed, "camera": "fast", "strategy": "seed", "out": str(out), "obstacles_flag": "",
        "sim_extra": "",
    }  # fmt: skip
    specs = procfile.expand(procfile.load(options.procfile), params, robot_ids(options.robots))
    candidates = [ROUTER, *(s.name for s in specs if s.name != SIMULATOR)]
    for victim in options.victims or ():
        if victim not in candidates:
            raise ValueError(f"cannot kill {victim!r}: choose from {', '.join(candidates)}")
    kills = plan_kills(options, candidates)
    monitor = MissionMonitor(options.duration)
    config = RunnerConfig(port=options.port, out=out, namespace=options.namespace)
    runner: Runner
    chaos: Chaos

    extra_tasks: list[asyncio.Future[object]] = []

    def attach(bus: Bus) -> None:
        chaos.attach(bus)
        if extra is not None:
            extra_tasks.append(asyncio.ensure_future(extra(bus, chaos)))

    runner = Runner(specs, config, on_bus=attach)
    chaos = Chaos(runner, monitor, kills)
    chaos_task = asyncio.create_task(chaos.run())
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, runner.request_stop, "interrupted", f"chaos received {sig.name}")
    try:
        result = await runner.run()
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
        tasks: list[asyncio.Future[Any]] = [chaos_task, *extra_tasks]
        for task in tasks:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
    sim_seconds = monitor.sim_time
    injected = [k for k in kills if not math.isnan(k.wall)]
    report = ChaosReport(
        kills=injected,
        result=result,
        score=monitor.score,
        truth_score=chaos.truth.score if chaos.truth is not None else None,
        sim_seconds=sim_seconds,
        log=check_log(out / "log.csv", sim_seconds),
        recording_valid=await asyncio.to_thread(verify_recording, out / "recording.rrd") if options.verify_recording else None,
        restarts=result.restarts,
        travelled_after_last_kill=chaos.travelled_since(_last_robot_kill(injected)),
    )
    if len(injected) < len(kills):
        log.warning("chaos: only %d of %d kills were injected before the mission ended", len(injected), len(kills))
    (out / "chaos.json").write_text(json.dumps(report.as_dict(), indent=2) + "\n", encoding="utf-8")
    return report


def _last_robot_kill(kills: Sequence[Kill]) -> float:
    robot_kills = [k.sim_time for k in kills if "-robot" in k.process]
    return max(robot_kills or [k.sim_time for k in kills] or [0.0])


def format_report(report: ChaosReport, planned: int) -> str:
    lines = [f"{'process':<22} {'sim s':>7} {'restart s':>10} {'on bus s':>9}"]
    for k in report.kills:
        lines.append(f"{k.process:<22} {k.sim_time:>7.2f} {k.restart_latency!s:>10} {k.back_on_bus!s:>9}")
    lg = report.log
    lines += [
        f"kills: {len(report.kills)} of {planned} injected, {sum(k.survived for k in report.kills)} survived",
        f"mission: {report.result.reason} at sim {report.sim_seconds:g} s; "
        f"score {report.score} (ground truth {report.truth_score})",
        f"log.csv: {lg.rows} rows, counter contiguous {lg.counter_contiguous}, monotone {lg.monotone}, "
        f"rows lost {lg.rows_lost} of {lg.ticks_expected} ticks, final total {lg.final.get('total_value')}",
        f"recording valid: {report.recording_valid}",
        f"restarts: {', '.join(f'{k} {v}' for k, v in report.restarts.items() if v) or 'none'}",
        f"travelled after the last kill [m]: {report.travelled_after_last_kill}",
        "chaos: OK" if report.ok else "chaos: FAILED " + "; ".join(lg.problems),
    ]
    return "\n".join(lines)


# --- the command ------------------------------------------------------------------------------


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from deploy.argtypes import positive_seconds as _positive_seconds  # noqa: PLC0415  (see run_chaos)
    from deploy.cli import _port, _robots  # noqa: PLC0415

    p = sub.add_parser(
        "chaos",
        help="run a mission while killing random processes (never the simulator); report recovery",
        description=__doc__,
    )
    p.add_argument("--duration", type=_positive_seconds, default=60.0, help="mission length [sim s] (default %(default)g)")
    p.add_argument("--kills", type=int, default=3, help="processes to kill (default %(default)s)")
    p.add_argument("--robots", type=_robots, default=1, help=f"fleet size 1..{MAX_ROBOTS} (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="item placement and kill schedule seed (default %(default)s)")
    p.add_argument("--out", type=Path, default=Path("out-chaos"), help="output folder (default %(default)s)")
    p.add_argument("--port", type=_port, default=DEFAULT_PORT, help="router port on 127.0.0.1 (default %(default)s)")
    p.add_argument("--victims", help="comma-separated victims in order (default: random among router and services)")
    p.set_defaults(func=cmd_chaos, subparser=p)


def cmd_chaos(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    if args.kills < 0 or args.kills > 1000:
        parser.error(f"--kills must be 0..1000, got {args.kills}")
    if not port_free(args.port):
        parser.error(f"--port {args.port}: 127.0.0.1:{args.port} is already in use")
    from deploy.cli import writable_dir_problem  # noqa: PLC0415  (see run_chaos)

    problem = writable_dir_problem(args.out)
    if problem:
        parser.error(f"--out: {problem}")
    victims = tuple(v.strip() for v in args.victims.split(",") if v.strip()) if args.victims else None
    if victims is not None and SIMULATOR in victims:
        parser.error("--victims: the simulator is never killed (its exit ends the mission)")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)-7s %(name)s | %(message)s", datefmt="%H:%M:%S")
    options = ChaosOptions(
        out=args.out, duration=args.duration, kills=args.kills, robots=args.robots, seed=args.seed, port=args.port,
        victims=victims, namespace=os.environ.get("AURO_NAMESPACE", keys.DEFAULT_NAMESPACE),
    )  # fmt: skip
    try:
        report = asyncio.run(run_chaos(options))
    except ValueError as exc:
        parser.error(str(exc))
    print(format_report(report, args.kills))  # noqa: T201  (the command's output)
    print(f"report: {args.out / 'chaos.json'}")  # noqa: T201
    return 0 if report.ok else 1
