"""`auro bench speed-check`: one mission (same robots, seed, strategy) at a finite speed and at
--speed max, printing both scores, the sim time of every delivery (from log.csv) and of every FSM
transition (recorded from `{robot}/state` while the run goes), and where the runs first differ.

The pure parts (deliveries from a log.csv, alignment of two event lists) are unit-tested; the
command launches the real `auro up`, one mission at a time.
"""

# ruff: noqa: T201  (a benchmark's figures are its printed output)

from __future__ import annotations

import argparse
import asyncio
import csv
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from bus_schema.world import DEFAULT_STRATEGY
from deploy import argtypes as a
from deploy import procfile
from deploy.bench import launch, probe
from deploy.bench.launch import MissionSpec, PortPool
from deploy.outputs import writable_dir_problem
from deploy.strategies import installed_strategies as available_strategies

COLOURS = ("red", "green", "blue")
LONG_MISSION = 120.0  # [sim s] above this the default finite speed is 4, not 1 (wall time)


@dataclass(frozen=True)
class Delivery:
    stamp: float  # [sim s] of the first log row showing it
    colour: str
    value: int
    total: int  # score after it


def deliveries(log_csv: Path) -> list[Delivery]:
    """Every delivery in an `auro up` log.csv: the rows where a colour's count grows."""
    out: list[Delivery] = []
    previous = dict.fromkeys(COLOURS, 0)
    values = dict.fromkeys(COLOURS, 0)
    with log_csv.open(newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            try:
                counts = {c: int(row[f"{c}_count"]) for c in COLOURS}
                vals = {c: int(row[f"{c}_value"]) for c in COLOURS}
                stamp, total = float(row["sim_time"]), int(row["total_value"])
            except (KeyError, TypeError, ValueError):
                continue
            for c in COLOURS:
                for _ in range(max(0, counts[c] - previous[c])):
                    step = (vals[c] - values[c]) // max(1, counts[c] - previous[c])
                    out.append(Delivery(stamp, c.upper(), step, total))
            previous, values = counts, vals
    return out


def load_transitions(path: Path) -> list[probe.TransitionRecord]:
    if not path.exists():
        return []
    records = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            records.append(probe.TransitionRecord(**json.loads(line)))
        except (json.JSONDecodeError, TypeError):
            continue
    return sorted(records, key=lambda r: (r.stamp, r.robot))


@dataclass(frozen=True)
class Divergence:
    index: int | None  # first event that differs (None: all the same within tolerance)
    stamp_a: float | None
    stamp_b: float | None
    detail: str
    max_shift: float  # [sim s] largest timing difference among the matching events before it


def first_divergence(a: Sequence[tuple[float, str]], b: Sequence[tuple[float, str]], tolerance: float) -> Divergence:
    """Align two event lists (sim stamp, label) by position: the first position whose labels
    differ or whose stamps differ by more than `tolerance` [s], or where one list ends early."""
    shift = 0.0
    for i, ((ta, la), (tb, lb)) in enumerate(zip(a, b, strict=False)):
        if la != lb:
            return Divergence(i, ta, tb, f"{la} at {ta:.2f} s vs {lb} at {tb:.2f} s", shift)
        if abs(ta - tb) > tolerance:
            return Divergence(i, ta, tb, f"{la} at {ta:.2f} s vs {tb:.2f} s", shift)
        shift = max(shift, abs(ta - tb))
    if len(a) != len(b):
        n = min(len(a), len(b))
        longer = a if len(a) > len(b) else b
        return Divergence(
            n, None, None, f"one run has {abs(len(a) - len(b))} more event(s), from {longer[n][1]} at {longer[n][0]:.2f} s", shift
        )
    return Divergence(None, None, None, "identical sequence", shift)


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "speed-check",
        help="the same mission at a finite speed and at max: scores, delivery and FSM timings side by side",
        description="Run one mission at --slow-speed and at --speed max and compare outcomes and event timings.",
    )
    p.add_argument("--duration", type=a.positive_seconds, default=120.0, help="sim seconds (default %(default)g)")
    p.add_argument("--seed", type=int, default=0, help="item placement seed (default %(default)s)")
    p.add_argument("--robots", type=a.count(1, 3), default=1, help="fleet size (default %(default)s)")
    p.add_argument("--strategy", default=DEFAULT_STRATEGY, help="controller strategy (default %(default)s, as auro up)")
    p.add_argument(
        "--slow-speed", type=a.finite_speed, default=None,
        help=f"the finite speed (default 1, or 4 when --duration exceeds {LONG_MISSION:g} s)",
    )  # fmt: skip
    p.add_argument("--repeats", type=a.count(1, 20), default=1, help="how many --speed max runs (default %(default)s)")
    p.add_argument("--tolerance", type=a.positive_seconds, default=0.5, help="event timings closer than this match [s]")
    p.add_argument(
        "--sim-lag", type=a.non_negative, default=None,
        help="run the simulator with this pacing lag [sim s] (default: its own, 0.05; 0 is exact lock step)",
    )  # fmt: skip
    p.add_argument("--out", type=Path, default=Path("out/speed-check"), help="output folder (default %(default)s)")
    p.set_defaults(func=cmd_speed_check, subparser=p)


def procfile_with_lag(source: Path, lag: float) -> str:
    """`source`'s text with `--lag LAG` appended to the simulator entry (the pacing bound)."""
    lines = [
        f"{line} --lag {lag:g}" if line.startswith("simulator:") else line
        for line in source.read_text(encoding="utf-8").splitlines()
    ]
    return "\n".join(lines) + "\n"


