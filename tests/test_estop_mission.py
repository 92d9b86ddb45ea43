"""Emergency stop on a running mission: every robot halts within 0.1 s of sim time beyond the time
its wheels need to brake, stays still while it is engaged, and navigation and the mission resume
after release.

The stop latency is measured from the simulator's own odometry twist (50 Hz): from the sim time
the simulator received the stop at (its log line) to the first odometry sample of each robot with
zero twist. The wheels brake at the Gazebo model's limit (world.DEFAULT_WHEEL_ACCELERATION, at the
rim), so a robot needs its fastest wheel's rim speed / 1.0 m/s² to stop: up to 0.26 s driving
straight at full speed; that braking time, from the robot's twist when the stop arrived, is added
to the bound. The time the message spends on the bus is sim time too at `--speed max` (20 ms of
delivery is 0.2 s of sim time at 10x), so the latency from sending is printed, not bounded. The
stop is sent as `auro estop` sends it (`publish_estop`), which returns the simulator's
acknowledgement; the nav planners report ACTIVE / ESTOP for the goals it pauses.
"""

from __future__ import annotations

import asyncio
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from conftest import free_port

from bus_schema import keys, world
from bus_schema.bus import Bus, Envelope
from bus_schema.messages import EStopState, NavReason, NavState, NavStatus, Odometry, SimTruth
from bus_schema.world import robot_ids
from deploy.chaos import ChaosOptions, run_chaos
from deploy.cli import publish_estop
from deploy.progress import MissionMonitor
from simulator.kinematics import wheel_speeds

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

ROBOTS = 2
STOP_BOUND = 0.1  # [sim s] beyond the wheels' braking time


def braking_time(v: float, w: float) -> float:
    """Sim seconds the wheels need to stop from body twist (v, w) at the default acceleration limit."""
    return max(abs(s) for s in wheel_speeds(v, w)) / world.DEFAULT_WHEEL_ACCELERATION


@dataclass
class Observed:
    odom: dict[str, list[tuple[float, float, float]]] = field(default_factory=dict)  # stamp, v, w
    truth: list[SimTruth] = field(default_factory=list)
    engaged_at: float | None = None  # sim time the stop was sent [s]
    released_at: float | None = None
    acks: list[EStopState] = field(default_factory=list)  # the simulator's, for engage and release
    statuses: list[NavStatus] = field(default_factory=list)  # every robot's, with a reason


async def drive_estop(bus: Bus, port: int, monitor: MissionMonitor, seen: Observed) -> None:
    """Engage once every robot is moving, hold 3 s of sim time, release."""
    bus.latest(keys.ALL_NAV_STATUS, NavStatus).on_update.append(lambda env: seen.statuses.append(env.msg))
    for robot in robot_ids(ROBOTS):
        seen.odom[robot] = []

        def on_odom(env: Envelope[Odometry], robot: str = robot) -> None:
            seen.odom[robot].append((env.msg.stamp, env.msg.linear_x, env.msg.angular_z))

        bus.latest(keys.odom(robot), Odometry).on_update.append(on_odom)
    bus.latest(keys.SIM_TRUTH, SimTruth).on_update.append(lambda env: seen.truth.append(env.msg))

    def all_moving() -> bool:
        return monitor.sim_time > 8.0 and all(samples and abs(samples[-1][1]) > 0.05 for samples in seen.odom.values())

    while not all_moving():  # noqa: ASYNC110  (sim time and odometry are polled)
        await asyncio.sleep(0.01)
    seen.engaged_at = monitor.sim_time
    seen.acks.append(await publish_estop(port, bus.namespace, True, "test"))
    while monitor.sim_time < seen.engaged_at + 3.0:  # noqa: ASYNC110
        await asyncio.sleep(0.01)
    seen.released_at = monitor.sim_time
    seen.acks.append(await publish_estop(port, bus.namespace, False, "test"))


class TestEmergencyStop:
    async def test_engaging_halts_every_robot_within_a_tenth_of_a_second_and_release_resumes(self, tmp_path: Path) -> None:
        """Stop latency <= 0.1 sim s per robot after the stop arrives, no motion while engaged, motion and a
        complete mission after release."""
        seen = Observed()
        options = ChaosOptions(
            out=tmp_path, duration=30.0, kills=0, robots=ROBOTS, seed=4, port=free_port(), namespace="estop",
            verify_recording=False,
        )  # fmt: skip
        report = await run_chaos(options, extra=lambda bus, chaos: drive_estop(bus, options.port, chaos.monitor, seen))
        assert report.result.exit_code == 0
        assert seen.engaged_at is not None and seen.released_at is not None
        engaged, released = seen.engaged_at, seen.released_at
        sim_log = (tmp_path / "logs" / "simulator.log").read_text(encoding="utf-8")
        match = re.search(r"e-stop ENGAGED by 'test' at sim ([0-9.]+) s", sim_log)
        assert match, "the simulator did not log receiving the e-stop"
        received = float(match.group(1))
        assert received >= engaged - 0.01
        on, off = seen.acks
        assert (on.engaged, on.source) == (True, "test") and on.since == on.stamp
        assert abs(on.stamp - received) < 1e-3  # the log line prints it to the millisecond
        assert off.engaged is False and engaged < on.stamp < off.stamp and off.since == off.stamp

        # The planners say why their goals stand still: ESTOP while engaged, NONE once released.
        held = [s for s in seen.statuses if s.reason is NavReason.ESTOP]
        assert held, "no nav planner reported ESTOP"
        # A planner hears the e-stop itself, as the simulator does, and may hear it before the
        # simulator's next step (sent at 8.10 s, a planner's ESTOP status at 8.10, the simulator's
        # log at 8.15), so the window opens when it was sent; it learns the release at one of its
        # next 20 Hz ticks, hence the slack at the end.
        assert all(s.state is NavState.ACTIVE and engaged <= s.stamp <= off.stamp + 0.5 for s in held), held
        resumed = {s.goal_id for s in seen.statuses if s.state is NavState.ACTIVE and s.detail.startswith("e-stop released")}
        assert resumed, "no paused goal was resumed"

        latencies, from_sending, braking = {}, {}, {}
        for robot, samples in seen.odom.items():
            after = [(t, v, w) for t, v, w in samples if t >= engaged]
            stopped = next(t for t, v, w in after if v == 0.0 and w == 0.0)
            _, v0, w0 = [(t, v, w) for t, v, w in samples if t <= received][-1]  # the twist the stop found
            braking[robot] = round(braking_time(v0, w0), 3)
            latencies[robot] = round(stopped - received, 3)
            from_sending[robot] = round(stopped - engaged, 3)
            held = [(t, v, w) for t, v, w in after if stopped <= t < released]
            assert all(v == 0.0 and w == 0.0 for _, v, w in held), robot
            assert any(abs(v) > 0.05 for t, v, _ in samples if t > released), f"{robot} never moved after release"
        print(f"stop latency [sim s] after arrival: {latencies}; after sending: {from_sending}; braking: {braking}")
        assert all(latencies[robot] <= braking[robot] + STOP_BOUND for robot in latencies), (latencies, braking)

        # Ground truth agrees: nobody moves between the stop and the release.
        still = [s for s in seen.truth if received + max(braking.values()) + STOP_BOUND + 0.05 <= s.stamp < released]
        assert len(still) >= 20
        for robot in robot_ids(ROBOTS):
            poses = [(r.x, r.y) for s in still for r in s.robots if r.robot_id == robot]
            assert max(math.dist(poses[0], p) for p in poses) < 1e-6, robot
