"""`auro bench profile`: one real mission (`auro up`, exactly as users run it) profiled like `top`
plus `ros2 topic hz`: the CPU of every process of its tree, the samples and bytes of every key
on its router, both per sim second, and its real-time factor; printed and written to
OUT/profile.json and OUT/profile.md.

CPU is polled with psutil over the `auro up` process tree, the last value seen kept per process
(restarted ones get new pids; all pids of one name are summed). Each figure exists twice: for
the whole run (start-up and shutdown included) and for the ticking window, from the first
`clock` sample the probe sees to the last clock advance, which is what a long mission costs.
The pure parts (names from command lines, robot ids collapsed, windows, tables) are unit-tested.
"""

# ruff: noqa: T201  (a benchmark's figures are its printed output)

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import re
import shlex
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import zenoh

from bus_schema import keys, registry
from bus_schema.codec import DecodeError, decode
from bus_schema.messages import Clock
from bus_schema.world import DEFAULT_STRATEGY, MAX_ROBOTS
from bus_schema.zconfig import build_config, env_namespace, mission_client
from deploy import argtypes as a
from deploy import up_args
from deploy.bench import launch, probe
from deploy.bench.latency import QUERY_PERIOD, QueryProbe, percentiles
from deploy.bench.launch import MissionSpec
from deploy.outputs import writable_dir_problem
from deploy.provenance import git_state
from deploy.strategies import installed_strategies as available_strategies

POLL_PERIOD = 0.25  # [s] wall between two CPU polls of the process tree
STALLED = 1.0  # [s] wall without a clock advance after which the mission counts as not ticking (queries pause)
ROOT = Path(__file__).resolve().parents[2]
RUNNER = "auro up"
# `auro up` flags that `bench profile` sets itself (from its own options) and --up-args may not change.
OWN_FLAGS = ("robots", "duration", "seed", "speed", "camera", "strategy", "out", "port")
_ROBOT = re.compile(r"(?<![A-Za-z0-9_])robot\d+(?![A-Za-z0-9_])")  # a robot id inside a key chunk
_ROBOT_SUFFIX = re.compile(r"^(?P<kind>.+)-(?P<robot>robot\d+)$")

NOTES = (
    "CPU is user + system time polled every {period:g} s wall over the `auro up` process tree; a process's "
    "CPU after its last poll (at most one period, at exit) is missed (the kernel's total for the tree is "
    "given for comparison). The whole run includes start-up and shutdown.",
    "The ticking window runs from the first clock sample the probe saw to the last clock advance it saw.",
    "Samples and bytes are counted by a probe subscribed to `{namespace}/**` on the mission's router: bytes are "
    "payloads (no zenoh framing); queries (services, nav goals) and liveliness are not counted. The probe "
    "is one more subscriber: the router forwards it one more copy of every sample, and its CPU (with the "
    "polling's) is not in the tables but given below them.",
    "nominal/sim s is the bus registry's rate for the key (`bus_schema.registry`, `-`: on events or at the "
    "stamps a paced loop chooses); a measured rate far from it points at a stalled or flooding publisher.",
)


# --- names ----------------------------------------------------------------------------------


def process_name(cmdline: Sequence[str]) -> str | None:
    """The runner's name of the process with this command line: the module after `-m` (its last
    dotted part, as the Procfile names entries), plus `-ROBOT` after `--robot ROBOT`;
    `deploy.cli SUB` (or the `auro` console script) is `auro SUB`; `deploy.compose GROUP` is
    `composed-GROUP`; otherwise the program's file name. None for an empty command line (a zombie, or no permission)."""
    if not cmdline:
        return None
    args = list(cmdline)
    module: str | None = None
    rest: list[str] = []
    if "-m" in args[1:]:
        i = args.index("-m", 1)
        if i + 1 < len(args):
            module, rest = args[i + 1], args[i + 2 :]
    elif len(args) >= 2 and Path(args[1]).name == "auro":
        module, rest = "deploy.cli", args[2:]
    elif Path(args[0]).name == "auro":
        module, rest = "deploy.cli", args[1:]
    if module is None:
        return Path(args[0]).name or None
    if module == "deploy.cli":
        sub = next((r for r in rest if not r.startswith("-")), None)
        return f"auro {sub}" if sub else "auro"
    if module == "deploy.compose":
        # `auro up --compose`: the group is the runner's name (`robot1`, `services`)
        return f"composed-{rest[0]}" if rest and not rest[0].startswith("-") else "composed"
    name = module.rsplit(".", 1)[-1]
    robot = _flag_value(rest, "--robot")
    return f"{name}-{robot}" if robot else name


