"""The random goal service's section of the parameters file. The goal range and the number of
tries are read at each request (live); the clearance builds the safe map once."""

from __future__ import annotations

from pydantic import BaseModel

from bus_schema.params import apply, group, group_model, section_model, spec
from services.random_goal.goal import GoalParams

SECTION = "random_goal"

Goal = group_model("RandomGoalGroup", GoalParams, {
    "min_distance": spec("m", 0.1, 10.0, "nearest goal from the robot (needs min_distance <= max_distance)", live=True),
    "max_distance": spec("m", 0.1, 10.0, "farthest goal from the robot", live=True),
    "clearance": spec("m", 0.0, 1.0, "free radius around a goal"),
    "tries": spec("", 1, 10000, "samples per stage before falling back", live=True),
})  # fmt: skip

Section = section_model("RandomGoalSection", {"goal": Goal})


def goal_params(section: BaseModel) -> GoalParams:
    """The GoalParams of a section; ValueError when its values contradict each other."""
    return apply(GoalParams(), group(section, "goal"))


def check(section: BaseModel) -> None:
    goal_params(section)
