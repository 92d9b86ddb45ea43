"""NavigateThroughPoses and the latched nav/result end to end: the real simulator, pose and
nav_planner processes on the real router."""

from __future__ import annotations

import math

from test_nav_integration import POSE_ERROR, Stack, stack_factory  # noqa: F401  (the fixture, used by name)

from bus_schema import keys
from bus_schema.bus import Bus
from bus_schema.messages import (
    NavGoalResponse,
    NavReason,
    NavResultReply,
    NavResultRequest,
    NavState,
    NavStatus,
    NavThroughPoses,
    Waypoint,
)
from deploy.fuzz import query_raw

ROBOT = "robot1"
ROUTE = ((-2.8, 0.8), (-2.2, -0.6), (-3.2, -1.0))  # from home (-3.5, 0): no obstacle near


class TestThroughPosesOnTheBus:
    async def test_a_three_waypoint_route_succeeds_and_its_result_is_latched(  # type: ignore[no-untyped-def]
        self,
        stack_factory,  # noqa: F811
        bus: Bus,
    ) -> None:
        """Malformed requests get BAD_REQUEST and one through an obstacle a reason, the planner
        living on; a 3-waypoint route ends SUCCEEDED at its last pose with feedback counting 3, 2, 1
        down; nav/result then answers it by id and as the newest goal, and an unknown id as not found;
        a late subscriber with history gets the kept statuses."""
        stack: Stack = stack_factory(1)
        await stack.start()
        rel = keys.nav_through_poses(ROBOT)
        for payload in (
            b"{garbage",
            b"",
            b'{"goal_id": "g", "poses": []}',
            b'{"goal_id": "g", "poses": [{"x": NaN, "y": 0.0}]}',
            b'{"goal_id": "g", "poses": [{"x": 0.0, "y": 0.0, "z": 1.0}]}',
            b'{"goal_id": "g", "poses": [{"x": 50.0, "y": 0.0}]}',
        ):
            assert await query_raw(bus, rel, payload, timeout=5.0) == "BAD_REQUEST", payload
        through_cylinder = [Waypoint(x=-2.0, y=0.0), Waypoint(x=1.0, y=1.0), Waypoint(x=0.0, y=-2.0)]
        blocked = NavThroughPoses(goal_id="blocked", poses=through_cylinder, xy_tolerance=0.05)
        refused = await bus.query(rel, blocked, NavGoalResponse, timeout=5.0)
        assert not refused.accepted and refused.reason.startswith("waypoint 2 of 3:"), refused

        goal = NavThroughPoses(goal_id="route", poses=[*(Waypoint(x=x, y=y) for x, y in ROUTE[:-1]),
                               Waypoint(x=ROUTE[-1][0], y=ROUTE[-1][1], yaw=0.0)], xy_tolerance=0.15)  # fmt: skip
        assert (await bus.query(rel, goal, NavGoalResponse, timeout=5.0)).accepted
        final = await stack.final(ROBOT, "route", 90.0)
        assert (final.state, final.reason) == (NavState.SUCCEEDED, NavReason.NONE), final
        tx, ty, tyaw = stack.robot_truth(await stack.truth_after(final.stamp + 0.2), ROBOT)
        assert math.hypot(tx - ROUTE[-1][0], ty - ROUTE[-1][1]) < 0.15 + POSE_ERROR
        assert abs(math.remainder(tyaw, 2 * math.pi)) < 0.25
        counts = [env.msg.number_of_poses_remaining for env in iter(stack.feedback[ROBOT].get_nowait, None)
                  if env.msg.goal_id == "route"]  # fmt: skip
        assert set(counts) == {1, 2, 3} and counts == sorted(counts, reverse=True)
        assert stack.watch[ROBOT].collisions == 0

        result = keys.nav_result(ROBOT)
        for request in (NavResultRequest(goal_id="route"), NavResultRequest()):
            reply = await bus.query(result, request, NavResultReply, timeout=5.0)
            assert reply.found and reply.goal_id == "route" and reply.status == final, reply
        unknown = await bus.query(result, NavResultRequest(goal_id="never-sent"), NavResultReply, timeout=5.0)
        assert unknown == NavResultReply(goal_id="never-sent", found=False, status=None)
        assert await query_raw(bus, result, b'{"goal_id": 7}', timeout=5.0) == "BAD_REQUEST"
        # A subscriber that joins after the end gets the kept statuses, the route's final one among them.
        late = bus.reliable(keys.nav_status(ROBOT), NavStatus, history=16)
        kept: list[NavStatus] = []
        while final not in kept:
            kept.append((await late.recv(10.0)).msg)
        assert [(m.goal_id, m.state) for m in kept] == [("route", NavState.ACTIVE), ("route", NavState.SUCCEEDED)]
        assert all(p.poll() is None for p in stack.procs)  # nothing crashed
