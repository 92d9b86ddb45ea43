"""The `auro` command line: `auro up` runs a mission, `auro estop on|off`, `auro map DIR`.

Each subcommand registers itself through a `register(subparsers)` function listed in
`COMMANDS`, so further subcommands (bench, chaos) plug in the same way.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import logging
import os
import signal
import sys
import uuid
from collections.abc import Callable
from pathlib import Path

import zenoh
from rich.console import Console
from rich.logging import RichHandler

from bus_schema import keys
from bus_schema.bus import Bus
from bus_schema.messages import Clock, EStop, EStopState
from bus_schema.world import occupancy_grid, robot_ids
from bus_schema.zconfig import DEFAULT_PORT, env_namespace, mission_client
from bus_schema.zconfig import port as _port
from deploy import bag, bagger, compose, hosts, introspect, procfile, referee, replay, sched, up_args
from deploy import params as params_file
from deploy.argtypes import positive_seconds as _positive_seconds
from deploy.argtypes import word
from deploy.outputs import EXIT_ON_SIGNAL, build_summary, clean_outputs, writable_dir_problem
from deploy.progress import MissionMonitor, PlainDisplay, RichDisplay, show, watch_commands
from deploy.runner import SIMULATOR, Runner, RunnerConfig, RunResult, port_free, port_listening
from deploy.strategies import installed_strategies
from services.recorder import view as live_view

log = logging.getLogger("auro.cli")


Command = Callable[[argparse.Namespace, argparse.ArgumentParser], int]


# --- auro up -----------------------------------------------------------------------------


def _register_up(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "up",
        help="run a mission: router, services, simulator; writes log.csv, recording.rrd, summary.json",
        description="Run a mission: the zenoh router, every service of the Procfile, then the simulator.",
    )
    up_args.add_arguments(p)
    p.set_defaults(func=cmd_up, subparser=p)


def _params(args: argparse.Namespace, out: Path) -> dict[str, str]:
    extra = [f"--odom-noise {args.odom_noise:g}"] if args.odom_noise is not None else []
    # The robot's dynamics go on only when given, so that otherwise the simulator's defaults hold.
    dynamics = (("--wheel-accel", getattr(args, "wheel_accel", None)), ("--lidar-noise", getattr(args, "lidar_noise", None)))
    extra += [f"{flag} {value:g}" for flag, value in dynamics if value is not None]
    if getattr(args, "lockstep", False):
        extra.append("--lag 0")
    sim_extra = " ".join(extra)
    return {
        "robots": str(args.robots),
        "seed": str(args.seed),
        "duration": f"{args.duration:g}",
        "speed": args.speed,
        "camera": args.camera,
        "strategy": args.strategy,
        "out": str(out),
        "obstacles_flag": "--no-obstacles" if args.no_obstacles else "",
        "sim_extra": sim_extra,
    }


def _with_live_view(specs: list[procfile.ProcSpec]) -> str:
    """Give the recorder free loopback ports for its gRPC server and web viewer; the URL to open."""
    grpc_port = web_port = live_view.free_port()
    while web_port == grpc_port:
        web_port = live_view.free_port()
    recorders = [i for i, spec in enumerate(specs) if spec.name == "recorder"]
    if not recorders:
        raise procfile.ProcfileError("--view needs a 'recorder' entry (it serves the live view)")
    flags = ("--grpc-port", str(grpc_port), "--web-port", str(web_port))
    for i in recorders:
        specs[i] = dataclasses.replace(specs[i], argv=(*specs[i].argv, *flags))
    return live_view.viewer_url(web_port, grpc_port)


def _setup_cli_logging(console: Console | None, logfile: Path) -> None:
    root = logging.getLogger()
    root.handlers.clear()
    root.setLevel(logging.INFO)
    screen: logging.Handler
    if console is not None:
        screen = RichHandler(console=console, show_path=False, markup=False, log_time_format="%H:%M:%S")
    else:
        screen = logging.StreamHandler(sys.stderr)
        screen.setFormatter(logging.Formatter("%(asctime)s %(levelname)-7s %(message)s", "%H:%M:%S"))
    screen.setLevel(logging.INFO)
    logfile.parent.mkdir(parents=True, exist_ok=True)
    file_handler = logging.FileHandler(logfile, encoding="utf-8")
    file_handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)-7s service=runner logger=%(name)s | %(message)s"))
    root.addHandler(screen)
    root.addHandler(file_handler)


async def _run_mission(runner: Runner, monitor: MissionMonitor, console: Console | None) -> RunResult:
    loop = asyncio.get_running_loop()
    for sig, reason in ((signal.SIGINT, "interrupted"), (signal.SIGTERM, "terminated")):
        loop.add_signal_handler(sig, runner.request_stop, reason, f"the runner received {sig.name}")
    if console is not None:
        display = show(RichDisplay(console, monitor.duration), monitor, RichDisplay.period)
    else:
        display = show(PlainDisplay(sys.stdout), monitor, 0.5)
    shower = asyncio.create_task(display)
    try:
        return await runner.run()
    finally:
        shower.cancel()
        await asyncio.gather(shower, return_exceptions=True)
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)


def cmd_up(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    strategies = installed_strategies()
    if strategies and args.strategy not in strategies:
        parser.error(f"--strategy must be one of {', '.join(strategies)}, got {args.strategy!r}")
    if getattr(args, "host", None) != hosts.SIM_HOST and not port_free(args.port):  # a sim host's router is on --connect
        parser.error(f"--port {args.port}: 127.0.0.1:{args.port} is already in use (another `auro up` or router?)")
    try:
        entries = procfile.load(args.procfile)
    except procfile.ProcfileError as exc:
        parser.error(f"--procfile: {exc}")
    out = args.out.expanduser().resolve()
    problem = writable_dir_problem(out)
    if problem:
        parser.error(f"--out: {problem}")
    try:  # every process reads its section of OUT/params.yaml ($AURO_PARAMS)
        params_path = params_file.write_effective(out, getattr(args, "params", None))
    except params_file.ParamsError as exc:
        parser.error(f"--params {exc}")
    try:
        specs = procfile.expand(entries, _params(args, out), robot_ids(args.robots))
        if getattr(args, "bag", False):
            specs.append(bagger.spec(out))
        view_url = _with_live_view(specs) if getattr(args, "view", False) else None
    except procfile.ProcfileError as exc:
        parser.error(f"--procfile: {exc}")
    runnable, missing = procfile.split_available(specs)
    if any(s.name == SIMULATOR for s in missing):
        why = "the simulator module is not installed (python -m simulator); nothing can run the mission"
        print(f"auro up: {why}", file=sys.stderr)
        return 1
    if not any(s.name == SIMULATOR for s in runnable):
        parser.error(f"--procfile: {args.procfile} has no {SIMULATOR!r} entry")

    launch = None
    if any(getattr(args, flag, None) for flag in ("secure", "host", "connect", "secure_dir")):
        if getattr(args, "compose", False):
            parser.error("--compose: not with --secure or --host (every process keeps its own identity)")
        try:
            launch = hosts.plan(runnable, entries, robot_ids(args.robots), host=args.host, secure=args.secure,
                                connect=args.connect, port=args.port, out=out, namespace=env_namespace(),
                                secure_dir=args.secure_dir)  # fmt: skip
        except (hosts.HostError, OSError) as exc:
            parser.error(str(exc))
        if launch is not None:
            runnable = launch.specs
    if getattr(args, "compose", False):
        runnable = compose.groups(runnable, robot_ids(args.robots))

    clean_outputs(out)
    console = Console() if sys.stdout.isatty() else None
    _setup_cli_logging(console, out / "logs" / "runner.log")
    # Before anything starts: every process of the mission inherits this thread's policy.
    refused = sched.apply(getattr(args, "sched", "batch"))
    if refused:
        log.warning("--sched %s: %s; running under the policy this process has", args.sched, refused)
    for spec in missing:
        log.warning("not available yet, running without %s: module %s cannot be found", spec.name, spec.module)

    monitor = MissionMonitor(args.duration)
    config = RunnerConfig(port=args.port, out=out, namespace=env_namespace(), ready_timeout=args.ready_timeout,
                          extra_env={params_file.PARAMS_ENV: str(params_path)})  # fmt: skip
    if launch is not None:  # a secure or multi-host launch (deploy/hosts.py)
        config = dataclasses.replace(
            config, port=launch.port, simulator=launch.simulator, router_argv=launch.router_argv, router_host=launch.router_host,
            child_env=launch.child_env, bus_settings=launch.bus_settings, wait_for=launch.wait_for,
            extra_env={**config.extra_env, **launch.extra_env},
        )  # fmt: skip
    runner = Runner(runnable, config, on_bus=monitor.attach)
    log.info(
        "auro up: %d robot(s), %g sim s, seed %d, speed %s, camera %s, %d process(es) -> %s",
        args.robots, args.duration, args.seed, args.speed, args.camera, len(runnable) + 1, out,
    )  # fmt: skip
    for line in watch_commands(args.port, config.namespace, str(out)):
        log.info("%s", line)
    if view_url is not None:
        print(f"live view: open {view_url}", flush=True)
    result = asyncio.run(_run_mission(runner, monitor, console))

    summary = build_summary(args, result, monitor, [s.name for s in missing], out)
    summary_path = out / "summary.json"
    summary_path.write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")

    items = ", ".join(f"{c} {v['count']} ({v['value']})" for c, v in summary["items"].items())
    print(f"{result.reason}: {result.detail}")
    print(f"score {summary['score']}  [{items}]  sim {summary['sim_seconds']:g} s in {summary['wall_seconds']:g} s wall")
    # summary.json's real_time_factor counts the simulator's start-up; the progress line's does not.
    print(f"real-time factor {summary['real_time_factor']:g} from the simulator's start "
          f"({summary['ticking_real_time_factor']:g} from its first clock tick, as the progress line)")
    restarted = {k: v for k, v in result.restarts.items() if v}
    if restarted:
        print("restarts: " + ", ".join(f"{k} {v}" for k, v in restarted.items()))
    if summary["referee"] is not None:
        ref = summary["referee"]
        worst = ref["worst_clearance_m"]
        print(f"referee: {ref['violations']} violations, {ref['contacts']} contacts, worst clearance {worst} m")
    for name in ("log.csv", "recording.rrd", "summary.json", *(["bus.mcap"] if getattr(args, "bag", False) else [])):
        path = out / name
        print(f"{name:<14} {path}" + ("" if path.exists() else "  (not written)"))
    return EXIT_ON_SIGNAL.get(result.reason, result.exit_code)


# --- auro estop ----------------------------------------------------------------------------


def _register_estop(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("estop", help="engage or release the emergency stop of a running mission")
    p.add_argument("state", choices=("on", "off"), help="on engages, off releases")
    p.add_argument("--port", type=_port, default=DEFAULT_PORT, help="router port on 127.0.0.1 (default %(default)s)")
    p.add_argument("--source", type=word, default="cli", help="who engages it (default %(default)s)")
    p.add_argument("--timeout", type=_positive_seconds, default=ESTOP_TIMEOUT,
                   help="wall seconds to wait for the simulator's acknowledgement (default %(default)s)")
    p.set_defaults(func=cmd_estop, subparser=p)


ESTOP_TIMEOUT = 5.0  # [s] wall for the simulator's acknowledgement (and for reaching the router)
ESTOP_RESEND = 0.5  # [s] wall between repeats of a command not yet acknowledged (repeats are harmless)


class EStopFailed(Exception):
    """No simulator acknowledged the e-stop command; the message says what was missing."""


async def publish_estop(
    port: int, namespace: str, engaged: bool, source: str, timeout: float = ESTOP_TIMEOUT
) -> EStopState:
    """Publish one EStop on the bus's must-arrive path (congestion control BLOCK) and wait until
    the simulator has applied it: its latched `sim/estop` state echoes the command's id. Returns
    that state; raises EStopFailed when no router or no simulator answers within `timeout` [s].

    The command is repeated every ESTOP_RESEND until acknowledged: a fresh session's first put
    can go out before the router has told it about the simulator's subscription.
    """
    settings = mission_client(port, namespace, connect_timeout=timeout)
    loop = asyncio.get_running_loop()
    try:
        async with Bus.open(settings) as bus:
            acks = bus.reliable(keys.SIM_ESTOP, EStopState, maxsize=64, history=1)
            clock = bus.latest(keys.CLOCK, Clock)
            try:
                stamp = (await clock.first(min(0.5, timeout))).stamp
            except TimeoutError:
                stamp = 0.0  # no clock yet: no simulator, most likely; the ack tells for sure
            command = EStop(stamp=stamp, engaged=engaged, source=source, command_id=uuid.uuid4().hex[:16])
            deadline = loop.time() + timeout
            seen: EStopState | None = None
            while True:
                bus.publish(keys.ESTOP, command)
                resend = min(deadline, loop.time() + ESTOP_RESEND)
                while (left := resend - loop.time()) > 0:
                    try:
                        env = await acks.recv(left)
                    except TimeoutError:
                        break
                    if env.msg.command_id == command.command_id:
                        return env.msg
                    seen = env.msg
                if loop.time() >= deadline:
                    break
    except zenoh.ZError as exc:
        raise EStopFailed(f"could not reach the router on 127.0.0.1:{port} within {timeout:g} s: {exc}") from None
    if seen is None:
        raise EStopFailed(
            f"no simulator acknowledged within {timeout:g} s (nothing on {namespace}/{keys.SIM_ESTOP}): "
            "is a mission running on this router and namespace?"
        )
    state = "engaged" if seen.engaged else "released"
    raise EStopFailed(
        f"the simulator did not acknowledge this command within {timeout:g} s; "
        f"its last state: {state} by {seen.source!r} at sim {seen.stamp:.3f} s"
    )


def cmd_estop(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    if not port_listening(args.port):
        how = "" if args.port != DEFAULT_PORT else " (the default; a mission on another port needs --port, as `auro up` prints)"
        print(f"auro estop: no router listens on 127.0.0.1:{args.port}{how}; is `auro up` running?", file=sys.stderr)
        return 1
    engaged = args.state == "on"
    try:
        state = asyncio.run(publish_estop(args.port, env_namespace(), engaged, args.source, args.timeout))
    except EStopFailed as exc:
        print(f"auro estop {args.state}: not applied: {exc}", file=sys.stderr)
        return 1
    word = "engaged" if state.engaged else "released"
    held = f" (in that state since sim {state.since:.3f} s)" if state.since < state.stamp else ""
    print(f"emergency stop {word}: the simulator applied it at sim {state.stamp:.3f} s{held} (router 127.0.0.1:{args.port})")
    return 0


# --- auro map ------------------------------------------------------------------------------


def _register_map(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("map", help="export the occupancy map as a ROS map_server PGM + YAML")
    p.add_argument("dir", type=Path, help="folder to write map.pgm and map.yaml into")
    p.add_argument("--no-obstacles", action="store_true", help="the map without the four static obstacles")
    p.add_argument("--name", type=word, default="map", help="file name stem (default %(default)s)")
    p.set_defaults(func=cmd_map, subparser=p)


def cmd_map(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    problem = writable_dir_problem(args.dir)
    if problem:
        parser.error(f"DIR: {problem}")
    yaml = occupancy_grid(with_obstacles=not args.no_obstacles).write_pgm(args.dir, args.name)
    print(f"map written: {yaml.with_suffix('.pgm')} and {yaml}")
    return 0


# --- entry point ---------------------------------------------------------------------------

def _register_bench(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from deploy import bench  # noqa: PLC0415  (lazy: `auro up` never depends on the benchmarks)

    bench.add_parser(sub)


def _register_chaos(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from deploy import chaos  # noqa: PLC0415  (lazy: only `auro chaos` needs it)

    chaos.register(sub)


def _register_fuzz(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from deploy import fuzz  # noqa: PLC0415  (lazy: hypothesis is a dev dependency; `auro up` never needs it)

    fuzz.register(sub)


COMMANDS: list[Callable[[argparse._SubParsersAction[argparse.ArgumentParser]], None]] = [
    _register_up,
    _register_estop,
    _register_map,
    _register_bench,
    _register_chaos,
    referee.register,
    _register_fuzz,
    introspect.register,
    params_file.register,
    bag.register,
    replay.register,
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="auro", description="AURO item-collection fleet over zenoh.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for register in COMMANDS:
        register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func: Command = args.func
    # Each subcommand refuses bad values with its own usage line.
    subparser: argparse.ArgumentParser = args.subparser
    try:
        return func(args, subparser)
    except BrokenPipeError:
        # The reader of stdout went away (`auro bench report DIR | head`): stop quietly, as other
        # unix tools do, and point stdout at /dev/null so the interpreter's last flush cannot fail.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
        return 0


if __name__ == "__main__":
    sys.exit(main())
