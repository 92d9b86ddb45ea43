"""Relocalisation on the bus: the real simulator, pose service and nav planner on a real zenoh router
on loopback. A robot carried off (`sim/teleport`) with its odometry unbroken is found again, and
`{robot}/pose/initial` sets the pose, refuses what it cannot apply, and relocalises on request."""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from conftest import wait_queryable
from test_nav_integration import Stack

from bus_schema import keys
from bus_schema.bus import Bus, Envelope
from bus_schema.messages import InitialPose, InitialPoseResponse, RobotPose, SimTruth, Teleport, TeleportResponse
from deploy.fuzz import query_raw

ROBOT = "robot1"
# Sim seconds from the kidnapping (or the wrong initial pose) to a pose back within TOLERANCE:
# lost_scans (10) refused scans at 5 Hz declare the robot lost after 2 s, and the particle filter
# converges in 5 to 20 scans (1 to 4 s here) while the robot stands; 8 s leaves room for a
# slow convergence without letting a filter that never converges pass.
RECOVERY = 8.0
TOLERANCE = 0.2  # [m] of the truth
HOLD = 2.0  # [sim s] the pose must stay within TOLERANCE after it recovered
SIM_ARGS = ("--odom-noise", "0.02", "--lag", "0", "--stall-timeout", "10")  # the exact lock step: no scan skipped


@dataclass
class Sample:
    stamp: float  # [sim s]
    error: float  # [m] published pose to truth
    localised: bool


@dataclass
class Tracker:
    """Published poses paired with the ground truth of the same stamp (10 Hz)."""

    samples: list[Sample] = field(default_factory=list)
    poses: dict[float, RobotPose] = field(default_factory=dict)
    truths: dict[float, tuple[float, float]] = field(default_factory=dict)
    changed: asyncio.Event = field(default_factory=asyncio.Event)

    def on_pose(self, env: Envelope[RobotPose]) -> None:
        truth = self.truths.pop(env.msg.stamp, None)
        if truth is None:
            self.poses[env.msg.stamp] = env.msg
            if len(self.poses) > 500:
                self.poses.pop(next(iter(self.poses)))
        else:
            self._pair(env.msg, truth)

    def on_truth(self, env: Envelope[SimTruth]) -> None:
        r = next(r for r in env.msg.robots if r.robot_id == ROBOT)
        pose = self.poses.pop(env.msg.stamp, None)
        if pose is None:
            self.truths[env.msg.stamp] = (r.x, r.y)
            if len(self.truths) > 100:
                self.truths.pop(next(iter(self.truths)))
        else:
            self._pair(pose, (r.x, r.y))

    def _pair(self, pose: RobotPose, truth: tuple[float, float]) -> None:
        self.samples.append(Sample(pose.stamp, math.hypot(pose.x - truth[0], pose.y - truth[1]), pose.localised))
        self.changed.set()

    async def recovery(self, since: float, wall_timeout: float = 90.0) -> tuple[float, bool]:
        """(sim seconds after `since` until the pose is localised within TOLERANCE and stays so for
        HOLD, whether a not-localised pose came out meanwhile); inf when it has not within RECOVERY."""
        loop = asyncio.get_running_loop()
        end = loop.time() + wall_timeout
        while loop.time() < end:
            after = [s for s in self.samples if s.stamp > since]
            ok = [s.localised and s.error < TOLERANCE for s in after]
            for i, s in enumerate(after):
                if s.stamp - since > RECOVERY:
                    return math.inf, not all(x.localised for x in after)
                if ok[i] and after[-1].stamp >= s.stamp + HOLD and all(ok[i:]):
                    return s.stamp - since, not all(x.localised for x in after[:i])
            self.changed.clear()
            try:
                await asyncio.wait_for(self.changed.wait(), max(0.1, end - loop.time()))
            except TimeoutError:
                break
        return math.inf, False

    async def after(self, since: float, wall_timeout: float = 30.0) -> Sample:
        """The first sample stamped after `since`."""
        loop = asyncio.get_running_loop()
        end = loop.time() + wall_timeout
        while (found := next((s for s in self.samples if s.stamp > since), None)) is None:
            self.changed.clear()
            await asyncio.wait_for(self.changed.wait(), max(0.1, end - loop.time()))
        return found


async def start(bus: Bus, proc_env: dict[str, str], tmp_path: Path) -> tuple[Stack, Tracker]:
    stack = Stack(bus, proc_env, tmp_path, 1)
    tracker = Tracker()
    stack.pose[ROBOT].on_update.append(tracker.on_pose)
    stack.truth.on_update.append(tracker.on_truth)
    await stack.start(*SIM_ARGS, duration=300.0)
    await wait_queryable(bus, keys.SIM_TELEPORT)
    await wait_queryable(bus, keys.pose_initial(ROBOT))
    await tracker.after(1.0)  # tracking at home
    assert all(s.localised and s.error < 0.05 for s in tracker.samples)
    return stack, tracker


