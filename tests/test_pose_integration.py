"""The pose service as a process: the map frame from odometry, bad input, and the error bound
with drifting odometry over a long drive in the real simulator."""

from __future__ import annotations

import asyncio
import math
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT, stop_group, wait_matching
from test_nav_integration import Stack, spawn

from bus_schema import keys, world
from bus_schema.bus import Bus, Envelope
from bus_schema.messages import NavGoal, NavState, Odometry, RobotPose, SimTruth
from services.nav.geometry import compose


class TestPoseService:
    async def test_composes_the_start_pose_with_odometry_and_survives_bad_input(
        self, bus: Bus, proc_env: dict[str, str], tmp_path: Path
    ) -> None:
        """robot2 of 2 starts at (-3.5, -1): odom (1, 0.5, pi/2) maps to (-2.5, -0.5, pi/2), one pose
        per odometry message; malformed odometry is dropped without a crash."""
        proc = spawn(["services.pose", "--robot", "robot2", "--robots", "2", "--no-localise"], proc_env, tmp_path / "pose.log")
        try:
            alive = bus.alive(keys.ALL_ALIVE)
            await alive.wait_for(lambda t: keys.alive("pose-robot2") in t, 30)
            poses = bus.reliable(keys.pose("robot2"), RobotPose)
            # Our odometry reaches the service once its subscription matches; the router hands the
            # service our pose subscription before the odometry we send after declaring it.
            await wait_matching(bus, keys.odom("robot2"))
            bus.put_raw(keys.odom("robot2"), b'{"stamp": "nan"')
            bus.put_raw(keys.odom("robot2"), b'{"stamp": 1.0, "x": 1e9, "y": 0, "yaw": 0, "linear_x": 0, "angular_z": 0}')
            for i, (x, y, yaw) in enumerate([(0.0, 0.0, 0.0), (1.0, 0.5, math.pi / 2)]):
                msg = Odometry(stamp=0.02 * (i + 1), x=x, y=y, yaw=yaw, linear_x=0.0, angular_z=0.0)
                bus.publish(keys.odom("robot2"), msg)
            first = (await poses.recv(10)).msg
            second = (await poses.recv(10)).msg
            assert (first.stamp, first.x, first.y, first.yaw) == pytest.approx((0.02, -3.5, -1.0, 0.0))
            assert (second.stamp, second.x, second.y, second.yaw) == pytest.approx((0.04, -2.5, -0.5, math.pi / 2))
            assert second.localised
            assert proc.poll() is None
        finally:
            assert stop_group(proc) == 0

    def test_refuses_bad_arguments(self, proc_env: dict[str, str]) -> None:
        """A robot outside the fleet or an unparsable initial pose exits 2 with a reason."""
        for args in (["--robot", "robot3", "--robots", "2"], ["--robot", "robot1", "--initial-pose", "1,nan,0"]):
            cmd = [sys.executable, "-m", "services.pose", *args]
            done = subprocess.run(cmd, check=False, cwd=ROOT, env=proc_env, capture_output=True, timeout=60)
            assert done.returncode == 2
            assert b"--robot" in done.stderr or b"--initial-pose" in done.stderr


class TestLocalisationInTheSimulator:
    @pytest.mark.slow
    async def test_pose_error_stays_bounded_with_odometry_drift(self, bus: Bus, proc_env: dict[str, str], tmp_path: Path) -> None:
        """With --odom-noise 0.1 a 300 s tour of the arena keeps the published pose within 5 cm and
        3 degrees of the ground truth at every compared stamp, while raw odometry drifts off."""
        stack = Stack(bus, proc_env, tmp_path, 1)
        odom = bus.latest(keys.odom("robot1"), Odometry)
        drift = [0.0]

        def on_truth(env: Envelope[SimTruth]) -> None:
            o = odom.value
            if o is not None and abs(o.stamp - env.msg.stamp) < 1e-6:
                x, y, _ = compose(world.start_pose("robot1", 1), (o.x, o.y, o.yaw))
                drift[0] = max(drift[0], math.hypot(x - env.msg.robots[0].x, y - env.msg.robots[0].y))

        stack.truth.on_update.append(on_truth)
        try:
            await stack.start("--odom-noise", "0.1")
            tour = [(2.0, 2.0), (2.0, -2.0), (-2.0, -2.0), (0.0, 0.0), (-2.0, 2.0), (2.0, 0.0), (-3.5, 0.0)]
            i = 0
            loop = asyncio.get_running_loop()
            # Wall seconds: bounded, with room for the 150 s of sim time asserted below at 1.9x real
            # time (55 s gave 163 s of sim here, and 113 s with a mission running beside the test).
            deadline = loop.time() + 80.0
            sim_time = 0.0
            while sim_time < 300.0 and loop.time() < deadline:
                x, y = tour[i % len(tour)]
                goal_id = f"tour{i}"
                assert (await stack.goal("robot1", NavGoal(goal_id=goal_id, x=x, y=y, xy_tolerance=0.15))).accepted
                final = await stack.final("robot1", goal_id, 60)
                assert final.state is NavState.SUCCEEDED, final
                sim_time = final.stamp
                i += 1
            w = stack.watch["robot1"]
            print(f"[pose-figures] {sim_time:.0f} s sim, {i} goals: max error {w.max_pos_error:.3f} m / "
                  f"{math.degrees(w.max_yaw_error):.2f} deg over {w.compared} samples (odometry alone: {drift[0]:.3f} m); "
                  f"closest approach {w.min_clearance:.3f} m")
            assert sim_time >= 150.0  # at least half the mission even on a loaded machine
            assert w.compared > 10 * sim_time * 0.8
            assert w.max_pos_error < 0.05 and w.max_yaw_error < math.radians(3)
            assert w.collisions == 0
        finally:
            codes = stack.stop()
            assert all(c in (0, -15) for c in codes), codes