async def _run(specs: Sequence[MissionSpec]) -> list[launch.Outcome]:
    ports = PortPool()
    outcomes = []
    for spec in specs:
        print(f"{time.strftime('%H:%M:%S')} {spec.name}: --speed {spec.speed} ...", flush=True)

        async def watch(s: MissionSpec, port: int) -> None:
            await probe.record_transitions(port, s.out / "transitions.jsonl")

        outcome = await launch.run_mission(spec, ports, on_port=watch)
        print(f"  {launch.describe(outcome)}", flush=True)
        outcomes.append(outcome)
    return outcomes


def _events(run: Path) -> tuple[list[Delivery], list[probe.TransitionRecord]]:
    log_csv = run / "log.csv"
    return (deliveries(log_csv) if log_csv.exists() else []), load_transitions(run / "transitions.jsonl")


def _fmt(x: float | None) -> str:
    return f"{x:8.2f}" if x is not None and math.isfinite(x) else f"{'-':>8}"


def cmd_speed_check(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    if args.strategy not in available_strategies():
        parser.error(
            f"--strategy: {args.strategy!r} is not an installed strategy; installed: {', '.join(available_strategies())}"
        )
    problem = writable_dir_problem(args.out.expanduser())
    if problem:
        parser.error(f"--out: {problem}")
    out = args.out.expanduser().resolve()
    slow = args.slow_speed or ("1" if args.duration <= LONG_MISSION else "4")
    names = [f"speed{slow}"] + [f"max{i + 1}" for i in range(args.repeats)]
    speeds = [slow] + ["max"] * args.repeats
    extra: tuple[str, ...] = ()
    if args.sim_lag is not None:
        out.mkdir(parents=True, exist_ok=True)
        custom = out / "Procfile"
        custom.write_text(procfile_with_lag(procfile.DEFAULT_PROCFILE, args.sim_lag), encoding="utf-8")
        extra = ("--procfile", str(custom))
    specs = [
        MissionSpec(n, out / "runs" / n, args.robots, args.seed, args.duration, args.strategy, s, extra=extra)
        for n, s in zip(names, speeds, strict=True)
    ]
    print(
        f"speed-check: {args.robots} robot(s), seed {args.seed}, {args.duration:g} sim s, strategy {args.strategy}: "
        f"--speed {slow} vs max x{args.repeats}" + (f", simulator --lag {args.sim_lag:g}" if args.sim_lag is not None else "")
    )
    try:
        outcomes = asyncio.run(_run(specs))
    except asyncio.CancelledError:
        print("speed-check: interrupted", file=sys.stderr)
        return 130

    ref_deliveries, ref_transitions = _events(specs[0].out)
    report: dict[str, Any] = {"slow_speed": slow, "runs": []}
    print(f"\n{'run':<10} {'speed':>6} {'score':>6} {'RTF':>7} {'deliveries':>10} {'transitions':>11}")
    events = {}
    for spec, outcome in zip(specs, outcomes, strict=True):
        d, t = _events(spec.out)
        events[spec.name] = (d, t)
        s = outcome.summary
        score, rtf = s.get("score", "-"), s.get("real_time_factor", "-")
        print(f"{spec.name:<10} {spec.speed:>6} {score!s:>6} {rtf!s:>7} {len(d):>10} {len(t):>11}")
        report["runs"].append({
            "name": spec.name, "speed": spec.speed, "ok": outcome.ok, "score": s.get("score"),
            "real_time_factor": s.get("real_time_factor"),
            "deliveries": [asdict(x) for x in d], "transitions": [asdict(x) for x in t],
        })  # fmt: skip

    print(f"\ndeliveries (sim time [s], colour): {specs[0].name} vs each max run")
    width = max((len(v[0]) for v in events.values()), default=0)
    header = f"{'#':>3} " + " ".join(f"{n:>16}" for n in names)
    print(header)
    for i in range(width):
        cells = []
        for n in names:
            d = events[n][0]
            cells.append(f"{d[i].stamp:8.1f} {d[i].colour:<7}" if i < len(d) else f"{'-':>16}")
        print(f"{i + 1:>3} " + " ".join(cells))

    print(f"\nFSM transitions (sim time [s]) up to the first difference, tolerance {args.tolerance:g} s")
    ref_t = [(r.stamp, f"{r.robot}:{r.previous}->{r.state}") for r in ref_transitions]
    ref_d = [(x.stamp, x.colour) for x in ref_deliveries]
    verdicts = []
    for n in names[1:]:
        d, t = events[n]
        dd = first_divergence(ref_d, [(x.stamp, x.colour) for x in d], args.tolerance)
        tt = first_divergence(ref_t, [(r.stamp, f"{r.robot}:{r.previous}->{r.state}") for r in t], args.tolerance)
        verdicts.append({"run": n, "deliveries": asdict(dd), "transitions": asdict(tt)})
        upto = len(ref_t) if tt.index is None else min(len(ref_t), tt.index + 3)
        print(f"-- {specs[0].name} vs {n}: transitions {tt.detail}" + (f" (#{tt.index + 1})" if tt.index is not None else ""))
        for i in range(upto):
            other = t[i] if i < len(t) else None
            mark = "  <-- differs" if tt.index is not None and i == tt.index else ""
            label = ref_t[i][1]
            other_label = f"{other.robot}:{other.previous}->{other.state}" if other else "-"
            same = "" if other_label == label else f"  vs {other_label}"
            print(f"  {i + 1:>3} {_fmt(ref_t[i][0])} {_fmt(other.stamp if other else None)}  {label}{same}{mark}")
        print(f"   deliveries: {dd.detail}; largest timing shift before it {dd.max_shift:.2f} s")
    report["verdicts"] = verdicts
    (out / "speed_check.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    print(f"\nspeed_check.json {out / 'speed_check.json'}")
    return 0 if all(o.ok for o in outcomes) else 1
