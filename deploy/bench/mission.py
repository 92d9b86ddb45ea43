"""`auro bench mission`: every (strategy, fleet size, run) on paired seeds, then the table and the
report's score-vs-time figure; `auro bench report DIR` rebuilds both from the run folders."""

# ruff: noqa: T201  (a command's results are its printed output, as in deploy/cli.py)

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bus_schema.world import DEFAULT_STRATEGY
from deploy import argtypes as a
from deploy.bench import launch, plot, results
from deploy.bench.launch import MissionSpec
from deploy.bench.results import ORACLE, run_name
from deploy.outputs import writable_dir_problem
from deploy.provenance import git_state
from deploy.strategies import installed_strategies as available_strategies

log = logging.getLogger("auro.bench")

DEFAULT_SEED_BASE = 100


def default_seeds(runs: int, base: int = DEFAULT_SEED_BASE) -> list[int]:
    """The seeds of `runs` runs: base, base + 1, ... The same list serves every strategy and
    fleet size, so every comparison is paired on identical item layouts."""
    return [base + i for i in range(runs)]


def resolve_seeds(runs: int | None, seeds: list[int] | None) -> list[int]:
    """The seed list from --runs / --seeds; raises ValueError when they disagree."""
    if seeds is None:
        return default_seeds(runs if runs is not None else 5)
    if runs is not None and runs != len(seeds):
        raise ValueError(f"--runs {runs} but --seeds lists {len(seeds)} seed(s); give one seed per run or drop --runs")
    return seeds


def plan(
    strategies: Sequence[str],
    robots: Sequence[int],
    seeds: Sequence[int],
    duration: float,
    out: Path,
    *,
    speed: str = "max",
    camera: str = "fast",
    lockstep: bool = False,
    compose: bool = False,
) -> list[MissionSpec]:
    """Every configuration's missions, the slowest first (more robots) so parallel jobs finish
    together; each under OUT/runs/<strategy>-r<N>-s<seed>/. With `lockstep`, every mission runs
    `auro up --lockstep`: exact and repeatable, whatever the machine's load; with `compose`, `auro up
    --compose` (the same services in fewer processes: in the lock step, the same log.csv, sooner)."""
    extra = (("--lockstep",) if lockstep else ()) + (("--compose",) if compose else ())
    return [
        MissionSpec(run_name(s, n, seed), out / "runs" / run_name(s, n, seed), n, seed, duration, s, speed, camera, extra)
        for n in sorted(robots, reverse=True)
        for seed in seeds
        for s in strategies
    ]


def reusable(spec: MissionSpec, git: dict[str, Any]) -> bool:
    """A completed run of exactly this configuration, made by this code, already sits in the
    spec's folder. `git` is the current tree's `git_state()`: a run is reused only when it was
    made at the same revision and neither its tree nor this one had uncommitted changes (a dirty
    tree's code is not named by its revision)."""
    try:
        s = json.loads((spec.out / "summary.json").read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return False
    made_by = s.get("git") or {}
    return bool(
        git.get("revision") is not None
        and git.get("dirty") is False
        and made_by.get("revision") == git["revision"]
        and made_by.get("dirty") is False
        and s.get("exit_code") == 0
        and s.get("robots") == spec.robots
        and s.get("seed") == spec.seed
        and s.get("duration") == spec.duration
        and s.get("strategy") == spec.strategy
        and s.get("speed") == spec.speed
        and s.get("camera") == spec.camera
        and bool(s.get("lockstep")) == ("--lockstep" in spec.extra)
        and bool(s.get("compose")) == ("--compose" in spec.extra)
    )


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "mission",
        help="score per strategy and fleet size over paired seeds: table.csv, table.md, score_vs_time.png",
        description="Run every (strategy, robots, run) mission on the same seeds and tabulate and plot the scores.",
    )
    p.add_argument("--robots", type=a.robot_list, default=[1, 2], help="fleet sizes, e.g. 1,2,3 (default 1,2)")
    p.add_argument("--runs", type=a.count(1, 1000), default=None, help="runs per configuration (default 5, or one per --seeds)")
    p.add_argument("--seeds", type=a.seed_list, default=None, help=f"explicit seeds (default {DEFAULT_SEED_BASE}, 101, ...)")
    p.add_argument("--duration", type=a.positive_seconds, default=300.0, help="mission length [sim s] (default %(default)g)")
    p.add_argument("--strategy", type=a.word_list, default=[DEFAULT_STRATEGY],
                   help=f"strategies, e.g. seed,fleet,oracle (default {DEFAULT_STRATEGY}, as auro up)")
    p.add_argument("--jobs", type=a.count(1, 64), default=1, help="missions at once (default %(default)s)")
    p.add_argument("--speed", type=a.speed, default="max", help="target real-time factor, or max (default %(default)s)")
    p.add_argument("--camera", choices=a.CAMERAS, default="fast", help="camera mode (default %(default)s)")
    p.add_argument("--lockstep", action="store_true",
                   help="run every mission in the exact lock step (auro up --lockstep): the same scores on a busy machine")
    p.add_argument("--compose", action="store_true",
                   help="run every mission composed (auro up --compose): fewer processes, the same services")
    p.add_argument("--out", type=Path, default=Path("out/bench"), help="output folder (default %(default)s)")
    p.add_argument("--resume", action="store_true", help="keep completed runs of the same configuration found in OUT/runs")
    p.add_argument("--dry-run", action="store_true", help="print the missions that would run, run nothing")
    p.set_defaults(func=cmd_mission, subparser=p)

    r = sub.add_parser("report", help="rebuild table.csv, table.md and score_vs_time.png from OUT/runs")
    r.add_argument("out", type=Path, help="a bench mission output folder")
    r.set_defaults(func=cmd_report, subparser=r)


