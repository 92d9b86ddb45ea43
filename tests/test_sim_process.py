"""`python -m simulator` as a real process on the test router: it publishes every key, obeys
cmd_vel under pacing, exits 0 at --duration, and gives the same outcome at --speed max and 1."""

from __future__ import annotations

import asyncio
import base64
import math
import subprocess
import sys
from collections.abc import Iterable
from typing import Any

import cv2
import numpy as np
import pytest
from conftest import ROOT, stop_group, wait_matching, wait_token

from bus_schema import keys
from bus_schema.bus import Bus
from bus_schema.clock import Clock
from bus_schema.messages import (
    CameraFrame,
    ItemHolders,
    ItemList,
    ItemLog,
    ItemLogHistory,
    ItemLogHistoryRequest,
    LaserScan,
    MissionInfo,
    Odometry,
    SimTruth,
    Twist,
)
from bus_schema.messages import (
    Clock as ClockMsg,
)
from simulator.__main__ import build_parser, main, parse_settings


def start_simulator(env: dict[str, str], *args: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "simulator", *args],
        cwd=ROOT,
        env=env,
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )


async def wait_exit(proc: subprocess.Popen[bytes], timeout: float) -> int:
    return await asyncio.to_thread(proc.wait, timeout)


async def drive_paced(bus: Bus, clock: Clock, until: float, command: Any) -> None:
    """A deterministic paced driver: at every multiple of 0.1 s of sim time up to `until`,
    publish command(tick) for robot1 (ticks, not wake-up times, so the lag cannot leak in)."""
    await clock.wait_started(30)
    while clock.now < until - 1e-9:
        tick = round(math.floor(clock.now * 10 + 1e-6) / 10, 9)
        v, w = command(tick)
        bus.publish(keys.cmd_vel("robot1"), Twist(stamp=clock.now, linear_x=v, angular_z=w))
        await clock.sleep_until(min(until, round(tick + 0.1, 9)))


async def declared(witness: Bus, rels: Iterable[str], participant: str | None = None) -> None:
    """Wait until the router holds the test's subscriptions on `rels` (and its pace token):
    `witness`, another session, sees them, so the simulator, joining later, is told at once."""
    for rel in rels:
        await wait_matching(witness, rel)
    if participant is not None:
        await wait_token(witness, keys.alive_pace(participant))


