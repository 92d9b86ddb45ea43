"""The nav planner's behaviour queryables end to end: the real simulator, pose and nav_planner
processes on the real router, the motions measured on the simulator's ground truth."""

from __future__ import annotations

import math

from test_nav_integration import Stack, stack_factory  # noqa: F401  (the fixture, used by name)

from bus_schema import keys
from bus_schema.bus import Bus
from bus_schema.messages import (
    NavBackUp,
    NavCancel,
    NavCancelResponse,
    NavDriveOnHeading,
    NavGoal,
    NavGoalResponse,
    NavReason,
    NavResultReply,
    NavResultRequest,
    NavSpin,
    NavState,
    NavStatus,
)
from deploy.fuzz import query_raw

ROBOT = "robot1"
TIMEOUT = 90.0  # [wall s] for one behaviour on a loaded machine


async def run_behaviour(stack: Stack, bus: Bus, rel: str, request: NavSpin | NavBackUp | NavDriveOnHeading,
                        ) -> tuple[NavStatus, tuple[float, float, float], tuple[float, float, float]]:  # fmt: skip
    """Send a behaviour goal; its final status and the robot's true pose before and after it."""
    before = stack.robot_truth(await stack.truth.next(30.0), ROBOT)
    reply = await bus.query(rel, request, NavGoalResponse, timeout=5.0)
    assert reply.accepted, reply
    final = await stack.final(ROBOT, request.goal_id, TIMEOUT)
    after = stack.robot_truth(await stack.truth_after(final.stamp + 0.6), ROBOT)  # the wheels have braked
    return final, before, after


class TestBehavioursOnTheBus:
    async def test_spin_backup_and_drive_on_heading_move_the_robot_by_their_values(  # type: ignore[no-untyped-def]
        self,
        stack_factory,  # noqa: F811
        bus: Bus,
    ) -> None:
        """Malformed or out-of-range requests are refused with a message; a back-up at home (the wall
        0.28 m behind) ends ABORTED without moving; drive-on-heading 0.5 m, spin 1.57 rad and a
        back-up of 0.30 m move the true robot by those values; a behaviour during a navigation goal
        is refused; nav/result latches the behaviour goals; no contact."""
        stack: Stack = stack_factory(1)
        await stack.start()
        spin, backup, ahead = keys.nav_spin(ROBOT), keys.nav_backup(ROBOT), keys.nav_drive_on_heading(ROBOT)
        for rel, payload in (
            (spin, b'{"goal_id": "s", "angle": NaN}'),
            (spin, b'{"goal_id": "s", "angle": 20.0}'),
            (backup, b'{"goal_id": "b", "speed": 0.5}'),
            (backup, b'{"goal_id": "b", "distance": -0.1}'),
            (keys.nav_wait(ROBOT), b'{"goal_id": "w", "duration": 1e9}'),
            (keys.nav_clear_costmap(ROBOT), b'{"goal_id": "c", "radius": 1.0}'),
        ):
            assert await query_raw(bus, rel, payload, timeout=5.0) == "BAD_REQUEST", payload
        short = await bus.query(spin, NavSpin(goal_id="short", time_allowance=0.05), NavGoalResponse, timeout=5.0)
        assert not short.accepted and "time_allowance: must be within 0.1..600" in short.reason, short

        final, before, after = await run_behaviour(stack, bus, backup, NavBackUp(goal_id="at-home", distance=0.3, speed=0.05))
        assert (final.state, final.reason) == (NavState.ABORTED, NavReason.FAILED_TO_MAKE_PROGRESS), final
        assert "behind" in final.detail and math.dist(before[:2], after[:2]) < 0.01

        final, before, after = await run_behaviour(stack, bus, ahead,
                                                   NavDriveOnHeading(goal_id="ahead", distance=0.5, speed=0.2))  # fmt: skip
        assert final.state is NavState.SUCCEEDED, final
        print(f"[behaviours] drive_on_heading 0.5 m: moved {math.dist(before[:2], after[:2]):.3f} m")
        assert 0.47 <= math.dist(before[:2], after[:2]) <= 0.56

        final, before, after = await run_behaviour(stack, bus, spin, NavSpin(goal_id="spin", angle=1.57))
        assert final.state is NavState.SUCCEEDED, final
        turned = math.remainder(after[2] - before[2], 2 * math.pi)
        print(f"[behaviours] spin 1.57 rad: turned {turned:.3f} rad, moved {math.dist(before[:2], after[:2]):.3f} m")
        assert abs(turned - 1.57) < 0.15 and math.dist(before[:2], after[:2]) < 0.03

        final, before, after = await run_behaviour(stack, bus, backup, NavBackUp(goal_id="back", distance=0.3, speed=0.05))
        assert final.state is NavState.SUCCEEDED, final
        heading = before[2]
        along = (after[0] - before[0]) * math.cos(heading) + (after[1] - before[1]) * math.sin(heading)
        print(f"[behaviours] backup 0.30 m: moved {along:.3f} m along the heading")
        assert -0.34 <= along <= -0.27 and abs(math.remainder(after[2] - before[2], 2 * math.pi)) < 0.05

        goal = NavGoal(goal_id="nav", x=-2.0, y=1.5, yaw=None, time_limit=120.0)
        assert (await stack.goal(ROBOT, goal)).accepted
        during = await bus.query(spin, NavSpin(goal_id="during"), NavGoalResponse, timeout=5.0)
        assert not during.accepted and "navigation goal nav is active" in during.reason, during
        canceled = await bus.query(keys.nav_cancel(ROBOT), NavCancel(goal_id="nav"), NavCancelResponse, timeout=5.0)
        assert canceled.canceled

        reply = await bus.query(keys.nav_result(ROBOT), NavResultRequest(goal_id="spin"), NavResultReply, timeout=5.0)
        assert reply.found and reply.status is not None and reply.status.state is NavState.SUCCEEDED
        assert stack.watch[ROBOT].collisions == 0