def _check(args: argparse.Namespace, parser: argparse.ArgumentParser) -> list[int]:
    installed = available_strategies()
    for name in args.strategy:
        if name not in installed:
            parser.error(f"--strategy: {name!r} is not an installed strategy; installed: {', '.join(installed)}")
    try:
        seeds = resolve_seeds(args.runs, args.seeds)
    except ValueError as exc:
        parser.error(str(exc))
    cores = os.cpu_count() or 1
    if args.jobs > 2 * cores:
        parser.error(f"--jobs {args.jobs}: more than twice the {cores} core(s); missions would only slow each other down")
    problem = writable_dir_problem(args.out.expanduser())
    if problem:
        parser.error(f"--out: {problem}")
    return seeds


def summarise(out: Path, specs: Sequence[MissionSpec], duration: float | None) -> tuple[list[results.Row], list[str]]:
    """Aggregate the planned run folders (others in OUT/runs are ignored); write the tables and the figure."""
    runs: list[results.Run] = []
    problems: list[str] = []
    for spec in specs:
        try:
            runs.append(results.load_run(spec.out))
        except results.RunError as exc:
            problems.append(str(exc))
    rows = results.aggregate(runs)
    results.write_tables(rows, out, duration)
    plot.score_vs_time(runs, rows, out / "score_vs_time.png")
    return rows, problems


def cmd_mission(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    seeds = _check(args, parser)
    out = args.out.expanduser().resolve()
    specs = plan(args.strategy, args.robots, seeds, args.duration, out, speed=args.speed, camera=args.camera,
                 lockstep=args.lockstep, compose=args.compose)  # fmt: skip
    if ORACLE in args.strategy:
        print("WARNING: strategy 'oracle' reads ground truth (sim/truth): a benchmark bound, not robot logic", file=sys.stderr)
    git = git_state()
    todo = [s for s in specs if not (args.resume and reusable(s, git))]
    print(
        f"bench mission: {len(specs)} mission(s) = {len(args.strategy)} strategy(ies) x {len(args.robots)} fleet size(s) x "
        f"{len(seeds)} seed(s) {seeds}, {args.duration:g} sim s each{' in lock step' if args.lockstep else ''}"
        f"{', composed' if args.compose else ''}, "
        f"{args.jobs} at once -> {out}"
        + (f"; {len(specs) - len(todo)} reused" if len(todo) < len(specs) else "")
    )
    if args.resume and git.get("dirty") is not False:
        print("bench mission: --resume reuses no run: this tree has uncommitted changes (or git cannot tell)", file=sys.stderr)
    if args.dry_run:
        for spec in todo:
            print(" ".join(spec.argv(0)).replace("--port 0", "--port <free>"))
        return 0
    started = time.monotonic()
    try:
        outcomes = asyncio.run(launch.run_all(todo, args.jobs, launch.make_display(len(todo))))
    except asyncio.CancelledError:
        print("bench mission: interrupted; every mission it started was stopped", file=sys.stderr)
        return 130
    wall = time.monotonic() - started
    rows, problems = summarise(out, specs, args.duration)
    meta = {
        "command": sys.argv,
        "strategies": args.strategy,
        "robots": args.robots,
        "seeds": seeds,
        "duration": args.duration,
        "jobs": args.jobs,
        "speed": args.speed,
        "camera": args.camera,
        "lockstep": args.lockstep,
        "compose": args.compose,
        "wall_seconds": round(wall, 1),
        "missions_run": len(todo),
        "failed": [o.spec.name for o in outcomes if not o.ok],
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "git": git,
    }
    (out / "bench.json").write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
    print((out / "table.md").read_text(encoding="utf-8"))
    for problem in problems:
        print(f"not aggregated: {problem}", file=sys.stderr)
    print(f"{len(todo)} mission(s) in {wall:.0f} s wall")
    print(f"table  {out / 'table.md'}  {out / 'table.csv'}\nfigure {out / 'score_vs_time.png'}")
    failed = [o for o in outcomes if not o.ok]
    violated = referee_problems(rows)
    for problem in violated:
        print(f"bench mission: {problem}", file=sys.stderr)
    return 1 if failed or violated or not rows else 0


def referee_problems(rows: Sequence[results.Row]) -> list[str]:
    """One line per configuration whose runs broke the arena's rules: a benchmark with any
    violation fails, its figures are not those of the rules' world."""
    return [
        f"the referee saw {row.violations} rule violation(s) in {row.strategy} x {row.robots} robot(s); "
        "re-check a run with `auro referee OUT/runs/<run>`"
        for row in rows
        if row.violations
    ]


def cmd_report(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    out = args.out.expanduser().resolve()
    runs, problems = results.load_runs(out / "runs")
    if not runs:
        where = out / "runs"
        if not where.is_dir():
            found = "is missing"
        elif problems:
            found = f"holds no readable run ({'; '.join(problems[:3])})"
        else:
            found = "is empty"
        parser.error(
            f"OUT: no readable run folders under {where}: it {found}. `auro bench report` rebuilds the table of a "
            f"benchmark; run one first, e.g. `auro bench mission --runs 2 --duration 60 --out {args.out}`"
        )
    rows = results.aggregate(runs)
    durations = {r.duration for r in runs}
    results.write_tables(rows, out, durations.pop() if len(durations) == 1 else None)
    plot.score_vs_time(runs, rows, out / "score_vs_time.png")
    for problem in problems:
        print(f"not aggregated: {problem}", file=sys.stderr)
    print((out / "table.md").read_text(encoding="utf-8"))
    print(f"figure {out / 'score_vs_time.png'}")
    return 0
