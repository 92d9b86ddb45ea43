"""`auro bench speed`: the full system's real-time factor per fleet size and camera mode (one
mission at a time at --speed max, so missions do not share the cores), and the bus under a
mission's load: pub/sub throughput and query round trip measured on a bare router and again
on the router of a running mission (the largest fleet, first camera mode), with their ratios.
"""

# ruff: noqa: T201  (a benchmark's figures are its printed output)

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from bus_schema.world import DEFAULT_STRATEGY
from deploy import argtypes as a
from deploy.bench import launch, probe
from deploy.bench.launch import MissionSpec, PortPool
from deploy.outputs import writable_dir_problem
from deploy.strategies import installed_strategies as available_strategies


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "speed",
        help="real-time factor per fleet size and camera mode; bus throughput and round trip under load",
        description="Measure the real-time factor of full missions and the bus under a mission's load: speed.json and a table.",
    )
    p.add_argument("--robots", type=a.robot_list, default=[1, 2, 3], help="fleet sizes (default 1,2,3)")
    p.add_argument("--camera", type=a.camera_list, default=["fast", "render"], help="camera modes (default fast,render)")
    p.add_argument("--duration", type=a.positive_seconds, default=60.0, help="sim seconds per mission (default %(default)g)")
    p.add_argument("--seed", type=int, default=100, help="item placement seed (default %(default)s)")
    p.add_argument("--strategy", default=DEFAULT_STRATEGY, help="controller strategy (default %(default)s, as auro up)")
    p.add_argument("--no-probe", action="store_true", help="skip the bus measurements")
    p.add_argument("--out", type=Path, default=Path("out/speed"), help="output folder (default %(default)s)")
    p.set_defaults(func=cmd_speed, subparser=p)


