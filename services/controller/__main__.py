"""`python -m services.controller --robot robotN --robots N [--strategy fleet]`: one robot's controller."""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import math
import sys

from bus_schema import world
from bus_schema.bus import Bus
from bus_schema.params import ParamServer, add_params_arg, section_or_refuse, serving
from bus_schema.runtime import run, setup_logging
from bus_schema.zconfig import ZenohSettings, add_zenoh_args, settings_or_refuse
from services.controller import params as controller_params
from services.controller import service
from services.controller.service import ControllerSettings
from services.controller.strategy import available_strategies


def parse_args(argv: list[str] | None) -> tuple[ControllerSettings, ZenohSettings, ParamServer]:
    parser = argparse.ArgumentParser(prog="python -m services.controller", description=__doc__)
    parser.add_argument("--robot", required=True, help="robot id, robot1 .. robot3 (or only --list-strategies)")
    parser.add_argument("--robots", type=int, default=1, help="fleet size (1..3)")
    parser.add_argument("--strategy", default=ControllerSettings.strategy,
                        help=f"decision logic: {', '.join(available_strategies())} (default %(default)s, as auro up)")
    parser.add_argument("--return-time", type=float, default=None, help="sim time after which robots go home [s] "
                        "(default: the params file's, else 300)")  # fmt: skip
    parser.add_argument("--nav-timeout", type=float, default=None, help="cancel a navigation goal after [s] "
                        "(default: the params file's, else 30)")  # fmt: skip
    add_params_arg(parser)
    add_zenoh_args(parser)
    args = parser.parse_args(argv)
    if problem := world.fleet_problem(args.robots, args.robot):
        parser.error(problem)
    if args.strategy not in available_strategies():
        parser.error(f"--strategy must be one of {', '.join(available_strategies())}, got {args.strategy!r}")
    if args.return_time is not None and not (math.isfinite(args.return_time) and args.return_time >= 0):
        parser.error(f"--return-time must be a non-negative number of seconds, got {args.return_time}")
    if args.nav_timeout is not None and not (math.isfinite(args.nav_timeout) and args.nav_timeout > 0):
        parser.error(f"--nav-timeout must be a positive number of seconds, got {args.nav_timeout}")
    zsettings = settings_or_refuse(parser, args)
    section = section_or_refuse(parser, args.params, controller_params.SECTION, controller_params.Section)
    settings = controller_params.settings(ControllerSettings(args.robot, args.robots, args.strategy), section)
    flags = {"return_time": args.return_time, "nav_timeout": args.nav_timeout}  # an explicit flag beats the file
    settings = dataclasses.replace(settings, **{k: v for k, v in flags.items() if v is not None})
    return settings, zsettings, ParamServer(controller_params.SECTION, section)


def main(argv: list[str] | None = None) -> int:
    if argv is None:
        argv = sys.argv[1:]
    if argv == ["--list-strategies"]:
        # For tools that know the controller only by its command line (deploy, bench).
        sys.stdout.write("\n".join(available_strategies()) + "\n")
        return 0
    settings, zsettings, params = parse_args(argv)
    setup_logging("controller", settings.robot)

    async def _main(bus: Bus, stop: asyncio.Event) -> None:
        await service.run(bus, settings, stop)

    return run(zsettings, settings.process, serving(params, settings.process, _main))


if __name__ == "__main__":
    sys.exit(main())