def _flag_value(args: Sequence[str], flag: str) -> str | None:
    for i, arg in enumerate(args):
        if arg == flag and i + 1 < len(args):
            return args[i + 1]
        if arg.startswith(flag + "="):
            return arg[len(flag) + 1 :]
    return None


def split_robot(name: str) -> tuple[str, str | None]:
    """(kind, robot) of a process name: `controller-robot2` -> (`controller`, `robot2`)."""
    m = _ROBOT_SUFFIX.match(name)
    return (m["kind"], m["robot"]) if m else (name, None)


def key_pattern(key: str) -> str:
    """A key with every robot id replaced by `{robot}`: `auro/robot1/odom` -> `auro/{robot}/odom`,
    `auro/pace/pose-robot2` -> `auro/pace/pose-{robot}`."""
    return _ROBOT.sub("{robot}", key)


# --- CPU accounting (pure) ------------------------------------------------------------------


Ident = tuple[int, float]  # (pid, create time [s since the epoch]): a pid reused later is another process


@dataclass
class CpuTracker:
    """The last CPU time seen per process; a process's latest name wins (a child polled between
    fork and exec still shows its parent's command line)."""

    last: dict[Ident, tuple[str, float]] = field(default_factory=dict)  # -> (name, user + system [s])

    def update(self, ident: Ident, name: str, cpu: float) -> None:
        self.last[ident] = (name, cpu)

    def totals(self) -> dict[str, float]:
        """CPU seconds per name, summed over every process of that name."""
        out: dict[str, float] = {}
        for name, cpu in self.last.values():
            out[name] = out.get(name, 0.0) + cpu
        return out

    def pids(self) -> dict[str, int]:
        """How many processes carried each name (more than one: restarted)."""
        out: dict[str, int] = {}
        for name, _ in self.last.values():
            out[name] = out.get(name, 0) + 1
        return out


def difference(end: Mapping[str, float], start: Mapping[str, float]) -> dict[str, float]:
    """Per name `end - start`; a name that started later counts from zero."""
    return {name: max(0.0, value - start.get(name, 0.0)) for name, value in end.items()}


def by_kind(values: Mapping[str, float]) -> dict[str, tuple[int, float]]:
    """Robot-scoped names collapsed: kind -> (how many names, summed value)."""
    out: dict[str, tuple[int, float]] = {}
    for name, value in values.items():
        kind, _ = split_robot(name)
        n, total = out.get(kind, (0, 0.0))
        out[kind] = (n + 1, total + value)
    return out


def kind_label(kind: str, n: int) -> str:
    return f"{kind} x{n}" if n > 1 else kind


# --- traffic accounting (pure) --------------------------------------------------------------

Counts = dict[str, tuple[int, int]]  # key -> (samples, payload bytes)


def count_difference(end: Mapping[str, tuple[int, int]], start: Mapping[str, tuple[int, int]]) -> Counts:
    out: Counts = {}
    for key, (n, b) in end.items():
        n0, b0 = start.get(key, (0, 0))
        out[key] = (n - n0, b - b0)
    return out


def by_pattern(counts: Mapping[str, tuple[int, int]]) -> dict[str, tuple[int, int, int]]:
    """Keys collapsed to patterns: pattern -> (how many keys, samples, bytes)."""
    out: dict[str, tuple[int, int, int]] = {}
    for key, (n, b) in counts.items():
        pattern = key_pattern(key)
        k, n0, b0 = out.get(pattern, (0, 0, 0))
        out[pattern] = (k + 1, n0 + n, b0 + b)
    return out


def nominal_rate(key: str, namespace: str) -> float | None:
    """The registry's nominal samples per sim second on absolute `key` (None: on events, or not
    a registry key)."""
    entry = registry.lookup(keys.relative(key, namespace))
    return entry.rate if entry is not None else None


