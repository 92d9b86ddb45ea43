"""`auro chaos`: a whole mission while processes are killed with SIGKILL at random (seeded) times.

The mission runs exactly as `auro up` runs it (same Procfile, same runner, `--strategy fleet` by
default); a chaos task watches sim time on the runner's bus and, at each planned kill time,
SIGKILLs the process group of one victim (the router or any service: world_model, controllers,
nav planners, pose services, logger, recorder, item assessment, random goal; never the
simulator, whose exit ends the mission). Each kill is measured from the runner's own records
(`Child.restart_times`): the wall time from the kill to the new process's start, and until its
liveliness token is back on the bus.

While it runs, every `{robot}/fleet/state`, `world/items` and `sim/truth` goes through a
`ClaimAudit`: a double claim (two robots claiming one track id, or tracks of one true item)
counts against the run unless it falls inside a restart's settle window (from the kill until
`settle` sim seconds after the victim is back on the bus). Every ItemLog the simulator publishes
is recorded too (subscription with history, gaps filled from `sim/item_log_history`), and each
must have its row in log.csv with the same figures. At the end: log.csv monotone (counter
contiguous, sim time, counts and values never decreasing), no item-log tick missing, the last
row equal to the last ItemLog and to ground truth, `summary.json`'s referee block (when the
simulator provides one) without violations, and `rerun rrd verify` on the recording. The score
is set beside a clean run of the same seed (run first, or reused with `--clean DIR`).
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
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from bus_schema import keys
from bus_schema.bus import Alive, Bus, Envelope, QueryError, QueryTimeout, Reliable
from bus_schema.messages import FleetState, ItemLog, ItemLogHistory, ItemLogHistoryRequest, SimTruth, WorldItems
from bus_schema.world import DEFAULT_STRATEGY, ITEM_RULE_PERIOD, MAX_ROBOTS, robot_ids
from bus_schema.zconfig import DEFAULT_PORT
from bus_schema.zconfig import port as _port
from deploy import procfile
from deploy.argtypes import positive_seconds as _positive_seconds
from deploy.argtypes import robots as _robots
from deploy.claim_audit import ClaimAudit, DoubleClaim
from deploy.outputs import build_summary, clean_outputs, writable_dir_problem
from deploy.progress import MissionMonitor
from deploy.runner import ROUTER, SIMULATOR, Child, Runner, RunnerConfig, RunResult, port_free

log = logging.getLogger("auro.chaos")

RECOVERY_TIMEOUT = 60.0  # [s] wall for a killed process to be back on the bus before moving on
POLL = 0.02  # [s] wall between looks at sim time
# [sim s] after a victim is back on the bus, within which a double claim is put down to the
# restart: the controller's map_stale (1.5 s) and claim_timeout (1 s) plus a state period, with
# room for a restarted world model's first grants.
SETTLE = 5.0
ITEM_LOG_HISTORY = 100_000  # item logs the chaos subscription asks the simulator's cache for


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
    strategy: str = DEFAULT_STRATEGY
    settle: float = SETTLE  # [sim s] see SETTLE
    lockstep: bool = False  # the exact lock step (`auro up --lockstep`): a clean run of a seed repeats exactly


@dataclass
class Kill:
    process: str
    planned_sim_time: float  # [s]
    sim_time: float = math.nan  # when the SIGKILL was sent [sim s]
    wall: float = math.nan  # time.monotonic() of the SIGKILL [s]
    restart_latency: float | None = None  # [s] wall from the kill to the new process's start
    back_on_bus: float | None = None  # [s] wall from the kill to its liveliness token being back
    back_sim_time: float | None = None  # [sim s] when its token was back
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
class SimLogCheck:
    """log.csv against the ItemLogs the simulator published (recorded by chaos on its own
    subscription, not the logger's): every one must have its row, with the same figures."""

    sim_item_logs: int = 0  # distinct item-log ticks recorded from the simulator
    ticks_unrecorded: int = 0  # ticks 0..end of which chaos holds no simulator ItemLog (its own gap)
    rows_missing: int = 0  # simulator ItemLogs with no log.csv row at their tick
    rows_differ: int = 0  # rows whose counts or values differ from the simulator's ItemLog
    rows_unexplained: int = 0  # log.csv rows at a tick the simulator never published
    first_problem: str = ""

    @property
    def ok(self) -> bool:
        gaps = self.ticks_unrecorded or self.rows_missing or self.rows_differ or self.rows_unexplained
        return self.sim_item_logs > 0 and not gaps


@dataclass
class ClaimCheck:
    """Double claims over the run: those inside a restart's settle window, and the rest."""

    settle: float  # [sim s]
    checks: int = 0  # world-model stamps evaluated
    claims_seen: int = 0
    settling: list[DoubleClaim] = field(default_factory=list)
    settled: list[DoubleClaim] = field(default_factory=list)  # outside every settle window: a failure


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
    strategy: str = DEFAULT_STRATEGY
    seed: int = 0
    robots: int = 1
    duration: float = 0.0  # [sim s] asked for
    sim_log: SimLogCheck = field(default_factory=SimLogCheck)
    claims: ClaimCheck = field(default_factory=lambda: ClaimCheck(SETTLE))
    referee_present: bool = False  # summary.json has a referee block
    referee_violations: int | None = None  # its violations (None: no block, or unreadable)
    referee_note: str = ""
    clean_score: int | None = None  # a clean run of the same seed, robots, duration and strategy
    clean_source: str = ""

    @property
    def score_ratio(self) -> float | None:
        """Score over the clean run's (None without a clean run or when it scored 0)."""
        if self.clean_score is None or self.clean_score == 0:
            return None
        return round(self.score / self.clean_score, 3)

    @property
    def ok(self) -> bool:
        """Mission complete, every kill survived, log.csv sound and equal to the simulator's item
        logs and ground truth, no double claim once settled, no referee violation."""
        return (
            self.result.exit_code == 0
            and all(k.survived for k in self.kills)
            and self.log.counter_contiguous
            and self.log.monotone
            and self.log.rows_lost == 0
            and self.sim_log.ok
            and self.log.final.get("total_value") == self.score == self.truth_score
            and not self.claims.settled
            and (not self.referee_present or self.referee_violations == 0)
            and self.recording_valid is not False
        )

    def problems(self) -> list[str]:
        out = list(self.log.problems)
        if self.sim_log.first_problem:
            out.append(self.sim_log.first_problem)
        if self.claims.settled:
            first = self.claims.settled[0]
            out.append(f"{len(self.claims.settled)} double claim(s) after settling, first {first}")
        if self.referee_present and self.referee_violations != 0:
            out.append(self.referee_note)
        return out

    def as_dict(self) -> dict[str, Any]:
        return {
            "ok": self.ok,
            "strategy": self.strategy,
            "seed": self.seed,
            "robots": self.robots,
            "duration": self.duration,
            "exit_code": self.result.exit_code,
            "exit_reason": self.result.reason,
            "sim_seconds": round(self.sim_seconds, 3),
            "score": self.score,
            "truth_score": self.truth_score,
            "clean_score": self.clean_score,
            "clean_source": self.clean_source,
            "score_ratio": self.score_ratio,
            "kills": [asdict(k) | {"survived": k.survived} for k in self.kills],
            "log_csv": asdict(self.log),
            "log_csv_vs_simulator": asdict(self.sim_log),
            "claims": {
                "settle": self.claims.settle,
                "checks": self.claims.checks,
                "claims_seen": self.claims.claims_seen,
                "double_claims_settling": len(self.claims.settling),
                "double_claims_settled": len(self.claims.settled),
                "settled": [asdict(d) for d in self.claims.settled[:20]],
                "settling": [asdict(d) for d in self.claims.settling[:20]],
            },
            "referee_violations": self.referee_violations,
            "referee_note": self.referee_note,
            "recording_valid": self.recording_valid,
            "restarts": self.restarts,
            "travelled_after_last_kill": self.travelled_after_last_kill,
            "problems": self.problems(),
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


def check_against_simulator(path: Path, sim_logs: dict[int, ItemLog], sim_seconds: float) -> SimLogCheck:
    """Compare log.csv row by row with the simulator's own ItemLogs, keyed by item-log tick."""
    check = SimLogCheck(sim_item_logs=len(sim_logs))
    ticks = round(sim_seconds / ITEM_RULE_PERIOD)
    check.ticks_unrecorded = sum(1 for k in range(ticks + 1) if k not in sim_logs)
    if check.ticks_unrecorded:
        check.first_problem = f"chaos recorded no simulator ItemLog for {check.ticks_unrecorded} tick(s)"
    rows: dict[int, list[int]] = {}
    if path.exists():
        with path.open(newline="") as f:
            for r in csv.DictReader(f):
                try:
                    rows.setdefault(round(float(r["sim_time"]) / ITEM_RULE_PERIOD), [int(r[c]) for c in _COLUMNS])
                except (KeyError, TypeError, ValueError):
                    continue  # check_log reports unreadable rows
    for tick, msg in sorted(sim_logs.items()):
        want = [getattr(msg, c) for c in _COLUMNS]
        got = rows.get(tick)
        if got is None:
            check.rows_missing += 1
        elif got != want:
            check.rows_differ += 1
            check.first_problem = check.first_problem or f"row at sim {msg.stamp:g} s is {got}, simulator {want}"
    check.rows_unexplained = sum(1 for tick in rows if tick not in sim_logs)
    if check.rows_missing and not check.first_problem:
        check.first_problem = f"{check.rows_missing} simulator item log(s) have no row in log.csv"
    if check.rows_unexplained and not check.first_problem:
        check.first_problem = f"{check.rows_unexplained} row(s) at ticks the simulator never published"
    return check


def referee_violations(summary: dict[str, Any]) -> tuple[bool, int | None, str]:
    """(block present, violations or None when unreadable, note) from summary.json's `referee`
    block; violations may be a count, or a list or a mapping of counts."""
    referee = summary.get("referee")
    if referee is None:
        return False, None, "summary.json has no referee block (no referee in this build): rule violations not checked"
    raw = referee.get("violations") if isinstance(referee, dict) else None
    count: int | None = None
    if isinstance(raw, int) and not isinstance(raw, bool) and raw >= 0:
        count = raw
    elif isinstance(raw, list):
        count = len(raw)
    elif isinstance(raw, dict) and all(isinstance(v, int) and not isinstance(v, bool) for v in raw.values()):
        count = sum(raw.values())
    if count is None:
        return True, None, f"summary.json's referee block has no readable violations: {referee!r:.200}"
    return True, count, f"referee: {count} violation(s)"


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
        self.audit = ClaimAudit()
        self.sim_logs: dict[int, ItemLog] = {}  # item-log tick -> the simulator's ItemLog
        self.bus: Bus | None = None
        self.item_logs: Reliable[ItemLog] | None = None  # the simulator's, once attached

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
        self.bus = bus
        self.monitor.attach(bus)
        self.alive = bus.alive(keys.ALL_ALIVE)

        def on_truth(env: Envelope[SimTruth]) -> None:
            self.truth = env.msg
            self.trail.append((env.msg.stamp, {r.robot_id: (r.x, r.y) for r in env.msg.robots}))
            self.audit.on_truth(env.msg)

        bus.latest(keys.SIM_TRUTH, SimTruth).on_update.append(on_truth)
        # `latest` runs its callbacks on every sample: nothing is skipped here.
        bus.latest(keys.ALL_FLEET_STATES, FleetState).on_update.append(lambda env: self.audit.on_fleet_state(env.msg))
        bus.latest(keys.WORLD_ITEMS, WorldItems).on_update.append(lambda env: self.audit.on_world(env.msg))
        self.item_logs = bus.reliable(keys.ITEM_LOG, ItemLog, maxsize=ITEM_LOG_HISTORY, history=ITEM_LOG_HISTORY)

    def record_item_logs(self) -> None:
        """Move the simulator's ItemLogs received so far into `sim_logs`."""
        while self.item_logs is not None and (env := self.item_logs.get_nowait()) is not None:
            tick = env.msg.stamp / ITEM_RULE_PERIOD
            if tick <= self.monitor.duration / ITEM_RULE_PERIOD + 1:  # a forged far-future stamp (auro fuzz) is no tick
                self.sim_logs[round(tick)] = env.msg

    async def fill_gaps(self) -> None:
        """Ask the simulator's `sim/item_log_history` for the ItemLogs chaos's own subscription
        missed (the router was away): the record the rows are compared with must be whole."""
        self.record_item_logs()
        if not self.sim_logs or self.bus is None:
            return
        newest = max(self.sim_logs)
        missing = next((k for k in range(newest) if k not in self.sim_logs), None)
        if missing is None:
            return
        # Stamps are never negative, so a missing tick 0 can only come from the subscription's history.
        after = self.sim_logs[missing - 1].stamp if missing else 0.0
        more = True
        while more:
            try:
                reply = await self.bus.query(keys.SIM_ITEM_LOG_HISTORY, ItemLogHistoryRequest(after=after), ItemLogHistory)
            except (QueryTimeout, QueryError) as exc:  # ask again at the next look
                log.info("chaos: item log history not available yet: %s", exc)
                return
            for msg in reply.items:
                self.sim_logs.setdefault(round(msg.stamp / ITEM_RULE_PERIOD), msg)
            more = reply.more and bool(reply.items)
            if reply.items:
                after = reply.items[-1].stamp

    async def observe(self) -> None:
        """Feed the claim audit and the item-log record for the whole mission."""
        next_fill = 0.0
        while True:
            await asyncio.sleep(0.2)
            self.audit.advance()
            self.record_item_logs()
            if self.monitor.sim_time >= next_fill:
                await self.fill_gaps()
                next_fill = self.monitor.sim_time + 5.0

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
                kill.back_sim_time = round(self.monitor.sim_time, 3)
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
    check_strategy(options.strategy)
    out = options.out.expanduser().resolve()
    out.mkdir(parents=True, exist_ok=True)
    clean_outputs(out)
    params = {
        "robots": str(options.robots), "seed": str(options.seed), "duration": f"{options.duration:g}",
        "speed": options.speed, "camera": "fast", "strategy": options.strategy, "out": str(out), "obstacles_flag": "",
        "sim_extra": "--lag 0" if options.lockstep else "",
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
    observer = asyncio.create_task(chaos.observe())
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, runner.request_stop, "interrupted", f"chaos received {sig.name}")
    try:
        result = await runner.run()
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
        tasks: list[asyncio.Future[Any]] = [chaos_task, observer, *extra_tasks]
        for task in tasks:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
    sim_seconds = monitor.sim_time
    injected = [k for k in kills if not math.isnan(k.wall)]
    chaos.record_item_logs()
    chaos.audit.advance(final=True)
    claims = ClaimCheck(options.settle, checks=chaos.audit.checks, claims_seen=chaos.audit.claims_seen)
    windows = [(k.sim_time, (k.back_sim_time if k.back_sim_time is not None else math.inf) + options.settle) for k in injected]
    for double in chaos.audit.found:
        settling = any(lo <= double.stamp <= hi for lo, hi in windows)
        (claims.settling if settling else claims.settled).append(double)
    summary = write_summary(options, result, monitor, out)
    present, violations, note = referee_violations(summary)
    if not present or violations is None:
        log.warning("chaos: %s", note)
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
        strategy=options.strategy,
        seed=options.seed,
        robots=options.robots,
        duration=options.duration,
        sim_log=check_against_simulator(out / "log.csv", chaos.sim_logs, sim_seconds),
        claims=claims,
        referee_present=present,
        referee_violations=violations,
        referee_note=note,
    )
    if len(injected) < len(kills):
        log.warning("chaos: only %d of %d kills were injected before the mission ended", len(injected), len(kills))
    (out / "chaos.json").write_text(json.dumps(report.as_dict(), indent=2) + "\n", encoding="utf-8")
    return report


def check_strategy(strategy: str) -> None:
    """Refuse a strategy the controller does not know (ValueError naming the known ones)."""
    from deploy.strategies import installed_strategies  # noqa: PLC0415  (asks the controller's command line)

    known = installed_strategies()
    if known and strategy not in known:
        raise ValueError(f"--strategy must be one of {', '.join(known)}, got {strategy!r}")


def write_summary(options: ChaosOptions, result: RunResult, monitor: MissionMonitor, out: Path) -> dict[str, Any]:
    """summary.json as `auro up` writes it (so whatever `auro up` reports, a referee block
    included, a chaos run reports too); returns it."""
    args = argparse.Namespace(
        robots=options.robots, seed=options.seed, duration=options.duration, speed=options.speed,
        strategy=options.strategy, camera="fast", no_obstacles=False, odom_noise=None, lockstep=options.lockstep,
        port=options.port,
    )  # fmt: skip
    summary = build_summary(args, result, monitor, [], out)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    return summary


def load_clean(path: Path, options: ChaosOptions) -> int:
    """The score of a clean run in `path` (its summary.json), refusing one of another mission."""
    summary_path = path / "summary.json" if path.is_dir() else path
    try:
        summary = json.loads(summary_path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ValueError(f"--clean: cannot read {summary_path}: {exc}") from exc
    want = {"seed": options.seed, "robots": options.robots, "duration": options.duration, "strategy": options.strategy}
    differ = {k: summary.get(k) for k, v in want.items() if summary.get(k) != v}
    if differ:
        raise ValueError(f"--clean: {summary_path} is another mission: {differ}, this one {want}")
    if summary.get("exit_code") != 0 or any((summary.get("restarts") or {}).values()):
        raise ValueError(f"--clean: {summary_path} is not a clean complete run (exit code or restarts)")
    return int(summary["score"])


async def run_with_clean(
    options: ChaosOptions, clean: Path | None = None, *, clean_lockstep: bool = False
) -> tuple[ChaosReport, ChaosReport | None]:
    """The chaos run beside a clean one of the same mission: the clean run goes first into
    OUT/clean (no kills), unless `clean` names a finished one to reuse. Returns both reports
    (the clean one is None when reused). `clean_lockstep`: the clean run in the exact lock step,
    so its score is the seed's own and not one draw of the default lag's."""
    clean_report = None
    if clean is not None:
        clean_score, source = load_clean(clean, options), str(clean)
    else:
        check_strategy(options.strategy)
        clean_dir = options.out / "clean"
        lockstep = options.lockstep or clean_lockstep
        clean_options = replace(options, out=clean_dir, kills=0, victims=None, verify_recording=False, lockstep=lockstep)
        clean_report = await run_chaos(clean_options)
        if clean_report.result.exit_code != 0:
            raise RuntimeError(f"the clean run failed: {clean_report.result.reason} {clean_report.result.detail}")
        clean_score, source = clean_report.score, str(clean_dir)
    report = await run_chaos(options)
    report.clean_score, report.clean_source = clean_score, source
    path = options.out.expanduser().resolve() / "chaos.json"
    path.write_text(json.dumps(report.as_dict(), indent=2) + "\n", encoding="utf-8")
    return report, clean_report


def _last_robot_kill(kills: Sequence[Kill]) -> float:
    robot_kills = [k.sim_time for k in kills if "-robot" in k.process]
    return max(robot_kills or [k.sim_time for k in kills] or [0.0])


def format_report(report: ChaosReport, planned: int) -> str:
    lines = [f"{'process':<22} {'sim s':>7} {'restart s':>10} {'on bus s':>9}"]
    for k in report.kills:
        lines.append(f"{k.process:<22} {k.sim_time:>7.2f} {k.restart_latency!s:>10} {k.back_on_bus!s:>9}")
    lg, sl, cl = report.log, report.sim_log, report.claims
    clean = "no clean run" if report.clean_score is None else (
        f"clean run {report.clean_score} ({report.clean_source}), ratio {report.score_ratio}, "
        f"difference {report.score - report.clean_score:+d}"
    )  # fmt: skip
    lines += [
        f"kills: {len(report.kills)} of {planned} injected, {sum(k.survived for k in report.kills)} survived",
        f"mission: {report.strategy} strategy, {report.robots} robot(s), seed {report.seed}; "
        f"{report.result.reason} at sim {report.sim_seconds:g} s",
        f"score: chaos {report.score} (ground truth {report.truth_score}); {clean}",
        f"log.csv: {lg.rows} rows, counter contiguous {lg.counter_contiguous}, monotone {lg.monotone}, "
        f"rows lost {lg.rows_lost} of {lg.ticks_expected} ticks, final total {lg.final.get('total_value')}",
        f"log.csv vs the simulator's {sl.sim_item_logs} item logs: {sl.rows_missing} missing, {sl.rows_differ} differ, "
        f"{sl.rows_unexplained} unexplained, {sl.ticks_unrecorded} tick(s) unrecorded",
        f"claims: {cl.claims_seen} over {cl.checks} maps; double claims {len(cl.settled)} settled, "
        f"{len(cl.settling)} within {cl.settle:g} sim s of a restart",
        report.referee_note,
        f"recording valid: {report.recording_valid}",
        f"restarts: {', '.join(f'{k} {v}' for k, v in report.restarts.items() if v) or 'none'}",
        f"travelled after the last kill [m]: {report.travelled_after_last_kill}",
        "chaos: OK" if report.ok else "chaos: FAILED " + "; ".join(report.problems()),
    ]
    return "\n".join(lines)


# --- the command ------------------------------------------------------------------------------


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:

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
    p.add_argument(
        "--strategy", default=DEFAULT_STRATEGY, help="controller strategy, as `auro up` (default %(default)s)"
    )
    p.add_argument(
        "--clean", type=Path, default=None,
        help="a finished clean run of the same mission (folder or summary.json) to compare the score with; "
        "default: run one first into OUT/clean",
    )  # fmt: skip
    p.add_argument("--no-clean", action="store_true", help="no clean run: the score is not compared")
    p.add_argument("--lockstep", action="store_true",
                   help="both runs in the exact lock step, so the clean run is what this seed does without faults")
    p.set_defaults(func=cmd_chaos, subparser=p)


def cmd_chaos(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    if args.kills < 0 or args.kills > 1000:
        parser.error(f"--kills must be 0..1000, got {args.kills}")
    if not port_free(args.port):
        parser.error(f"--port {args.port}: 127.0.0.1:{args.port} is already in use")
    problem = writable_dir_problem(args.out)
    if problem:
        parser.error(f"--out: {problem}")
    victims = tuple(v.strip() for v in args.victims.split(",") if v.strip()) if args.victims else None
    if victims is not None and SIMULATOR in victims:
        parser.error("--victims: the simulator is never killed (its exit ends the mission)")
    try:
        check_strategy(args.strategy)
    except ValueError as exc:
        parser.error(str(exc))
    if args.clean is not None and args.no_clean:
        parser.error("--clean and --no-clean exclude each other")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)-7s %(name)s | %(message)s", datefmt="%H:%M:%S")
    options = ChaosOptions(
        out=args.out, duration=args.duration, kills=args.kills, robots=args.robots, seed=args.seed, port=args.port,
        victims=victims, namespace=os.environ.get("AURO_NAMESPACE", keys.DEFAULT_NAMESPACE), strategy=args.strategy,
        lockstep=args.lockstep,
    )  # fmt: skip
    try:
        if args.no_clean:
            report = asyncio.run(run_chaos(options))
        else:
            report, _ = asyncio.run(run_with_clean(options, args.clean))
    except ValueError as exc:
        parser.error(str(exc))
    except RuntimeError as exc:
        print(f"auro chaos: {exc}", file=sys.stderr)  # noqa: T201
        return 1
    print(format_report(report, args.kills))  # noqa: T201  (the command's output)
    print(f"report: {args.out / 'chaos.json'}")  # noqa: T201
    return 0 if report.ok else 1