class TestSimulatorProcess:
    async def test_publishes_every_key_obeys_cmd_vel_and_exits_at_duration(
        self, bus: Bus, bus2: Bus, proc_env: dict[str, str]
    ) -> None:
        """Two robots: robot1 driven at 0.2 m/s moves ~0.2 m per second, robot2 stays put,
        every simulator key carries data, and the process exits 0 with a final truth at 3 s."""
        subs = {
            "clock": bus.latest(keys.CLOCK, ClockMsg),
            "mission": bus.latest(keys.SIM_MISSION, MissionInfo),
            "truth": bus.latest(keys.SIM_TRUTH, SimTruth),
            "holders": bus.latest(keys.ITEM_HOLDERS, ItemHolders),
            "log": bus.latest(keys.ITEM_LOG, ItemLog),
        }
        per_robot: dict[str, Any] = {}
        for rid in ("robot1", "robot2"):
            per_robot[f"odom-{rid}"] = bus.latest(keys.odom(rid), Odometry)
            per_robot[f"scan-{rid}"] = bus.latest(keys.scan(rid), LaserScan)
            per_robot[f"items-{rid}"] = bus.latest(keys.items(rid), ItemList)
        alive = bus.alive(keys.alive("simulator"))
        clock = Clock(bus, participant="test-driver")  # paced: the simulator waits for us
        await declared(bus2, [sub.rel for sub in (*subs.values(), *per_robot.values())], "test-driver")
        proc = start_simulator(proc_env, "--robots", "2", "--duration", "3", "--speed", "max", "--seed", "4")
        try:
            await drive_paced(bus, clock, 2.0, lambda t: (0.2, 0.0))
            odom = await per_robot["odom-robot1"].first(5)
            moved_at = odom.stamp
            assert keys.alive("simulator") in alive.tokens
            # Paced by us, the simulator waits at about 2 s: its item log history pages by stamp.
            history = await bus.query(
                keys.SIM_ITEM_LOG_HISTORY, ItemLogHistoryRequest(after=1.0, limit=5), ItemLogHistory, timeout=5.0
            )
            assert [m.stamp for m in history.items] == pytest.approx([1.1, 1.2, 1.3, 1.4, 1.5]) and history.more
            await clock.sleep_until(3.0)
            assert await wait_exit(proc, 30) == 0
        finally:
            stop_group(proc)
        # Commands ran from about t=0 to 2.0 (+ the 0.5 s command timeout), at 0.2 m/s.
        assert moved_at >= 1.9
        final1 = per_robot["odom-robot1"].value
        assert final1.x == pytest.approx(0.2 * 2.5, abs=0.03)
        assert final1.y == pytest.approx(0.0, abs=1e-6)
        assert per_robot["odom-robot2"].value.x == 0.0
        for name, sub in {**subs, **per_robot}.items():
            assert sub.value is not None, name
        truth = subs["truth"].value
        assert truth.stamp == pytest.approx(3.0)
        assert [r.robot_id for r in truth.robots] == ["robot1", "robot2"]
        assert truth.robots[0].x == pytest.approx(-3.5 + final1.x, abs=1e-6)
        assert sorted(c.index for c in truth.clusters) == list(range(6))
        assert {i.cluster for i in truth.items} == set(range(6))
        assert len(subs["holders"].value.data) == 2
        assert subs["mission"].value.seed == 4 and subs["mission"].value.robots == 2
        scan = per_robot["scan-robot1"].value
        assert len(scan.ranges) == 360 and scan.angle_min == 0.0

    async def test_a_hung_follower_is_passed_over_and_the_loop_waiting_for_its_clock_is_not(
        self, bus: Bus, bus2: Bus, proc_env: dict[str, str]
    ) -> None:
        """Lock step: a follower (its acks say `follows`) that stops acking holds the clock for
        the stall timeout only; the leader, waiting for the stamp the follower holds, is never
        skipped for it, and the mission runs to its end."""
        truth = bus.latest(keys.SIM_TRUTH, SimTruth)
        leader = Clock(bus, participant="test-leader")
        follower = Clock(bus, participant="test-follower", follows=True)
        await declared(bus2, [keys.SIM_TRUTH, keys.CLOCK], "test-leader")
        await wait_token(bus2, keys.alive_pace("test-follower"))
        proc = start_simulator(proc_env, "--duration", "1", "--speed", "max", "--lag", "0", "--stall-timeout", "0.5")

        async def lead() -> None:  # a 20 Hz driver, as the nav planner
            await leader.wait_started(30)
            while leader.now < 1.0 - 1e-9:
                tick = round(math.floor(leader.now * 20 + 1e-6) / 20, 9)
                bus.publish(keys.cmd_vel("robot1"), Twist(stamp=leader.now, linear_x=0.2, angular_z=0.0))
                await leader.sleep_until(min(1.0, round(tick + 0.05, 9)))

        async def follow() -> None:  # acks its tick of 0.05, then hangs
            await follower.wait_started(30)
            await follower.sleep_until(0.05)
            await asyncio.Event().wait()

        hung = asyncio.create_task(follow())
        try:
            await lead()
            assert await wait_exit(proc, 30) == 0
        finally:
            hung.cancel()
            stop_group(proc)
        assert proc.stderr is not None
        stderr = proc.stderr.read().decode()
        assert "paced participant test-follower stalled" in stderr, stderr[-2000:]
        assert "test-leader stalled" not in stderr, stderr[-2000:]
        assert truth.value is not None and truth.value.stamp == pytest.approx(1.0)
        assert truth.value.robots[0].x > -3.5 + 0.1  # it drove

    async def test_speed_max_and_speed_one_give_the_same_outcome(self, bus: Bus, bus2: Bus, proc_env: dict[str, str]) -> None:
        """With lag 0 a deterministic paced driver ends at the same pose at either speed."""
        poses = []
        for speed in ("max", "1"):
            truth = bus.latest(keys.SIM_TRUTH, SimTruth)
            clock = Clock(bus, participant=f"test-driver-{speed}")
            await declared(bus2, [keys.SIM_TRUTH, keys.CLOCK], f"test-driver-{speed}")
            proc = start_simulator(proc_env, "--duration", "2", "--speed", speed, "--lag", "0", "--seed", "2")
            try:
                await drive_paced(bus, clock, 2.0, lambda t: (0.2, 1.2 * math.sin(2.0 * t)))
                await clock.sleep_until(2.0)
                assert await wait_exit(proc, 30) == 0
            finally:
                stop_group(proc)
            final = truth.value
            assert final is not None and final.stamp == pytest.approx(2.0)
            poses.append((final.robots[0].x, final.robots[0].y, final.robots[0].yaw))
            truth.close()
        assert poses[0] == pytest.approx(poses[1], abs=1e-9)
        assert poses[0][0] > -3.5 + 0.2  # it did drive


