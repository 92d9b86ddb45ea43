"""A mission's output folder: the check that it can be written, the removal of what a previous run
left in it, and summary.json's contents. `auro up`, `auro chaos` and the benchmarks all use these,
so they live apart from the command line that registers those commands."""

from __future__ import annotations

import argparse
import shutil
import signal
import time
import uuid
from pathlib import Path
from typing import Any

from bus_schema import world
from deploy import referee, sched
from deploy.progress import MissionMonitor
from deploy.provenance import git_state
from deploy.runner import RunResult

# What a previous run left in OUT; removed before a new run so results never mix.
RUN_OUTPUTS = ("log.csv", "recording.rrd", "summary.json", "referee.json", "truth.jsonl", "bus.mcap")
RUN_DIRS = ("logs",)
EXIT_ON_SIGNAL = {"interrupted": 128 + signal.SIGINT, "terminated": 128 + signal.SIGTERM}  # shell convention


def writable_dir_problem(path: Path) -> str | None:
    """Why `path` cannot serve as an output folder, or None. Creates it when missing."""
    if path.exists() and not path.is_dir():
        return f"{path} exists and is not a folder"
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".auro-write-test-{uuid.uuid4().hex[:8]}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        return f"{path} cannot be written: {exc.strerror or exc}"
    return None


def clean_outputs(out: Path) -> None:
    """Remove what a previous run wrote into `out`, so results never mix."""
    for name in RUN_OUTPUTS:
        (out / name).unlink(missing_ok=True)
    for name in RUN_DIRS:
        if (out / name).is_dir():
            shutil.rmtree(out / name)


def _or_default(value: float | None, default: float) -> float:
    """A simulator flag's value as the simulator ran with it: `value`, or its default when not given."""
    return default if value is None else value


def build_summary(
    args: argparse.Namespace, result: RunResult, monitor: MissionMonitor, missing: list[str], out: Path
) -> dict[str, Any]:
    """summary.json of a run of `auro up` (or `auro chaos`) with `args`, written into `out`."""
    sim_seconds = monitor.sim_time
    wall = result.mission_wall
    return {
        "robots": args.robots,
        "seed": args.seed,
        "duration": args.duration,
        "speed": args.speed,
        "strategy": args.strategy,
        "camera": args.camera,
        "obstacles": not args.no_obstacles,
        "odom_noise": args.odom_noise,
        # The simulator's robot dynamics as they ran: the flag's value, or the simulator's default.
        "wheel_accel": _or_default(getattr(args, "wheel_accel", None), world.DEFAULT_WHEEL_ACCELERATION),
        "lidar_noise": _or_default(getattr(args, "lidar_noise", None), world.DEFAULT_LIDAR_NOISE),
        "lockstep": args.lockstep,
        "compose": getattr(args, "compose", False),
        "sched": sched.current(),  # the policy the mission ran under (`auro up --sched`)
        "sim_seconds": round(sim_seconds, 4),
        "wall_seconds": round(wall, 3),
        "real_time_factor": round(sim_seconds / wall, 4) if wall > 0 else 0.0,
        # From the first to the last clock tick: excludes the simulator's own start-up.
        "ticking_real_time_factor": round(monitor.real_time_factor(), 4),
        "startup_seconds": round((result.sim_started or result.ended) - result.started, 3),
        "total_wall_seconds": round(result.ended - result.started, 3),
        "score": monitor.score,
        "items": monitor.items(),
        "restarts": result.restarts,
        "exit_reason": result.reason,
        "exit_detail": result.detail,
        "exit_code": EXIT_ON_SIGNAL.get(result.reason, result.exit_code),  # auro up's own exit status (130 on ^C)
        "simulator_exit_code": result.sim_returncode,
        "missing_processes": missing,
        "port": args.port,
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "git": git_state(),
        # The simulator's referee (its last atomic write of OUT/referee.json); None when it wrote none.
        "referee": referee.load_block(out),
        "outputs": {name: str(out / name) for name in RUN_OUTPUTS} | {"logs": str(out / "logs")},
    }
