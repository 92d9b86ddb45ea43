"""`python -m simulator`: argument parsing only; the simulator is `simulator.service.run`."""

from __future__ import annotations

import argparse
import asyncio
import math
import sys
from pathlib import Path

from bus_schema import runtime, world
from bus_schema.bus import Bus
from bus_schema.zconfig import ZenohSettings, add_zenoh_args, settings_or_refuse
from simulator import service

PROCESS = service.PROCESS


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m simulator", description=service.__doc__)
    parser.add_argument("--robots", type=int, default=1, help="fleet size, 1..3")
    parser.add_argument("--seed", type=int, default=0, help="item layout seed")
    parser.add_argument("--duration", type=float, default=300.0, help="mission length [sim s]")
    parser.add_argument("--speed", default="1", help="target real-time factor X > 0, or 'max'")
    parser.add_argument("--camera", choices=("fast", "render"), default="fast", help="analytic or rendered detections")
    parser.add_argument("--camera-rate", type=float, default=world.CAMERA_RATE, help="detections per sim second [Hz]")
    parser.add_argument("--odom-noise", type=float, default=0.0, help="odometry drift; 0 = exact encoders")
    parser.add_argument(
        "--wheel-accel", type=float, default=world.DEFAULT_WHEEL_ACCELERATION, metavar="M_S2",
        help="each wheel's acceleration limit [m/s² at the rim], as the Gazebo model's max_wheel_acceleration; "
        "0 = unlimited (default %(default)g)",
    )  # fmt: skip
    parser.add_argument(
        "--lidar-noise", type=float, default=world.DEFAULT_LIDAR_NOISE, metavar="M",
        help="Gaussian lidar range noise, standard deviation [m]; 0 = exact ranges (default %(default)g)",
    )  # fmt: skip
    parser.add_argument("--no-obstacles", action="store_true", help="remove the four obstacles")
    parser.add_argument("--lag", type=float, default=0.05, help="how far sim time may run past a paced participant [s]")
    parser.add_argument(
        "--wait-all",
        action="store_true",
        help="with --lag 0: the world waits for every paced loop before it steps (the reference lock step; "
        "by default it waits for the nav planners and holds only the clock for the others: the same runs, faster)",
    )
    parser.add_argument("--stall-timeout", type=float, default=2.0, help="skip a participant blocked this long [wall s]")
    parser.add_argument("--publish-frames", action="store_true", help="render mode: publish JPEG camera frames")
    parser.add_argument(
        "--full-frame-render", action="store_true", help="render mode: render whole frames, not just windows around items"
    )
    parser.add_argument(
        "--await-participants", type=int, default=0, help="hold sim time at 0 until this many paced participants are live"
    )
    parser.add_argument("--await-timeout", type=float, default=30.0, help="give up waiting for them after [wall s]")
    parser.add_argument("--out", type=Path, default=None, help="folder for the referee's referee.json and truth.jsonl")
    add_zenoh_args(parser)
    return parser


def parse_settings(parser: argparse.ArgumentParser, args: argparse.Namespace) -> service.Settings:
    def finite(name: str, value: float) -> None:
        if not math.isfinite(value):
            parser.error(f"{name} must be a finite number, got {value}")

    if not 1 <= args.robots <= world.MAX_ROBOTS:
        parser.error(f"--robots must be 1..{world.MAX_ROBOTS}, got {args.robots}")
    for name, value in (
        ("--duration", args.duration),
        ("--camera-rate", args.camera_rate),
        ("--odom-noise", args.odom_noise),
        ("--wheel-accel", args.wheel_accel),
        ("--lidar-noise", args.lidar_noise),
        ("--lag", args.lag),
        ("--stall-timeout", args.stall_timeout),
        ("--await-timeout", args.await_timeout),
    ):
        finite(name, value)
    if args.duration <= 0:
        parser.error(f"--duration must be > 0 sim seconds, got {args.duration}")
    if args.duration > 86400:
        parser.error(f"--duration must be at most 86400 sim seconds, got {args.duration}")
    speed: float | None
    if args.speed == "max":
        speed = None
    else:
        try:
            speed = float(args.speed)
        except ValueError:
            parser.error(f"--speed must be a number > 0 or 'max', got {args.speed!r}")
        if not math.isfinite(speed) or speed <= 0:
            parser.error(f"--speed must be a number > 0 or 'max', got {args.speed!r}")
    if not 0 < args.camera_rate <= 100:
        parser.error(f"--camera-rate must be in (0, 100] Hz, got {args.camera_rate}")
    if not 0 <= args.odom_noise <= 0.5:
        parser.error(f"--odom-noise must be in [0, 0.5], got {args.odom_noise}")
    if args.wheel_accel < 0:
        parser.error(f"--wheel-accel must be >= 0 m/s² (0 = unlimited), got {args.wheel_accel}")
    if args.lidar_noise < 0:
        parser.error(f"--lidar-noise must be >= 0 m (0 = exact ranges), got {args.lidar_noise}")
    if not 0 <= args.lag <= 10:
        parser.error(f"--lag must be in [0, 10] sim seconds, got {args.lag}")
    if args.stall_timeout <= 0:
        parser.error(f"--stall-timeout must be > 0 wall seconds, got {args.stall_timeout}")
    if args.wait_all and args.lag != 0:
        parser.error(f"--wait-all needs --lag 0 (the lock step), got --lag {args.lag:g}")
    if args.publish_frames and args.camera != "render":
        parser.error("--publish-frames needs --camera render (the fast camera renders no images)")
    if args.await_participants < 0:
        parser.error(f"--await-participants must be >= 0, got {args.await_participants}")
    if args.await_timeout <= 0:
        parser.error(f"--await-timeout must be > 0 wall seconds, got {args.await_timeout}")
    if args.out is not None and not args.out.is_dir():
        parser.error(f"--out must be an existing folder, got {str(args.out)!r}")
    return service.Settings(
        robots=args.robots,
        seed=args.seed,
        duration=args.duration,
        speed=speed,
        camera=args.camera,
        camera_rate=args.camera_rate,
        odom_noise=args.odom_noise,
        wheel_accel=args.wheel_accel,
        lidar_noise=args.lidar_noise,
        obstacles=not args.no_obstacles,
        lag=args.lag,
        wait_all=args.wait_all,
        stall_timeout=args.stall_timeout,
        publish_frames=args.publish_frames,
        await_participants=args.await_participants,
        await_timeout=args.await_timeout,
        full_frame_render=args.full_frame_render,
        out=args.out,
    )


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    settings = parse_settings(parser, args)
    zsettings: ZenohSettings = settings_or_refuse(parser, args)
    runtime.setup_logging(PROCESS)

    async def _main(bus: Bus, stop: asyncio.Event) -> None:
        await service.run(bus, settings, stop)

    return runtime.run(zsettings, PROCESS, _main)


if __name__ == "__main__":
    sys.exit(main())