@pytest.mark.slow
class TestKidnappedRobot:
    async def test_the_pose_recovers_within_the_stated_time(self, bus: Bus, proc_env: dict[str, str], tmp_path: Path) -> None:
        """With 2 % odometry noise, robot1 is carried from home 4.1 m to (0, -2, 1) with its odometry
        unbroken; its published pose goes not localised (lost) and is back within 0.2 m of the truth
        within RECOVERY (8) sim seconds, staying there."""
        stack, tracker = await start(bus, proc_env, tmp_path)
        try:
            reply = await bus.query(keys.SIM_TELEPORT, Teleport(robot_id=ROBOT, x=0.0, y=-2.0, yaw=1.0), TeleportResponse)
            assert reply.accepted, reply.reason
            took, lost_seen = await tracker.recovery(reply.stamp)
            print(f"[relocalise-figures] kidnapped at sim {reply.stamp:.2f} s: within {TOLERANCE} m again after {took:.2f} sim s")
            assert lost_seen, "the kidnapped robot's pose never went out as not localised"
            assert took <= RECOVERY
        finally:
            codes = stack.stop()
            assert all(c in (0, -15) for c in codes), codes

    async def test_teleport_refuses_blocked_poses_and_unknown_robots(
        self, bus: Bus, proc_env: dict[str, str], tmp_path: Path
    ) -> None:
        """sim/teleport refuses with a reason, and BAD_REQUEST for a malformed payload; the robot stays tracked."""
        stack, tracker = await start(bus, proc_env, tmp_path)
        try:
            for request, reason in ((Teleport(robot_id="robot3", x=0.0, y=0.0, yaw=0.0), "no robot robot3"),
                                    (Teleport(robot_id=ROBOT, x=-1.0, y=-1.0, yaw=0.0), "would touch")):  # fmt: skip
                reply = await bus.query(keys.SIM_TELEPORT, request, TeleportResponse)
                assert not reply.accepted and reason in reply.reason
            assert await query_raw(bus, keys.SIM_TELEPORT, b'{"robot_id": "robot1", "x": "nan"}') == "BAD_REQUEST"
            last = tracker.samples[-1].stamp
            await tracker.after(last + 1.0)
            assert all(s.localised and s.error < 0.05 for s in tracker.samples)
        finally:
            codes = stack.stop()
            assert all(c in (0, -15) for c in codes), codes


@pytest.mark.slow
class TestInitialPoseQueryable:
    async def test_sets_refuses_and_relocalises(self, bus: Bus, proc_env: dict[str, str], tmp_path: Path) -> None:
        """A malformed request gets BAD_REQUEST and a pose in an obstacle a refusal, both changing nothing;
        a wrong pose is applied at once (published there), found wrong and corrected within RECOVERY;
        global localisation goes not localised and recovers within RECOVERY."""
        stack, tracker = await start(bus, proc_env, tmp_path)
        rel = keys.pose_initial(ROBOT)
        try:
            assert await query_raw(bus, rel, b'{"x": 1.0, "y": 2.0}') == "BAD_REQUEST"  # no yaw
            assert await query_raw(bus, rel, b'{"global_localisation": true, "x": 1.0}') == "BAD_REQUEST"
            refused = await bus.query(rel, InitialPose(x=1.0, y=1.0, yaw=0.0), InitialPoseResponse)
            assert not refused.accepted and "not a free cell" in refused.reason

            wrong = await bus.query(rel, InitialPose(x=0.0, y=2.0, yaw=0.0), InitialPoseResponse)
            assert wrong.accepted, wrong.reason
            jumped = await tracker.after(wrong.stamp)
            assert jumped.error > 3.0  # published where it was told (home is 3.5 m away)
            took, lost_seen = await tracker.recovery(wrong.stamp)
            print(f"[relocalise-figures] wrong initial pose at sim {wrong.stamp:.2f} s: corrected after {took:.2f} sim s")
            assert lost_seen and took <= RECOVERY

            found = await bus.query(rel, InitialPose(global_localisation=True), InitialPoseResponse)
            assert found.accepted, found.reason
            took, lost_seen = await tracker.recovery(found.stamp)
            print(f"[relocalise-figures] global localisation at sim {found.stamp:.2f} s: found after {took:.2f} sim s")
            assert lost_seen and took <= RECOVERY
        finally:
            codes = stack.stop()
            assert all(c in (0, -15) for c in codes), codes
