"""Goals and cancels take effect at a tick fixed by their stamps, whichever comes first: the
request or the nav planner's own tick at the stamp it was sent at (a repeatable lock step).

The service runs on a real bus (router on loopback); its ticks are driven by hand so that both
orders can be forced.
"""

from __future__ import annotations

import asyncio

from bus_schema.bus import Bus
from bus_schema.clock import Clock
from bus_schema.messages import NavCancel, NavGoal
from services.nav_planner.service import NavPlannerService, NavSettings


def planner(bus: Bus) -> NavPlannerService:
    return NavPlannerService(bus, NavSettings("robot1", 1, True), Clock(bus))


def active(service: NavPlannerService) -> str | None:
    return service.nav.active.goal.goal_id if service.nav.active is not None else None


async def test_a_goal_takes_effect_at_the_tick_after_its_stamp_whichever_comes_first(bus: Bus) -> None:
    """Sent at 0.05 s, a goal is answered at once (from the map alone) and takes effect at the
    tick after 0.05 s, whether it arrived before or after the planner's own tick at 0.05 s."""
    early, late = planner(bus), planner(bus)
    for service in (early, late):
        service.tick(0.0)
    assert (await asyncio.wait_for(early.on_goal(NavGoal(goal_id="g", x=1.0, y=0.0, stamp=0.05)), 0.3)).accepted
    early.tick(0.05)
    late.tick(0.05)
    assert (await asyncio.wait_for(late.on_goal(NavGoal(goal_id="g", x=1.0, y=0.0, stamp=0.05)), 0.3)).accepted
    for service in (early, late):
        assert active(service) is None
        service.tick(0.10)
        assert active(service) == "g"


async def test_a_cancel_is_answered_from_the_state_at_its_stamp(bus: Bus) -> None:
    """A cancel sent at 0.15 s is answered from the planner's state after its tick at 0.15 s, and
    the goal ends at the tick after, in either order."""
    outcomes = []
    for cancel_first in (True, False):
        service = planner(bus)
        service.tick(0.0)
        assert (await service.on_goal(NavGoal(goal_id="g", x=1.0, y=0.0, stamp=0.0))).accepted
        service.tick(0.05)
        service.tick(0.10)
        if cancel_first:
            answer = asyncio.create_task(service.on_cancel(NavCancel(goal_id="g", stamp=0.15)))
            await asyncio.sleep(0.02)
            service.tick(0.15)
            response = await asyncio.wait_for(answer, 1.0)
        else:
            service.tick(0.15)
            response = await service.on_cancel(NavCancel(goal_id="g", stamp=0.15))
        still_active = active(service)
        service.tick(0.20)
        outcomes.append((response.canceled, still_active, active(service)))
    assert outcomes[0] == outcomes[1] == (True, "g", None)


async def test_unstamped_and_implausible_requests_count_from_the_present(bus: Bus) -> None:
    """A request without a stamp (a tool such as `auro call`), or stamped far past the clock, is
    answered at once and takes effect at the next tick."""
    for stamp in (None, 1.0e6):
        service = planner(bus)
        service.tick(0.0)
        response = await asyncio.wait_for(service.on_goal(NavGoal(goal_id="g", x=1.0, y=0.0, stamp=stamp)), 0.3)
        assert response.accepted
        service.tick(0.05)
        assert active(service) == "g"


async def test_a_cancel_before_the_first_tick_waits_for_it(bus: Bus) -> None:
    """A cancel stamped at the clock's start that arrives before the planner's first tick is
    answered after it (a goal sent at 0.0 took effect at the tick after 0.0)."""
    service = planner(bus)
    assert (await service.on_goal(NavGoal(goal_id="g", x=1.0, y=0.0, stamp=0.0))).accepted
    answer = asyncio.create_task(service.on_cancel(NavCancel(goal_id="g", stamp=0.0)))
    await asyncio.sleep(0.05)
    assert not answer.done()
    service.tick(0.0)
    assert (await asyncio.wait_for(answer, 1.0)).canceled
    service.tick(0.05)
    assert active(service) is None  # the goal and its cancel both took effect at 0.05
