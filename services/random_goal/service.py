"""The Random Goal queryable: `svc/random_goal` answers each request with a goal from
`goal.RandomGoalGenerator`, one seeded stream per requesting robot."""

from __future__ import annotations

import asyncio
import dataclasses
import logging
from dataclasses import dataclass

from pydantic import BaseModel

from bus_schema import keys, world
from bus_schema.bus import Bus
from bus_schema.messages import RandomGoalReply, RandomGoalRequest
from bus_schema.params import ParamServer
from services.random_goal import params as goal_params
from services.random_goal.goal import RandomGoalGenerator

PROCESS = "random_goal"
log = logging.getLogger("auro.random_goal")


@dataclass(frozen=True)
class RandomGoalSettings:
    """seed: of the goal generator (None: random); with_obstacles: plan on the map with the four
    obstacles; params: the live `random_goal` parameter section."""

    seed: int | None
    with_obstacles: bool
    params: ParamServer


async def run(bus: Bus, settings: RandomGoalSettings, stop: asyncio.Event) -> None:
    """Answer RandomGoalRequest queries until `stop` is set."""
    grid = world.occupancy_grid(settings.with_obstacles)
    generator = RandomGoalGenerator(grid, goal_params.goal_params(settings.params.current), seed=settings.seed)

    def retune(section: BaseModel) -> None:  # live: the range and tries are read at each request
        generator.params = dataclasses.replace(goal_params.goal_params(section), clearance=generator.params.clearance)

    settings.params.watch(retune)

    def handle(request: RandomGoalRequest) -> RandomGoalReply:
        x, y, yaw = generator.goal(request.x, request.y, request.robot_id)
        log.debug("goal for %s at (%.2f, %.2f): (%.2f, %.2f, %.2f)", request.robot_id, request.x, request.y, x, y, yaw)
        return RandomGoalReply(x=x, y=y, yaw=yaw)

    bus.serve(keys.SVC_RANDOM_GOAL, RandomGoalRequest, handle)
    log.info("serving %s", keys.SVC_RANDOM_GOAL)
    await stop.wait()