class TestRenderMode:
    async def test_render_camera_publishes_frames_and_detections(self, bus: Bus, bus2: Bus, proc_env: dict[str, str]) -> None:
        """--camera render --publish-frames sends 640 x 480 JPEG frames and ItemLists."""
        frames = bus.reliable(keys.camera("robot1"), CameraFrame)
        items = bus.latest(keys.items("robot1"), ItemList)
        await declared(bus2, [keys.camera("robot1"), keys.items("robot1")])
        proc = start_simulator(
            proc_env, "--camera", "render", "--publish-frames", "--camera-rate", "5", "--duration", "0.5", "--speed", "max"
        )
        try:
            frame = (await frames.recv(60)).msg
            assert await wait_exit(proc, 60) == 0
        finally:
            stop_group(proc)
        image = cv2.imdecode(np.frombuffer(base64.b64decode(frame.jpeg_base64), dtype=np.uint8), cv2.IMREAD_COLOR)
        assert image.shape == (480, 640, 3) and (frame.width, frame.height) == (640, 480)
        assert items.value is not None


class TestCommandLine:
    @pytest.mark.parametrize(
        "argv",
        [
            ["--duration", "0"],
            ["--duration", "-5"],
            ["--robots", "4"],
            ["--robots", "0"],
            ["--speed", "0"],
            ["--speed", "fast"],
            ["--speed", "nan"],
            ["--camera", "hd"],
            ["--camera-rate", "0"],
            ["--odom-noise", "-0.1"],
            ["--odom-noise", "0.9"],
            ["--wheel-accel", "-1"],
            ["--lidar-noise", "-0.01"],
            ["--lidar-noise", "nan"],
            ["--lag", "-1"],
            ["--stall-timeout", "0"],
            ["--publish-frames"],
        ],
    )
    def test_bad_values_are_refused(self, argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
        """Each bad flag exits 2 with a message naming the problem."""
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
        assert "error" in capsys.readouterr().err

    @pytest.mark.parametrize(
        ("argv", "message"),
        [
            (["--wheel-accel", "-1"], "--wheel-accel must be >= 0 m/s² (0 = unlimited), got -1.0"),
            (["--lidar-noise", "-0.01"], "--lidar-noise must be >= 0 m (0 = exact ranges), got -0.01"),
            (["--lidar-noise", "inf"], "--lidar-noise must be a finite number, got inf"),
            (["--wheel-accel", "fast"], "argument --wheel-accel: invalid float value: 'fast'"),
        ],
    )
    def test_bad_dynamics_are_refused_with_their_reason(
        self, argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
    ) -> None:
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
        assert message in capsys.readouterr().err

    def test_the_dynamics_default_to_the_gazebo_models(self) -> None:
        """Unless told, the wheels are limited to 1.0 m/s² and the lidar has 0.01 m of noise; 0 turns either off."""
        parser = build_parser()
        settings = parse_settings(parser, parser.parse_args([]))
        assert (settings.wheel_accel, settings.lidar_noise) == (1.0, 0.01)
        settings = parse_settings(parser, parser.parse_args(["--wheel-accel", "0", "--lidar-noise", "0"]))
        assert (settings.wheel_accel, settings.lidar_noise) == (0.0, 0.0)
