"""`python -m services.random_goal`: serves the Random Goal queryable."""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import logging
import sys

from pydantic import BaseModel

from bus_schema import keys, world
from bus_schema.bus import Bus
from bus_schema.messages import RandomGoalReply, RandomGoalRequest
from bus_schema.params import ParamsError, ParamServer, add_params_arg, load_section, serving
from bus_schema.runtime import run, setup_logging
from bus_schema.zconfig import ZenohSettings, add_zenoh_args, settings_from_args
from services.random_goal import params as goal_params
from services.random_goal.goal import RandomGoalGenerator

PROCESS = "random_goal"
log = logging.getLogger("auro.random_goal")


async def serve(bus: Bus, generator: RandomGoalGenerator, stop: asyncio.Event) -> None:
    """Answer RandomGoalRequest queries until `stop` is set."""

    def handle(request: RandomGoalRequest) -> RandomGoalReply:
        x, y, yaw = generator.goal(request.x, request.y, request.robot_id)
        log.debug("goal for %s at (%.2f, %.2f): (%.2f, %.2f, %.2f)", request.robot_id, request.x, request.y, x, y, yaw)
        return RandomGoalReply(x=x, y=y, yaw=yaw)

    bus.serve(keys.SVC_RANDOM_GOAL, RandomGoalRequest, handle)
    log.info("serving %s", keys.SVC_RANDOM_GOAL)
    await stop.wait()


def parse_args(argv: list[str] | None) -> tuple[int | None, bool, ZenohSettings, ParamServer]:
    parser = argparse.ArgumentParser(prog="python -m services.random_goal", description=__doc__)
    parser.add_argument("--seed", type=int, default=None, help="seed of the goal generator (default: random)")
    parser.add_argument("--no-obstacles", action="store_true", help="plan on the map without the four obstacles")
    add_params_arg(parser)
    add_zenoh_args(parser)
    args = parser.parse_args(argv)
    try:
        settings = settings_from_args(args)
    except ValueError as exc:
        parser.error(str(exc))
    try:
        section = load_section(args.params, goal_params.SECTION, goal_params.Section)
        goal_params.check(section)
    except (ParamsError, ValueError) as exc:
        parser.error(f"--params {exc}")
    return args.seed, not args.no_obstacles, settings, ParamServer(goal_params.SECTION, section)


def main(argv: list[str] | None = None) -> int:
    seed, with_obstacles, settings, params = parse_args(argv)
    setup_logging(PROCESS)
    grid = world.occupancy_grid(with_obstacles)
    generator = RandomGoalGenerator(grid, goal_params.goal_params(params.current), seed=seed)

    def retune(section: BaseModel) -> None:  # live: the range and tries are read at each request
        generator.params = dataclasses.replace(goal_params.goal_params(section), clearance=generator.params.clearance)

    params.watch(retune)
    return run(settings, PROCESS, serving(params, PROCESS, lambda bus, stop: serve(bus, generator, stop)))


if __name__ == "__main__":
    sys.exit(main())