# --- the measured figures -------------------------------------------------------------------


@dataclass(frozen=True)
class Window:
    """A snapshot of everything counted, at one moment of the run."""

    wall: float  # [s] time.monotonic()
    stamp: float  # [sim s] the newest clock sample's stamp
    cpu: dict[str, float]  # [s] per process name
    counts: Counts
    own_cpu: float  # [s] this process (probe and polling)


@dataclass(frozen=True)
class Measurement:
    """What a profile measured; `first`/`last` are None when the clock was never seen."""

    cpu: dict[str, float]  # [s] whole run, per name
    pids: dict[str, int]
    counts: Counts  # whole run
    own_cpu: float  # [s] this process during the whole run
    first: Window | None
    last: Window | None
    query_rtts: tuple[float, ...] = ()  # [s] item-assessment round trips while the clock advanced
    queries_lost: int = 0

    @property
    def window(self) -> tuple[Window, Window] | None:
        """(first, last) when the clock was seen advancing, else None."""
        if self.first is not None and self.last is not None and self.last.stamp > self.first.stamp:
            return self.first, self.last
        return None


def _r(x: float, digits: int = 3) -> float:
    return round(x, digits)


def _per(value: float, seconds: float) -> float:
    return value / seconds if seconds > 0 else 0.0


def figures(
    m: Measurement, sim_seconds: float, wall_seconds: float, tree_cpu: float | None, namespace: str = keys.DEFAULT_NAMESPACE
) -> dict[str, Any]:
    """Every figure of a profile as plain data (what profile.json holds; the tables are built
    from it). `sim_seconds` is the run's (summary.json), `wall_seconds` the whole `auro up`'s,
    `tree_cpu` the kernel's CPU total for the tree (None: unknown)."""
    window = m.window
    first, last = window if window else (None, None)
    tick_cpu = difference(last.cpu, first.cpu) if last and first else None
    tick_sim = last.stamp - first.stamp if last and first else 0.0
    tick_wall = last.wall - first.wall if last and first else 0.0

    def cpu_row(label: str, whole: float, tick: float | None, **extra: Any) -> dict[str, Any]:
        row: dict[str, Any] = {
            "name": label,
            **extra,
            "cpu_seconds": _r(whole),
            "ms_per_sim_s": _r(1e3 * _per(whole, sim_seconds), 2),
        }
        if tick is not None:
            row |= {
                "ticking_cpu_seconds": _r(tick),
                "ticking_ms_per_sim_s": _r(1e3 * _per(tick, tick_sim), 2),
                "ticking_core_percent": _r(100 * _per(tick, tick_wall), 1),
            }
        return row

    def order(name: str) -> float:
        return -(tick_cpu.get(name, 0.0) if tick_cpu is not None else m.cpu[name])

    processes = [
        cpu_row(name, m.cpu[name], tick_cpu.get(name, 0.0) if tick_cpu is not None else None, pids=m.pids.get(name, 1))
        for name in sorted(m.cpu, key=lambda n: (order(n), n))
    ]
    whole_kinds = by_kind(m.cpu)
    tick_kinds = by_kind(tick_cpu) if tick_cpu is not None else {}

    def kind_order(item: tuple[str, tuple[int, float]]) -> tuple[float, str]:
        kind, (_, whole) = item
        return (-(tick_kinds[kind][1] if kind in tick_kinds else whole), kind)

    kinds = [
        cpu_row(kind_label(kind, n), total, tick_kinds[kind][1] if kind in tick_kinds else None, kind=kind, count=n)
        for kind, (n, total) in sorted(whole_kinds.items(), key=kind_order)
    ]
    total = cpu_row("total", sum(m.cpu.values()), sum(tick_cpu.values()) if tick_cpu is not None else None)

    rate_counts = count_difference(last.counts, first.counts) if last and first else m.counts
    rate_sim = tick_sim if window else sim_seconds

    def traffic_row(label: str, samples: int, size: int, rate: tuple[int, int], **extra: Any) -> dict[str, Any]:
        return {
            "name": label, **extra, "samples": samples, "bytes": size,
            "samples_per_sim_s": _r(_per(rate[0], rate_sim), 2), "bytes_per_sim_s": _r(_per(rate[1], rate_sim), 1),
            "bytes_per_sample": _r(_per(size, samples), 1),
        }  # fmt: skip

    key_rows = [
        traffic_row(key, n, b, rate_counts.get(key, (0, 0)), nominal_per_sim_s=nominal_rate(key, namespace))
        for key, (n, b) in sorted(m.counts.items(), key=lambda kv: (-kv[1][0], kv[0]))
    ]
    rate_patterns = by_pattern(rate_counts)
    pattern_rows = [
        traffic_row(p, n, b, rate_patterns.get(p, (0, 0, 0))[1:], keys=k)
        for p, (k, n, b) in sorted(by_pattern(m.counts).items(), key=lambda kv: (-kv[1][1], kv[0]))
    ]
    all_samples = sum(n for n, _ in m.counts.values())
    all_bytes = sum(b for _, b in m.counts.values())
    rate_total = (sum(n for n, _ in rate_counts.values()), sum(b for _, b in rate_counts.values()))
    return {
        "cpu": {
            "poll_period_s": POLL_PERIOD,
            "sim_seconds": _r(sim_seconds),
            "wall_seconds": _r(wall_seconds),
            "ticking": {"sim_seconds": _r(tick_sim), "wall_seconds": _r(tick_wall)} if tick_cpu is not None else None,
            "processes": processes,
            "kinds": kinds,
            "total": total,
            "kernel_tree_cpu_seconds": _r(tree_cpu) if tree_cpu is not None else None,
            "profiler_cpu_seconds": _r(m.own_cpu),
            "profiler_ticking_cpu_seconds": _r(last.own_cpu - first.own_cpu) if last and first else None,
        },
        "queries": {
            "key": keys.SVC_ITEM_ASSESSMENT,
            "period_s": QUERY_PERIOD,
            **{k: (_r(1e3 * v, 3) if isinstance(v, float) else v) for k, v in percentiles(m.query_rtts).items()},
            "lost": m.queries_lost,
        },
        "traffic": {
            "namespace": namespace,
            "rate_window": "ticking window" if window else "whole run",
            "rate_sim_seconds": _r(rate_sim),
            "keys": key_rows,
            "patterns": pattern_rows,
            "total": traffic_row("total", all_samples, all_bytes, rate_total),
        },
    }