def rtf_table(missions: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Each mission's RTF relative to the 1-robot fast-camera mission (or the first one)."""
    base = next((m for m in missions if m["robots"] == 1 and m["camera"] == "fast" and m["ok"]), None)
    base = base or next((m for m in missions if m["ok"]), None)
    for m in missions:
        m["rtf_vs_base"] = round(m["rtf"] / base["rtf"], 3) if base and base["rtf"] and m["ok"] else None
    return missions


def _line(m: dict[str, Any]) -> str:
    ratio = f"{m['rtf_vs_base']:.2f}" if m["rtf_vs_base"] is not None else "-"
    status = "" if m["ok"] else "  FAILED"
    return (
        f"{m['robots']:>6} {m['camera']:>7} {m['rtf']:>7.2f} {ratio:>10} {m['sim_seconds']:>8.1f} {m['wall_seconds']:>8.1f} "
        f"{m['startup_seconds']:>8.1f} {m['score']:>6}{status}"
    )


def _bus_lines(idle: dict[str, Any], loaded: dict[str, Any]) -> list[str]:
    out = [f"{'':<22} {'idle router':>14} {'during mission':>16} {'loaded/idle':>12}"]
    for name, unit in (("odometry", "msg/s"), ("scan", "msg/s")):
        i, m = idle[name]["receive_rate"], loaded[name]["receive_rate"]
        out.append(f"{name + ' ' + unit:<22} {i:>14.0f} {m:>16.0f} {m / i if i else float('nan'):>12.2f}")
    for stat in ("p50_ms", "p99_ms"):
        i, m = idle["echo"][stat], loaded["echo"][stat]
        out.append(f"{'query ' + stat:<22} {i:>14.3f} {m:>16.3f} {m / i if i else float('nan'):>12.2f}")
    ia = loaded.get("item_assessment")
    if ia:
        out.append(f"{'item_assessment p50_ms':<22} {'-':>14} {ia['p50_ms']:>16.3f}   (the mission's own service)")
        out.append(f"{'item_assessment p99_ms':<22} {'-':>14} {ia['p99_ms']:>16.3f}")
    return out


async def _run(args: argparse.Namespace, out: Path) -> dict[str, Any]:
    missions: list[dict[str, Any]] = []
    ports = PortPool()
    for camera in args.camera:
        for robots in args.robots:
            name = f"{camera}-r{robots}"
            spec = MissionSpec(name, out / "runs" / name, robots, args.seed, args.duration, args.strategy, "max", camera)
            print(f"{time.strftime('%H:%M:%S')} mission {name} ...", flush=True)
            outcome = await launch.run_mission(spec, ports)
            s = outcome.summary
            missions.append({
                "robots": robots, "camera": camera, "ok": outcome.ok, "rtf": float(s.get("real_time_factor", 0.0) or 0.0),
                "sim_seconds": float(s.get("sim_seconds", 0.0) or 0.0), "wall_seconds": float(s.get("wall_seconds", 0.0) or 0.0),
                "startup_seconds": float(s.get("startup_seconds", 0.0) or 0.0), "score": int(s.get("score", 0) or 0),
            })  # fmt: skip
    result: dict[str, Any] = {"missions": rtf_table(missions)}
    if not args.no_probe:
        sizes = probe.ProbeSizes()
        print(f"{time.strftime('%H:%M:%S')} bus on an idle router ...", flush=True)
        idle = await probe.measure_idle(sizes, ports.take())
        robots, camera = max(args.robots), args.camera[0]
        name = f"probe-{camera}-r{robots}"
        spec = MissionSpec(name, out / "runs" / name, robots, args.seed, max(args.duration, 60.0), args.strategy, "max", camera)
        figures: list[probe.BusFigures] = []

        async def attach(_spec: MissionSpec, port: int) -> None:
            figures.append(await probe.measure_bus(port, sizes, mission=True))

        print(f"{time.strftime('%H:%M:%S')} bus during mission {name} ...", flush=True)
        outcome = await launch.run_mission(spec, ports, on_port=attach)
        result["bus"] = {
            "idle": idle.as_dict(),
            "loaded": figures[0].as_dict() if figures else None,
            "loaded_mission": {
                "robots": robots,
                "camera": camera,
                "ok": outcome.ok,
                "rtf_with_probe": outcome.summary.get("real_time_factor"),
            },
            "sizes": {"odometry": sizes.odometry, "scans": sizes.scans, "queries": sizes.queries},
        }
    return result


def cmd_speed(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    if args.strategy not in available_strategies():
        parser.error(
            f"--strategy: {args.strategy!r} is not an installed strategy; installed: {', '.join(available_strategies())}"
        )
    problem = writable_dir_problem(args.out.expanduser())
    if problem:
        parser.error(f"--out: {problem}")
    out = args.out.expanduser().resolve()
    load_before = os.getloadavg()
    started = time.monotonic()
    try:
        result = asyncio.run(_run(args, out))
    except (asyncio.CancelledError, KeyboardInterrupt):
        print("bench speed: interrupted", file=sys.stderr)
        return 130
    result["machine"] = {
        "cores": os.cpu_count(),
        "load_before": [round(x, 2) for x in load_before],
        "load_after": [round(x, 2) for x in os.getloadavg()],
    }
    result["duration"] = args.duration
    result["seed"] = args.seed
    result["wall_seconds"] = round(time.monotonic() - started, 1)
    (out / "speed.json").write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")

    print(f"\nreal-time factor at --speed max, {args.duration:g} sim s, seed {args.seed} (one mission at a time)")
    print(f"{'robots':>6} {'camera':>7} {'RTF':>7} {'vs 1R fast':>10} {'sim [s]':>8} {'wall [s]':>8} {'startup':>8} {'score':>6}")
    for m in result["missions"]:
        print(_line(m))
    bus = result.get("bus")
    if bus and bus.get("loaded"):
        lm = bus["loaded_mission"]
        during = f"a {lm['robots']}-robot {lm['camera']} mission (its RTF with the probe: {lm['rtf_with_probe']})"
        print(f"\nbus through the router: idle vs during {during}")
        for line in _bus_lines(bus["idle"], bus["loaded"]):
            print(line)
    m = result["machine"]
    print(f"\nmachine: {m['cores']} cores, load average {m['load_before'][0]} before, {m['load_after'][0]} after")
    print(f"speed.json {out / 'speed.json'}  ({result['wall_seconds']:.0f} s wall)")
    return 0 if all(x["ok"] for x in result["missions"]) else 1
