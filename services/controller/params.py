"""The controller's section of the parameters file: the mission timing of every strategy.
Read once at start (none is live). Not covered yet: the seed and fleet strategies' own tunables
(`SeedParams`, `FleetParams`, `PlanParams`), which the strategies build themselves."""

from __future__ import annotations

import dataclasses

from pydantic import BaseModel

from bus_schema.params import group, group_model, section_model, spec
from services.controller.service import ControllerSettings

SECTION = "controller"

Mission = group_model("ControllerMissionGroup", ControllerSettings, {
    "return_time": spec("s", 0.0, 1e6, "sim time after which robots go home for good (the report's 300 s)"),
    "nav_timeout": spec("s", 0.1, 1e4, "cancel a navigation goal after this long (the report's 30 s)"),
    "query_timeout": spec("s", 0.05, 60.0, "wall time to wait for a service's answer"),
    "goal_timeout": spec("s", 0.05, 60.0, "wall time to wait for the navigator's answer to a goal"),
    "state_period": spec("s", 0.05, 60.0, "FsmState heartbeat"),
})  # fmt: skip

Section = section_model("ControllerSection", {"mission": Mission})


def settings(base: ControllerSettings, section: BaseModel) -> ControllerSettings:
    return dataclasses.replace(base, **dict(group(section, "mission")))