# --- tables ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Table:
    title: str
    headers: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    left: int = 1  # the first `left` columns are text (left-aligned); the rest are numbers

    def text(self) -> str:
        widths = [max([len(h), *(len(r[i]) for r in self.rows)]) for i, h in enumerate(self.headers)]

        def line(cells: Sequence[str]) -> str:
            return "  ".join(
                c.ljust(w) if i < self.left else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths, strict=True))
            )

        rule = "  ".join("-" * w for w in widths)
        return "\n".join([self.title, line(self.headers), rule, *(line(r) for r in self.rows)]).rstrip()

    def markdown(self) -> str:
        def line(cells: Sequence[str]) -> str:
            return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"

        align = tuple("---" if i < self.left else "---:" for i in range(len(self.headers)))
        return "\n".join([f"**{self.title}**", "", line(self.headers), line(align), *(line(r) for r in self.rows)])


def _f(x: float | None, digits: int) -> str:
    return "-" if x is None else f"{x:,.{digits}f}"


def cpu_table(title: str, rows: Sequence[Mapping[str, Any]], total: Mapping[str, Any], *, pids: bool) -> Table:
    ticking = "ticking_cpu_seconds" in total
    headers = ("process" if pids else "kind", *(("pids",) if pids else ()), "CPU s", "ms/sim s")
    if ticking:
        headers += ("ticking CPU s", "ticking ms/sim s", "% core")

    def cells(r: Mapping[str, Any], first: str, pid: str) -> tuple[str, ...]:
        out = (first, *((pid,) if pids else ()), _f(r["cpu_seconds"], 2), _f(r["ms_per_sim_s"], 1))
        if ticking:
            out += (
                _f(r.get("ticking_cpu_seconds"), 2),
                _f(r.get("ticking_ms_per_sim_s"), 1),
                _f(r.get("ticking_core_percent"), 1),
            )
        return out

    body = [cells(r, r["name"], str(r.get("pids", ""))) for r in rows]
    body.append(cells(total, "total", ""))
    return Table(title, headers, tuple(body))


