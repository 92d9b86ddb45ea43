"""`python -m services.nav_planner --robot robotN --robots N [--no-obstacles]`: NavigateToPose for one robot."""

from __future__ import annotations

import argparse
import sys

from bus_schema import world
from bus_schema.params import ParamServer, add_params_arg, section_or_refuse, serving
from bus_schema.runtime import run, setup_logging
from bus_schema.zconfig import ZenohSettings, add_zenoh_args, settings_or_refuse
from services.nav_planner import params as nav_params
from services.nav_planner import service
from services.nav_planner.service import NavSettings


def parse_args(argv: list[str] | None) -> tuple[NavSettings, ZenohSettings]:
    parser = argparse.ArgumentParser(prog="python -m services.nav_planner", description=service.__doc__)
    parser.add_argument("--robot", required=True, help="robot id, robot1 .. robot3")
    parser.add_argument("--robots", type=int, default=1, help="fleet size (1..3)")
    parser.add_argument("--no-obstacles", action="store_true", help="plan on the map without the four obstacles")
    add_params_arg(parser)
    add_zenoh_args(parser)
    args = parser.parse_args(argv)
    if problem := world.fleet_problem(args.robots, args.robot):
        parser.error(problem)
    zsettings = settings_or_refuse(parser, args)
    section = section_or_refuse(parser, args.params, nav_params.SECTION, nav_params.Section)
    if problem := nav_params.tree_problem(section):
        parser.error(f"--params {problem}")
    params = ParamServer(nav_params.SECTION, section)
    return NavSettings(args.robot, args.robots, not args.no_obstacles, params), zsettings


def main(argv: list[str] | None = None) -> int:
    settings, zsettings = parse_args(argv)
    setup_logging("nav_planner", settings.robot)
    process = f"nav_planner-{settings.robot}"
    return run(zsettings, process, serving(settings.params, process, lambda bus, stop: service.run(bus, settings, stop)))


if __name__ == "__main__":
    sys.exit(main())
