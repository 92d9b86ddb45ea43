"""The collision monitor end to end (issue 16 item 3): the real router, simulator, pose service and
nav planner, a goal that asks the robot to drive its front up against an obstacle, judged by the
simulator's ground-truth clearance (which robot logic never reads)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from test_nav_integration import Stack

from bus_schema import world
from bus_schema.bus import Bus
from bus_schema.messages import NavGoal, NavState

STOP_DISTANCE = 0.2  # [m] the test's stop zone ahead of the body, wider than the goal leaves
STOP_MARGIN = 0.15  # [m] ... beside it, which no rotation (the spin recovery) may cross
CYLINDER = (-1.0, -1.0, 0.25)  # the obstacle straight ahead of robot2's start (-3.5, -1), x y r [m]
FRONT = world.BODY_OFFSET_X + world.BODY_SIZE[0] / 2  # the body's front face ahead of the origin [m]


@pytest.mark.slow
async def test_the_monitor_keeps_the_body_out_of_the_stop_zone(bus: Bus, proc_env: dict[str, str], tmp_path: Path) -> None:
    """robot2 is sent to a goal whose pose puts its front 0.06 m from the cylinder ahead (the
    navigator's own footprint check allows that): the monitor stops it with the body outside the
    test's stop zone (0.2 m ahead, 0.15 m beside, which no rotation may cross), less braking: the
    body's clearance stays above 0.12 m, where the goal alone would leave at most 0.11 m; it never touches, and the
    goal ends (not reached) within its time limit."""
    params = tmp_path / "params.yaml"
    params.write_text(f"nav_planner:\n  collision_monitor:\n    stop_distance: {STOP_DISTANCE}\n"
                      f"    stop_margin: {STOP_MARGIN}\n    slowdown_distance: 0.35\n", encoding="utf-8")  # fmt: skip
    env = dict(proc_env, AURO_PARAMS=str(params))
    stack = Stack(bus, env, tmp_path, 2)
    try:
        await stack.start()
        cx, cy, r = CYLINDER
        goal_x = cx - r - FRONT - 0.06
        goal = NavGoal(goal_id="at-cylinder", x=goal_x, y=cy, yaw=None, xy_tolerance=0.05, time_limit=40.0)
        assert (await stack.goal("robot2", goal)).accepted
        final = await stack.final("robot2", "at-cylinder", 150)
        assert final.state is not NavState.SUCCEEDED, final
        assert final.stamp < 60.0, final
        truth = await stack.truth_after(final.stamp)
        x, y, _ = stack.robot_truth(truth, "robot2")
        w = stack.watch["robot2"]
        print(f"[monitor-figures] robot2 stopped at ({x:.3f}, {y:.3f}), front {math.hypot(cx - x, cy - y) - r - FRONT:.3f} m "
              f"from the cylinder, closest approach {w.min_clearance:.3f} m, contacts {w.collisions}")  # fmt: skip
        assert w.collisions == 0
        assert w.min_clearance > min(STOP_DISTANCE, STOP_MARGIN) - 0.03, w.min_clearance
        assert math.hypot(cx - x, cy - y) > r + FRONT + STOP_DISTANCE - 0.03
    finally:
        codes = stack.stop()
    assert all(c in (0, -15) for c in codes), codes