def traffic_table(
    title: str, rows: Sequence[Mapping[str, Any]], total: Mapping[str, Any] | None, *, first: str, nominal: bool = False
) -> Table:
    """`nominal`: a column with the registry's nominal samples per sim second of each key."""
    headers = (first, "samples", "kB", "samples/sim s", *(("nominal/sim s",) if nominal else ()), "kB/sim s", "B/sample")

    def cells(r: Mapping[str, Any]) -> tuple[str, ...]:
        rate = r.get("nominal_per_sim_s")
        return (
            r["name"], f"{r['samples']:,}", _f(r["bytes"] / 1e3, 1), _f(r["samples_per_sim_s"], 1),
            *((("-" if rate is None else f"{rate:g}"),) if nominal else ()),
            _f(r["bytes_per_sim_s"] / 1e3, 2), _f(r["bytes_per_sample"], 0),
        )  # fmt: skip

    body = [cells(r) for r in rows]
    if total is not None:
        body.append(cells(total))
    return Table(title, headers, tuple(body))


def tables(profile: Mapping[str, Any]) -> list[Table]:
    cpu, traffic = profile["cpu"], profile["traffic"]
    tick = cpu["ticking"]
    window = f"whole run = {cpu['sim_seconds']:g} sim s in {cpu['wall_seconds']:.1f} s wall, start-up included; " + (
        f"ticking = {tick['sim_seconds']:g} sim s in {tick['wall_seconds']:.1f} s wall" if tick else "clock not seen"
    )
    rate = f"rates over the {traffic['rate_window']}, {traffic['rate_sim_seconds']:g} sim s"
    return [
        cpu_table(f"CPU per process: {window}", cpu["processes"], cpu["total"], pids=True),
        cpu_table("CPU per kind", cpu["kinds"], cpu["total"], pids=False),
        traffic_table(f"Bus traffic per key pattern: {rate}", traffic["patterns"], traffic["total"], first="pattern"),
        traffic_table("Bus traffic per key", traffic["keys"], None, first="key", nominal=True),
    ]


def headline(profile: Mapping[str, Any]) -> str:
    m, run, git = profile["mission"], profile["run"], profile["git"]
    rev = f"{git['revision'] or 'unknown'}{' (dirty)' if git['dirty'] else ''}"
    extra = f", auro up {' '.join(m['up_args'])}" if m["up_args"] else ""
    return (
        f"{m['robots']} robot(s), {m['duration']:g} sim s, seed {m['seed']}, strategy {m['strategy']}, "
        f"speed {m['speed']}, camera {m['camera']}{extra}; revision {rev}, {profile['machine']['cores']} core(s)\n"
        f"real-time factor {run['real_time_factor']} ({run['sim_seconds']} sim s in {run['wall_seconds']} s wall), "
        f"score {run['score']}, exit {run['returncode']}"
    )


def query_line(queries: Mapping[str, Any] | None) -> str | None:
    """The query round trips as one line (None for a profile made before they were measured)."""
    if not queries:
        return None
    if not queries["n"]:
        return f"query round trips ({queries['key']}): none measured, {queries['lost']} lost"
    return (
        f"query round trips ({queries['key']}, one every {queries['period_s']:g} s wall while the clock advanced): "
        f"n {queries['n']}, p50 {queries['p50']:.2f} ms, p90 {queries['p90']:.2f} ms, p99 {queries['p99']:.2f} ms, "
        f"max {queries['max']:.2f} ms, {queries['lost']} lost"
    )


def footer(profile: Mapping[str, Any]) -> list[str]:
    cpu = profile["cpu"]
    out = []
    line = query_line(profile.get("queries"))
    if line is not None:
        out.append(line)
    kernel = cpu["kernel_tree_cpu_seconds"]
    if kernel is not None:
        out.append(f"polled CPU total {cpu['total']['cpu_seconds']:.2f} s; the kernel's total for the tree {kernel:.2f} s")
    ticking = cpu["profiler_ticking_cpu_seconds"]
    out.append(
        f"this profiler (probe + polling, not in the tables): {cpu['profiler_cpu_seconds']:.2f} s CPU"
        + (f", {ticking:.2f} s of it while ticking" if ticking is not None else "")
    )
    namespace = profile["traffic"]["namespace"]
    out += [n.format(period=cpu["poll_period_s"], namespace=namespace) for n in NOTES]
    return out


