"""`python -m services.controller --robot robotN --robots N --strategy seed`: one robot's controller."""

from __future__ import annotations

import argparse
import asyncio
import math
import sys

from bus_schema import world
from bus_schema.bus import Bus
from bus_schema.runtime import run, setup_logging
from bus_schema.zconfig import ZenohSettings, add_zenoh_args, settings_from_args
from services.controller.service import Controller, ControllerSettings
from services.controller.strategy import available_strategies


def parse_args(argv: list[str] | None) -> tuple[ControllerSettings, ZenohSettings]:
    parser = argparse.ArgumentParser(prog="python -m services.controller", description=__doc__)
    parser.add_argument("--robot", required=True, help="robot id, robot1 .. robot3 (or only --list-strategies)")
    parser.add_argument("--robots", type=int, default=1, help="fleet size (1..3)")
    parser.add_argument("--strategy", default="seed", help=f"decision logic: {', '.join(available_strategies())}")
    parser.add_argument("--return-time", type=float, default=300.0, help="sim time after which robots go home [s]")
    parser.add_argument("--nav-timeout", type=float, default=30.0, help="cancel a navigation goal after [s]")
    add_zenoh_args(parser)
    args = parser.parse_args(argv)
    if not 1 <= args.robots <= world.MAX_ROBOTS:
        parser.error(f"--robots must be 1..{world.MAX_ROBOTS}, got {args.robots}")
    if args.robot not in world.robot_ids(args.robots):
        fleet = ", ".join(world.robot_ids(args.robots))
        parser.error(f"--robot must be one of {fleet} for a fleet of {args.robots}, got {args.robot!r}")
    if args.strategy not in available_strategies():
        parser.error(f"--strategy must be one of {', '.join(available_strategies())}, got {args.strategy!r}")
    if not (math.isfinite(args.return_time) and args.return_time >= 0):
        parser.error(f"--return-time must be a non-negative number of seconds, got {args.return_time}")
    if not (math.isfinite(args.nav_timeout) and args.nav_timeout > 0):
        parser.error(f"--nav-timeout must be a positive number of seconds, got {args.nav_timeout}")
    try:
        zsettings = settings_from_args(args)
    except ValueError as exc:
        parser.error(str(exc))
    settings = ControllerSettings(
        robot=args.robot,
        robots=args.robots,
        strategy=args.strategy,
        return_time=args.return_time,
        nav_timeout=args.nav_timeout,
    )
    return settings, zsettings


def main(argv: list[str] | None = None) -> int:
    if argv is None:
        argv = sys.argv[1:]
    if argv == ["--list-strategies"]:
        # For tools that know the controller only by its command line (deploy, bench).
        sys.stdout.write("\n".join(available_strategies()) + "\n")
        return 0
    settings, zsettings = parse_args(argv)
    setup_logging("controller", settings.robot)

    async def _main(bus: Bus, stop: asyncio.Event) -> None:
        await Controller(bus, settings).run(stop)

    return run(zsettings, settings.process, _main)


if __name__ == "__main__":
    sys.exit(main())
