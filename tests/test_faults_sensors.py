"""A nav planner that loses its scans or its pose stops the robot and says so in its log.

The real nav planner process runs against a scripted world on the bus (clock, odometry, pose,
scans); it gets a goal and drives; then scans stop (then, separately, pose and odometry stop) and
its cmd_vel must drop to zero with a log line naming the cause.
"""

from __future__ import annotations

import asyncio
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT, stop_group, wait_matching

from bus_schema import keys
from bus_schema.bus import Bus
from bus_schema.messages import Clock, LaserScan, NavGoal, NavGoalResponse, Odometry, RobotPose, Twist

pytestmark = [pytest.mark.faults, pytest.mark.timeout(300)]


class World:
    """A robot parked at the start pose: clock at 100 Hz of sim time, odom/pose 50 Hz, scans 5 Hz."""

    def __init__(self, bus: Bus) -> None:
        self.bus = bus
        self.t = 0.0
        self.scans = True
        self.poses = True

    async def run(self, seconds: float) -> None:
        for _ in range(round(seconds / 0.01)):
            self.t = round(self.t + 0.01, 2)
            step = round(self.t * 100)
            if self.poses and step % 2 == 0:
                self.bus.publish(keys.odom("robot1"), Odometry(stamp=self.t, x=0.0, y=0.0, yaw=0.0, linear_x=0.0, angular_z=0.0))
                self.bus.publish(keys.pose("robot1"), RobotPose(stamp=self.t, x=-3.5, y=0.0, yaw=0.0))
            if self.scans and step % 20 == 0:
                self.bus.publish(keys.scan("robot1"), LaserScan(stamp=self.t, angle_min=0.0, angle_increment=0.0175,
                                                                range_min=0.12, range_max=3.5, ranges=[None] * 360))  # fmt: skip
            self.bus.publish(keys.CLOCK, Clock(stamp=self.t))
            await asyncio.sleep(0.004)


def start_nav_planner(log_path: Path, env: dict[str, str]) -> subprocess.Popen[bytes]:
    with log_path.open("wb") as log_file:
        return subprocess.Popen(
            [sys.executable, "-m", "services.nav_planner", "--robot", "robot1", "--robots", "1"],
            cwd=ROOT, env=env, start_new_session=True, stdout=log_file, stderr=subprocess.STDOUT,
        )  # fmt: skip


def moving(cmds: list[Twist], since: float) -> bool:
    recent = [c for c in cmds if c.stamp >= since]
    return bool(recent) and any(abs(c.linear_x) > 0.01 or abs(c.angular_z) > 0.01 for c in recent)


class TestNavPlannerBlind:
    async def test_lost_scans_then_lost_pose_stop_the_robot_with_a_reason(
        self, bus: Bus, proc_env: dict[str, str], tmp_path: Path
    ) -> None:
        """Scans stop: zero cmd_vel and 'no scan' logged; scans back: drives; pose stops: zero and 'pose is stale'."""
        log_path = tmp_path / "nav.log"
        proc = start_nav_planner(log_path, proc_env)
        cmds: list[Twist] = []
        bus.latest(keys.cmd_vel("robot1"), Twist).on_update.append(lambda env: cmds.append(env.msg))
        alive = bus.alive(keys.alive("nav_planner-robot1"))
        try:
            await alive.wait_for(bool, 60)
            for rel in (keys.CLOCK, keys.odom("robot1"), keys.pose("robot1"), keys.scan("robot1")):  # what World sends
                await wait_matching(bus, rel)
            world = World(bus)
            await world.run(1.0)
            goal = NavGoal(goal_id="g1", x=-1.0, y=0.0, xy_tolerance=0.25)
            assert (await bus.query(keys.nav_goal("robot1"), goal, NavGoalResponse, timeout=5)).accepted
            await world.run(1.0)
            assert moving(cmds, world.t - 0.5), "the planner does not drive towards the goal"

            world.scans = False
            await world.run(2.0)
            assert not moving(cmds, world.t - 0.5), "still driving without scans"
            world.scans = True
            await world.run(1.0)
            assert moving(cmds, world.t - 0.5), "did not resume when scans came back"

            world.poses = False
            await world.run(7.0)
            assert not moving(cmds, world.t - 0.5), "still driving without a pose"
        finally:
            stop_group(proc)
        text = log_path.read_text()
        assert "no scan for" in text and "scans are back" in text
        assert "pose is stale or missing: stopping" in text