def markdown(profile: Mapping[str, Any]) -> str:
    parts = [f"Profile of one mission: {headline(profile)}".replace("\n", "; ")]
    parts += [t.markdown() for t in tables(profile)]
    parts.append("\n".join(f"- {line}" for line in footer(profile)))
    return "\n\n".join(parts) + "\n"


def text(profile: Mapping[str, Any]) -> str:
    parts = [headline(profile), *(t.text() for t in tables(profile)), "\n".join(footer(profile))]
    return "\n\n".join(parts)


# --- measuring a running mission --------------------------------------------------------------


def load_psutil() -> Any:
    """psutil, imported only when a profile runs: `auro` registers this command on every start
    and must not need it. ImportError when it is not installed."""
    import psutil  # noqa: PLC0415

    return psutil


def _own_cpu() -> float:
    t = load_psutil().Process().cpu_times()
    return float(t.user + t.system)


def _children_cpu() -> float:
    """CPU of this process's reaped descendants, as the kernel counts it."""
    t = os.times()
    return t.children_user + t.children_system


class Profiler:
    """Attached to one mission through `run_mission`'s `on_port`: finds the `auro up` process,
    polls its tree's CPU and counts the mission's bus samples until cancelled."""

    def __init__(self, namespace: str, period: float = POLL_PERIOD) -> None:
        self.namespace = namespace
        self.period = period
        self.tracker = CpuTracker()
        self.counts: Counts = {}
        self.first: Window | None = None
        self.last: Window | None = None
        self._clock_key = keys.absolute(keys.CLOCK, namespace)
        self._clock: bytes | None = None  # the newest clock payload (written by zenoh's thread)
        self._clock_seen: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._own_start = _own_cpu()
        self.queries: QueryProbe | None = None

    def measurement(self) -> Measurement:
        rtts: tuple[float, ...] = ()
        lost = 0
        if self.queries is not None:  # a query lost after the last clock advance met a stopping service
            rtts = tuple(self.queries.rtts)
            lost = self.queries.lost_before(self.last.wall) if self.last is not None else len(self.queries.lost_sent)
        return Measurement(
            self.tracker.totals(), self.tracker.pids(), dict(self.counts), _own_cpu() - self._own_start, self.first,
            self.last, rtts, lost,
        )  # fmt: skip

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # zenoh thread: count, nothing more. Whole-tuple stores keep a dict copy on the loop consistent.
        key = str(sample.key_expr)
        n, b = self.counts.get(key, (0, 0))
        self.counts[key] = (n + 1, b + len(sample.payload))
        if key == self._clock_key:
            first = self._clock is None
            self._clock = sample.payload.to_bytes()
            if first and self._loop is not None and self._clock_seen is not None:
                with contextlib.suppress(RuntimeError):  # the loop may be closing
                    self._loop.call_soon_threadsafe(self._clock_seen.set)

    def _stamp(self) -> float | None:
        payload = self._clock
        if payload is None:
            return None
        try:
            return decode(Clock, payload).stamp
        except DecodeError:
            return None

    def poll(self, root: Any) -> None:
        psutil = load_psutil()
        try:
            procs = [root, *root.children(recursive=True)]
        except psutil.Error:
            procs = [root]
        for p in procs:
            try:
                with p.oneshot():
                    name = process_name(p.cmdline()) or p.name()
                    t = p.cpu_times()
            except psutil.Error:
                continue  # exited (its last value stays) or not readable
            self.tracker.update((p.pid, p.create_time()), name, t.user + t.system)

    def _window(self, stamp: float) -> Window:
        # dict() copies in one step under the GIL, and the zenoh thread stores whole tuples.
        return Window(time.monotonic(), stamp, self.tracker.totals(), dict(self.counts), _own_cpu() - self._own_start)

    async def run(self, port: int) -> None:
        self._loop = asyncio.get_running_loop()
        self._clock_seen = asyncio.Event()
        root = await _find_runner(port)
        await probe.wait_listening(port)
        session = await asyncio.to_thread(zenoh.open, build_config(mission_client(port, self.namespace)))
        subscriber = session.declare_subscriber(f"{self.namespace}/**", self._on_sample)  # undeclared by close()
        # Round trips are timed only while the clock advances: a query lost in the start-up or the
        # shutdown (services gone) is not the mission's.
        self.queries = QueryProbe(session, self.namespace)
        self.queries.start()
        try:
            while True:
                self.poll(root)
                stamp = self._stamp()
                if stamp is not None:
                    if self.first is None:
                        self.first = self.last = self._window(stamp)
                    elif self.last is not None and stamp > self.last.stamp:
                        self.last = self._window(stamp)
                advancing = self.last is not None and time.monotonic() - self.last.wall < STALLED
                if advancing:
                    self.queries.active.set()
                else:
                    self.queries.active.clear()
                if self.first is None:
                    with contextlib.suppress(TimeoutError):  # wake at once on the first clock sample
                        await asyncio.wait_for(self._clock_seen.wait(), self.period)
                else:
                    await asyncio.sleep(self.period)
        finally:
            self.queries.active.clear()
            await asyncio.to_thread(self.queries.stop)
            await asyncio.to_thread(session.close)
            del subscriber


