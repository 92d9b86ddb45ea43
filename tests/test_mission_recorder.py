"""The recorder: pure scene helpers, and the process writing a verifiable rrd that survives a crash."""

from __future__ import annotations

import asyncio
import base64
import math
import signal
import subprocess
import sys
from pathlib import Path
from typing import ClassVar

import cv2
import numpy as np
import pytest
import zenoh
from conftest import ROOT, stop_group, wait_matching

from bus_schema import keys, registry, world
from bus_schema.bus import Bus
from bus_schema.messages import (
    CameraFrame,
    Colour,
    FsmState,
    Item,
    ItemList,
    ItemLog,
    ItemTruth,
    LaserScan,
    NavPlan,
    RobotPose,
    RobotTruth,
    SimTruth,
)
from services.recorder.recorder import READER, Recorder, RecorderSettings, subscriptions
from services.recorder.scene import Throttle, Trail, body_centre, robot_of, scan_points


def rerun(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "rerun", *args], capture_output=True, text=True, timeout=60, check=False)


def start_recorder(out: Path, env: dict[str, str]) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "services.recorder", "--out", str(out), "--robots", "2"],
        cwd=ROOT, env=env, start_new_session=True, stderr=subprocess.PIPE,
    )  # fmt: skip


TRAFFIC = (
    keys.pose_10hz("robot1"), keys.pose_10hz("robot2"), keys.SIM_TRUTH, keys.scan("robot1"), keys.items("robot1"),
    keys.nav_plan("robot1"), keys.camera("robot1"), keys.ITEM_LOG, keys.state("robot1"),
)  # fmt: skip


async def recorder_subscribed(bus: Bus) -> None:
    """Wait until every key of `publish_mission_traffic` matches the recorder's subscriptions."""
    for rel in TRAFFIC:
        await wait_matching(bus, rel)


def publish_mission_traffic(bus: Bus, t0: float, marker: str) -> None:
    """One of every message the recorder records, at sim times from t0."""
    jpeg = cv2.imencode(".jpg", np.zeros((48, 64, 3), np.uint8))[1].tobytes()
    for k in range(5):
        t = t0 + 0.5 * k
        bus.publish(keys.pose_10hz("robot1"), RobotPose(stamp=t, x=-3.5 + 0.1 * k, y=0.0, yaw=0.1 * k))
        bus.publish(keys.pose_10hz("robot2"), RobotPose(stamp=t, x=-3.5, y=1.0, yaw=0.0))
        bus.publish(
            keys.SIM_TRUTH,
            SimTruth(
                stamp=t,
                robots=[RobotTruth(robot_id="robot1", x=-3.5 + 0.1 * k, y=0.0, yaw=0.1 * k)],
                items=[ItemTruth(item_id=0, colour=Colour.BLUE, value=15, x=1.5, y=0.5, cluster=0)],
                score=5 * k,
            ),
        )
        bus.publish(
            keys.scan("robot1"),
            LaserScan(stamp=t, angle_min=0.0, angle_increment=2 * math.pi / 360, range_min=0.12, range_max=3.5,
                      ranges=[1.0] * 180 + [None] * 180),
        )  # fmt: skip
        bus.publish(keys.items("robot1"), ItemList(stamp=t, items=[Item(x=10, y=-5, diameter=30, colour=Colour.RED, value=5)]))
        bus.publish(keys.nav_plan("robot1"), NavPlan(stamp=t, goal_id=f"g{k}", points=[(-3.5, 0.0), (-2.0, 0.5)]))
        bus.publish(keys.camera("robot1"), CameraFrame(stamp=t, width=64, height=48, jpeg_base64=base64.b64encode(jpeg).decode()))
        bus.publish(
            keys.ITEM_LOG,
            ItemLog(stamp=t, red_count=k, green_count=0, blue_count=0, total_count=k, red_value=5 * k, green_value=0,
                    blue_value=0, total_value=5 * k),
        )  # fmt: skip
    state = FsmState(stamp=t0 + 2, robot_id="robot1", state="NAVIGATING", previous="CHECK_ITEMS", reason=marker)
    bus.publish(keys.state("robot1"), state)
    bus.put_raw(keys.pose_10hz("robot1"), b'{"stamp": -1}')


class TestScene:
    def test_scan_points_land_on_the_map(self) -> None:
        """For a robot facing +y, the forward ray lands north of the lidar and the right-hand ray east;
        rays without a return or under range_min are dropped."""
        scan = LaserScan(stamp=0.0, angle_min=0.0, angle_increment=math.pi / 2, range_min=0.12, range_max=3.5,
                         ranges=[1.0, None, 0.05, 2.0])  # fmt: skip
        points = scan_points(scan, 1.0, 2.0, math.pi / 2)
        assert points.shape == (2, 3)
        lidar_y = 2.0 + world.LIDAR_POSITION[0]
        assert points[0][:2] == pytest.approx((1.0, lidar_y + 1.0), abs=1e-6)
        assert points[1][:2] == pytest.approx((3.0, lidar_y), abs=1e-6)

    def test_body_centre_is_behind_the_origin(self) -> None:
        """The body box centre sits 0.064 m behind the robot origin."""
        assert body_centre(0.0, 0.0, 0.0)[:2] == pytest.approx((-0.064, 0.0))

    def test_trail_is_bounded_and_sparse(self) -> None:
        """Trails keep at most maxlen points and skip positions closer than min_step."""
        trail = Trail(maxlen=3, min_step=0.1)
        assert trail.add(0.0, 0.0) and not trail.add(0.05, 0.0)
        for x in (0.2, 0.4, 0.6):
            trail.add(x, 0.0)
        assert [p[0] for p in trail.points] == [0.2, 0.4, 0.6]

    def test_throttle(self) -> None:
        """A throttle passes one event per period per key and re-arms on a jump back in time."""
        throttle = Throttle(1.0)
        assert throttle("a", 0.0) and not throttle("a", 0.5) and throttle("b", 0.5) and throttle("a", 1.0)
        assert throttle("a", 0.2)

    def test_robot_of(self) -> None:
        """The robot id is the first chunk of a per-robot key."""
        assert robot_of("robot2/nav/plan") == "robot2"


