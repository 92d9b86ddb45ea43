"""The NavigateToPose client against a fake navigator on the real test router."""

from __future__ import annotations

import asyncio
from collections.abc import Callable

import pytest
from conftest import wait_matching, wait_queryable

from bus_schema import keys
from bus_schema.bus import Bus, QueryTimeout
from bus_schema.messages import (
    NavCancel,
    NavCancelResponse,
    NavFeedback,
    NavGoal,
    NavGoalResponse,
    NavReason,
    NavState,
    NavStatus,
)
from services.nav_client import NavClient

ROBOT = "robot1"


class FakeNavigator:
    """Accepts goals (refuses ones at x > 5), publishes feedback and statuses when told."""

    def __init__(self, bus: Bus) -> None:
        self.bus = bus
        self.goals: list[NavGoal] = []
        self.cancels: list[str | None] = []
        bus.serve(keys.nav_goal(ROBOT), NavGoal, self.on_goal)
        bus.serve(keys.nav_cancel(ROBOT), NavCancel, self.on_cancel)

    def on_goal(self, goal: NavGoal) -> NavGoalResponse:
        self.goals.append(goal)
        if goal.x > 5:
            return NavGoalResponse(goal_id=goal.goal_id, accepted=False, reason="GOAL_OCCUPIED")
        self.status(goal.goal_id, NavState.ACTIVE)
        return NavGoalResponse(goal_id=goal.goal_id, accepted=True)

    def on_cancel(self, cancel: NavCancel) -> NavCancelResponse:
        self.cancels.append(cancel.goal_id)
        if cancel.goal_id is not None:
            self.status(cancel.goal_id, NavState.CANCELED, NavReason.CANCELED)
        return NavCancelResponse(goal_id=cancel.goal_id, canceled=True)

    def status(self, goal_id: str, state: NavState, reason: NavReason = NavReason.NONE) -> None:
        self.bus.publish(keys.nav_status(ROBOT), NavStatus(stamp=1.0, goal_id=goal_id, state=state, reason=reason))

    def feedback(self, goal_id: str, eta: float) -> None:
        self.bus.publish(
            keys.nav_feedback(ROBOT),
            NavFeedback(
                stamp=1.0, goal_id=goal_id, distance_remaining=eta * 0.2, estimated_time_remaining=eta,
                navigation_time=0.5, number_of_recoveries=0, x=0.0, y=0.0, yaw=0.0,
            ),
        )  # fmt: skip


async def until(predicate: Callable[[], bool], timeout: float = 5.0) -> None:
    """Poll client state that bus callbacks fill in (it has no event of its own)."""

    async def _wait() -> None:
        while not predicate():  # noqa: ASYNC110
            await asyncio.sleep(0.01)

    await asyncio.wait_for(_wait(), timeout)


async def connected(navigator: Bus, client: Bus) -> None:
    """Wait until the client reaches the navigator's queryables and the navigator its subscriptions."""
    for rel in (keys.nav_goal(ROBOT), keys.nav_cancel(ROBOT)):
        await wait_queryable(client, rel)
    for rel in (keys.nav_status(ROBOT), keys.nav_feedback(ROBOT)):
        await wait_matching(navigator, rel)


class TestNavClient:
    async def test_goal_feedback_and_result(self, bus: Bus, bus2: Bus) -> None:
        """A goal is accepted, its feedback is tracked by id, and its final status arrives."""
        nav = FakeNavigator(bus)
        client = NavClient(bus2, ROBOT)
        await connected(bus, bus2)
        goal = NavGoal(goal_id=client.new_goal_id("item"), x=1.0, y=0.5, xy_tolerance=0.06)
        response = await client.send_goal(goal)
        assert response.accepted
        assert nav.goals == [goal]
        nav.feedback("someone-else", 9.0)
        nav.feedback(goal.goal_id, 3.5)
        await until(lambda: client.feedback(goal.goal_id) is not None)
        assert client.feedback(goal.goal_id).estimated_time_remaining == 3.5  # type: ignore[union-attr]
        nav.status(goal.goal_id, NavState.SUCCEEDED)
        result = await client.wait_result(goal.goal_id, timeout=5)
        assert result.state is NavState.SUCCEEDED
        assert [s.state for s in client.poll()] == [NavState.ACTIVE, NavState.SUCCEEDED]

    async def test_final_status_is_sticky(self, bus: Bus, bus2: Bus) -> None:
        """A late ACTIVE after the final status does not reopen the goal."""
        nav = FakeNavigator(bus)
        client = NavClient(bus2, ROBOT)
        await connected(bus, bus2)
        gid = client.new_goal_id()
        await client.send_goal(NavGoal(goal_id=gid, x=0.0, y=0.0))
        nav.status(gid, NavState.ABORTED, NavReason.NO_VALID_PATH)
        nav.status(gid, NavState.ACTIVE)
        nav.status("other", NavState.SUCCEEDED)
        await until(lambda: (client.poll() or True) and client.status("other") is not None)
        status = client.status(gid)
        assert status is not None and status.state is NavState.ABORTED and status.reason is NavReason.NO_VALID_PATH

    async def test_refusal_and_cancel(self, bus: Bus, bus2: Bus) -> None:
        """A refused goal says why; a cancel reaches the navigator and ends the goal CANCELED."""
        nav = FakeNavigator(bus)
        client = NavClient(bus2, ROBOT)
        await connected(bus, bus2)
        refused = await client.send_goal(NavGoal(goal_id=client.new_goal_id(), x=6.0, y=0.0))
        assert not refused.accepted and refused.reason == "GOAL_OCCUPIED"
        gid = client.new_goal_id()
        await client.send_goal(NavGoal(goal_id=gid, x=1.0, y=0.0))
        answer = await client.cancel(gid)
        assert answer.canceled
        assert nav.cancels == [gid]
        assert (await client.wait_result(gid, timeout=5)).state is NavState.CANCELED

    async def test_no_navigator_times_out(self, bus: Bus) -> None:
        """Without a navigator, send_goal raises QueryTimeout instead of hanging."""
        client = NavClient(bus, ROBOT, goal_timeout=0.3)
        with pytest.raises(QueryTimeout):
            await client.send_goal(NavGoal(goal_id=client.new_goal_id(), x=0.0, y=0.0))

    async def test_goal_ids_are_unique_per_client(self, bus: Bus) -> None:
        """Two clients (a restarted controller) never produce the same goal id."""
        first, second = NavClient(bus, ROBOT), NavClient(bus, ROBOT)
        ids = {c.new_goal_id("item") for c in (first, second) for _ in range(3)}
        assert len(ids) == 6
        assert all(i.startswith("robot1-") and i.endswith("-item") for i in ids)