async def _find_runner(port: int, timeout: float = 30.0) -> Any:
    """This process's `auro up ... --port PORT` child, once it has exec'd."""
    psutil = load_psutil()
    deadline = time.monotonic() + timeout
    me = psutil.Process()
    while True:
        for child in me.children():
            with contextlib.suppress(psutil.Error):
                cmd = child.cmdline()
                if process_name(cmd) == RUNNER and _flag_value(cmd, "--port") == str(port):
                    return child
        if time.monotonic() > deadline:
            raise TimeoutError(f"no `auro up --port {port}` child process after {timeout:g} s")
        await asyncio.sleep(0.02)


# --- the command ----------------------------------------------------------------------------


class _Refused(Exception):
    pass


class _Checker(argparse.ArgumentParser):
    """The `auro up` flags (deploy.up_args) with errors raised instead of printed, to check --up-args."""

    def error(self, message: str) -> Any:
        raise _Refused(message)


def check_up_args(text: str, trailing: Sequence[str], spec: MissionSpec) -> list[str]:
    """The further `auro up` flags: --up-args split as a shell would, then those after `--`.
    ValueError when they do not parse as `auro up` flags or change a setting that `bench
    profile` sets itself (from `spec`, or the router port it picks)."""
    try:
        extra = [*shlex.split(text), *trailing]
    except ValueError as exc:
        raise ValueError(f"--up-args: {exc}") from None
    text = shlex.join(extra)
    checker = _Checker(prog="auro up")
    up_args.add_arguments(checker)
    for port in (1, 2):  # two stand-ins for the port picked later: any --port in `extra` changes one
        own = spec.argv(port)[4:]  # after `python -m deploy.cli up`
        try:
            base = checker.parse_args(own)
            both = checker.parse_args([*own, *extra])
        except _Refused as exc:
            raise ValueError(f"auro up flags {text!r}: auro up: {exc}") from None
        for flag in OWN_FLAGS:
            if getattr(base, flag) != getattr(both, flag):
                fixed = "the profile picks a free one" if flag == "port" else f"use `bench profile --{flag}`"
                raise ValueError(f"auro up flags {text!r} set --{flag}: {fixed}")
    return extra


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "profile",
        help="one mission's CPU per process and samples and bytes per key, per sim second, and its RTF",
        description=(
            "Run one real mission (`auro up`) and measure the CPU of each of its processes, the samples and bytes "
            "of each bus key, both per sim second, and the real-time factor: tables, profile.json and profile.md."
        ),
    )
    p.add_argument("--robots", type=a.robots, default=3, help=f"fleet size 1..{MAX_ROBOTS} (default %(default)s)")
    p.add_argument("--duration", type=a.positive_seconds, default=60.0, help="mission length [sim s] (default %(default)g)")
    p.add_argument("--seed", type=int, default=0, help="item placement seed (default %(default)s)")
    p.add_argument("--camera", choices=a.CAMERAS, default="fast", help="camera mode (default %(default)s)")
    p.add_argument("--strategy", default=DEFAULT_STRATEGY, help="controller strategy (default %(default)s, as auro up)")
    p.add_argument("--speed", type=a.speed, default="max", help="target real-time factor, or max (default %(default)s)")
    p.add_argument(
        "--up-args",
        default="",
        metavar="FLAGS",
        help="further `auro up` flags as one shell-quoted string, e.g. --up-args='--lockstep --no-obstacles'",
    )
    p.add_argument(
        "up_flags",
        nargs="*",
        metavar="-- UP_FLAGS",
        help="further `auro up` flags after a `--`, e.g. `auro bench profile --robots 1 -- --lockstep`",
    )
    p.add_argument(
        "--out", type=Path, default=Path("out/profile"), help="output folder (default %(default)s; the mission in OUT/mission)"
    )
    p.set_defaults(func=cmd_profile, subparser=p)


