"""`python -m services.random_goal`: serves the Random Goal queryable."""

from __future__ import annotations

import argparse
import sys

from bus_schema.params import ParamServer, add_params_arg, section_or_refuse, serving
from bus_schema.runtime import run, setup_logging
from bus_schema.zconfig import ZenohSettings, add_zenoh_args, settings_or_refuse
from services.random_goal import params as goal_params
from services.random_goal import service
from services.random_goal.service import RandomGoalSettings


def parse_args(argv: list[str] | None) -> tuple[RandomGoalSettings, ZenohSettings]:
    parser = argparse.ArgumentParser(prog="python -m services.random_goal", description=__doc__)
    parser.add_argument("--seed", type=int, default=None, help="seed of the goal generator (default: random)")
    parser.add_argument("--no-obstacles", action="store_true", help="plan on the map without the four obstacles")
    add_params_arg(parser)
    add_zenoh_args(parser)
    args = parser.parse_args(argv)
    zsettings = settings_or_refuse(parser, args)
    section = section_or_refuse(parser, args.params, goal_params.SECTION, goal_params.Section)
    try:
        goal_params.check(section)
    except ValueError as exc:
        parser.error(f"--params {exc}")
    params = ParamServer(goal_params.SECTION, section)
    return RandomGoalSettings(args.seed, not args.no_obstacles, params), zsettings


def main(argv: list[str] | None = None) -> int:
    settings, zsettings = parse_args(argv)
    setup_logging(service.PROCESS)
    serve = serving(settings.params, service.PROCESS, lambda bus, stop: service.run(bus, settings, stop))
    return run(zsettings, service.PROCESS, serve)


if __name__ == "__main__":
    sys.exit(main())