class TestSubscriptions:
    # What the recorder subscribed to before its keys came from the registry.
    BEFORE: ClassVar[set[str]] = {"*/pose_10hz", "sim/truth", "*/nav/plan", "*/scan", "robot1/items", "robot2/items",
                                  "*/camera", "*/state", "item_log"}  # fmt: skip

    def test_the_recorder_reads_what_the_registry_says_it_reads(self) -> None:
        """Its subscriptions are the keys it had before, and they match a mission's keys of exactly the
        topics that list it as a reader, every robot's."""
        robots = ("robot1", "robot2")
        subs = [zenoh.KeyExpr(keys.absolute(rel)) for rel, _ in subscriptions(robots)]
        assert {str(k).removeprefix("auro/") for k in subs} == self.BEFORE
        for entry in registry.topics():
            concrete = registry.instances(entry, robots)
            matched = [rel for rel in concrete if any(s.intersects(zenoh.KeyExpr(keys.absolute(rel))) for s in subs)]
            expected = concrete if READER in entry.readers else []
            assert matched == expected, entry.key

    async def test_start_subscribes_to_each_key_with_its_registry_type(self, bus: Bus, tmp_path: Path) -> None:
        """Recorder.start subscribes to the registry's keys, each decoded as the registry's message type,
        poses first."""
        recorder = Recorder(bus, RecorderSettings(out=tmp_path, robots=2))
        made: list[tuple[str, type]] = []
        recorder.subscribe = lambda rel, message_type, _handler: made.append((rel, message_type))  # type: ignore[method-assign]
        try:
            recorder.start()
        finally:
            recorder.close()
        assert sorted(made, key=str) == sorted(subscriptions(("robot1", "robot2")), key=str)
        # The order of before, too: a drain dispatches in it, and scans are drawn from the latest pose.
        assert [rel for rel, _ in made] == ["*/pose_10hz", "sim/truth", "*/nav/plan", "*/scan", "robot1/items", "robot2/items",
                                            "*/camera", "*/state", "item_log"]  # fmt: skip
        by_key = {registry.lookup(rel.replace("*", "robot1")): message_type for rel, message_type in made}
        assert all(entry is not None and entry.message is message_type for entry, message_type in by_key.items())


class TestRecorderProcess:
    async def test_recording_verifies_and_survives_a_crash(self, bus: Bus, proc_env: dict[str, str], tmp_path: Path) -> None:
        """Data recorded before a SIGKILL is still in the verified recording after a restart and a clean stop."""
        alive = bus.alive(keys.alive("recorder"))
        proc = start_recorder(tmp_path, proc_env)
        try:
            await alive.wait_for(lambda t: keys.alive("recorder") in t, timeout=20)
            await recorder_subscribed(bus)
            publish_mission_traffic(bus, 1.0, "before-crash")
            await _wait_file_growth(tmp_path / "recording.rrd")
        finally:
            proc.send_signal(signal.SIGKILL) if proc.poll() is None else None
            proc.wait(10)
            if proc.stderr is not None:
                proc.stderr.close()  # the killed process's pipe (an unclosed one is a ResourceWarning, an error here)
        await alive.wait_for(lambda t: keys.alive("recorder") not in t, timeout=20)

        proc = start_recorder(tmp_path, proc_env)
        try:
            await alive.wait_for(lambda t: keys.alive("recorder") in t, timeout=20)
            await recorder_subscribed(bus)
            publish_mission_traffic(bus, 10.0, "after-restart")
            await _wait_file_growth(tmp_path / "recording.rrd")  # received and written before the stop
        finally:
            code = stop_group(proc)
        assert code == 0, proc.stderr.read().decode() if proc.stderr else ""

        dump = verified_dump(tmp_path)
        assert "before-crash" in dump and "after-restart" in dump
        for entity in ("/world/arena/walls", "/world/robots/robot1/scan", "/world/robots/robot1/plan",
                       "/world/truth/items", "/robots/robot1/camera/image", "/score/total_value",
                       "/robots/robot1/camera/detections", "/world/robots/robot2/estimate"):  # fmt: skip
            assert entity in dump, entity


def verified_dump(out: Path) -> str:
    """The verbose dump of out/recording.rrd after asserting that it verifies and no parts are left."""
    path = out / "recording.rrd"
    verify = rerun("rrd", "verify", str(path))
    assert verify.returncode == 0, verify.stderr
    assert not list(out.glob("recording.part-*.rrd"))
    return rerun("rrd", "print", "-vvv", str(path)).stdout


async def _wait_file_growth(path: Path, timeout: float = 10.0) -> None:
    """Wait until the batcher has flushed something past the file's header (polls: files have no events)."""
    deadline = asyncio.get_running_loop().time() + timeout
    while asyncio.get_running_loop().time() < deadline:
        if _size(path) > 20_000:
            await asyncio.sleep(1.0)  # one more flush tick
            return
        await asyncio.sleep(0.1)
    raise TimeoutError(f"{path} stayed at {_size(path)} bytes")


def _size(path: Path) -> int:
    return path.stat().st_size if path.exists() else 0