def cmd_profile(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    installed = available_strategies()
    if args.strategy not in installed:
        parser.error(f"--strategy: {args.strategy!r} is not an installed strategy; installed: {', '.join(installed)}")
    problem = writable_dir_problem(args.out.expanduser())
    if problem:
        parser.error(f"--out: {problem}")
    out = args.out.expanduser().resolve()
    spec = MissionSpec("profile", out / "mission", args.robots, args.seed, args.duration, args.strategy, args.speed, args.camera)
    try:
        extra = check_up_args(args.up_args, args.up_flags, spec)
    except ValueError as exc:
        parser.error(str(exc))
    spec = replace(spec, extra=tuple(extra))
    try:
        load_psutil()
    except ImportError:
        parser.error("needs psutil to read the processes' CPU times: pip install psutil")

    namespace = env_namespace()
    profiler = Profiler(namespace)

    async def attach(_spec: MissionSpec, port: int) -> None:
        await profiler.run(port)

    load_before = os.getloadavg()
    tree_before = _children_cpu()
    try:
        outcomes = asyncio.run(launch.run_all([spec], 1, launch.make_display(1), on_port=attach))
    except (asyncio.CancelledError, KeyboardInterrupt):
        print("bench profile: interrupted; the mission was stopped", file=sys.stderr)
        return 130
    outcome = outcomes[0]
    tree_cpu = _children_cpu() - tree_before
    s = outcome.summary
    sim_seconds = float(s.get("sim_seconds", 0.0) or 0.0)
    profile: dict[str, Any] = {
        "command": sys.argv,
        "mission": {
            "robots": args.robots, "duration": args.duration, "seed": args.seed, "camera": args.camera,
            "strategy": args.strategy, "speed": args.speed, "up_args": extra, "argv": spec.argv(outcome.port),
            "out": str(spec.out),
        },
        "git": git_state(),
        "machine": {
            "cores": os.cpu_count(), "load_before": [round(x, 2) for x in load_before],
            "load_after": [round(x, 2) for x in os.getloadavg()],
        },
        "run": {
            "ok": outcome.ok, "returncode": outcome.returncode, "real_time_factor": s.get("real_time_factor"),
            "sim_seconds": s.get("sim_seconds"), "wall_seconds": s.get("wall_seconds"), "score": s.get("score"),
            "startup_seconds": s.get("startup_seconds"), "total_wall_seconds": round(outcome.wall, 3),
            "restarts": s.get("restarts"),
        },
        **figures(profiler.measurement(), sim_seconds, outcome.wall, tree_cpu, namespace),
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }  # fmt: skip
    (out / "profile.json").write_text(json.dumps(profile, indent=2) + "\n", encoding="utf-8")
    (out / "profile.md").write_text(markdown(profile), encoding="utf-8")
    print()
    print(text(profile))
    print(f"\nprofile.json {out / 'profile.json'}\nprofile.md   {out / 'profile.md'}\nmission      {spec.out}")
    if not outcome.ok:
        print(f"bench profile: {launch.describe(outcome)}", file=sys.stderr)
    return 0 if outcome.ok else 1
