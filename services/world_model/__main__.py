"""`python -m services.world_model --robots N --strategy fleet`: the fleet's shared world model."""

from __future__ import annotations

import argparse
import asyncio
import sys

from bus_schema import world
from bus_schema.bus import Bus
from bus_schema.params import ParamServer, add_params_arg, section_or_refuse, serving
from bus_schema.runtime import run, setup_logging
from bus_schema.zconfig import ZenohSettings, add_zenoh_args, settings_or_refuse
from services.world_model import params as wm_params
from services.world_model import service

PROCESS = "world_model"


def parse_args(argv: list[str] | None) -> tuple[service.WorldModelSettings, ZenohSettings]:
    parser = argparse.ArgumentParser(prog="python -m services.world_model", description=__doc__)
    parser.add_argument("--robots", type=int, default=1, help="fleet size (1..3)")
    parser.add_argument(
        "--strategy", default=world.DEFAULT_STRATEGY, help="controller strategy; anything but fleet leaves this idle"
    )
    parser.add_argument("--no-obstacles", action="store_true", help="occlusion on the map without the four obstacles")
    add_params_arg(parser)
    add_zenoh_args(parser)
    args = parser.parse_args(argv)
    if not 1 <= args.robots <= world.MAX_ROBOTS:
        parser.error(f"--robots must be 1..{world.MAX_ROBOTS}, got {args.robots}")
    if not args.strategy or not args.strategy.replace("_", "").isalnum():
        parser.error(f"--strategy must be a strategy name, got {args.strategy!r}")
    zsettings = settings_or_refuse(parser, args)
    params = ParamServer(wm_params.SECTION, section_or_refuse(parser, args.params, wm_params.SECTION, wm_params.Section))
    return service.WorldModelSettings(args.robots, args.strategy, not args.no_obstacles, params), zsettings


def main(argv: list[str] | None = None) -> int:
    settings, zsettings = parse_args(argv)
    setup_logging("world_model", None)

    async def _main(bus: Bus, stop: asyncio.Event) -> None:
        await service.run(bus, settings, stop)

    return run(zsettings, PROCESS, serving(settings.params, PROCESS, _main))


if __name__ == "__main__":
    sys.exit(main())
