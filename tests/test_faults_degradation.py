"""Graceful degradation on a real mission run without the item assessment and random goal services.

The controller's queries go unanswered: it retries with backoff and falls back to searching
built-in waypoints instead of stalling, so the robot keeps driving. Then the nav planner is
frozen (SIGSTOP): the simulator stops getting the robot's commands and stops the robot (ground
truth speed zero within the command timeout), and once the planner thaws the robot drives again.
"""

from __future__ import annotations

import asyncio
import math
import os
import signal
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from conftest import free_port

from bus_schema import keys, world
from bus_schema.bus import Bus, Envelope
from bus_schema.messages import FsmState, SimTruth
from deploy import procfile
from deploy.chaos import Chaos, ChaosOptions, run_chaos

pytestmark = [pytest.mark.slow, pytest.mark.faults, pytest.mark.timeout(600)]

CMD_TIMEOUT = 0.5  # [sim s] the simulator's command timeout (simulator.engine)
TRUTH_PERIOD = 0.1  # [sim s]
# [sim s] the longest the wheels take to stop under the simulator's default acceleration limit: a
# wheel's rim at full speed and full turn, braked at DEFAULT_WHEEL_ACCELERATION.
BRAKING = (world.MAX_LINEAR + world.MAX_ANGULAR * world.WHEEL_SEPARATION / 2) / world.DEFAULT_WHEEL_ACCELERATION


@dataclass
class Observed:
    truth: list[tuple[float, float, float]] = field(default_factory=list)  # stamp, x, y of robot1
    reasons: list[str] = field(default_factory=list)
    frozen_at: float | None = None  # sim time of the SIGSTOP [s]
    thawed_at: float | None = None


def without(*names: str) -> str:
    text = procfile.DEFAULT_PROCFILE.read_text()
    return "\n".join(line for line in text.splitlines() if not any(line.startswith(f"{n}:") for n in names))


async def freeze_nav(bus: Bus, chaos: Chaos, seen: Observed) -> None:
    monitor = chaos.monitor

    def on_truth(env: Envelope[SimTruth]) -> None:
        r = env.msg.robots[0]
        seen.truth.append((env.msg.stamp, r.x, r.y))

    def on_state(env: Envelope[FsmState]) -> None:
        if env.msg.previous is not None:
            seen.reasons.append(env.msg.reason)

    bus.latest(keys.SIM_TRUTH, SimTruth).on_update.append(on_truth)
    bus.latest(keys.state("robot1"), FsmState).on_update.append(on_state)

    def moving() -> bool:
        recent = [p for p in seen.truth if p[0] > monitor.sim_time - 1.0]
        return monitor.sim_time > 15.0 and len(recent) > 2 and math.dist(recent[0][1:], recent[-1][1:]) > 0.05

    while not moving():  # noqa: ASYNC110  (sim time and ground truth are polled)
        await asyncio.sleep(0.02)
    nav = next(c for c in chaos.runner.services if c.name == "nav_planner-robot1")
    assert nav.proc is not None
    os.killpg(nav.proc.pid, signal.SIGSTOP)
    seen.frozen_at = monitor.sim_time
    try:
        while monitor.sim_time < seen.frozen_at + 4.0:  # noqa: ASYNC110
            await asyncio.sleep(0.02)
    finally:
        os.killpg(nav.proc.pid, signal.SIGCONT)
        seen.thawed_at = monitor.sim_time


class TestDegradation:
    async def test_missing_services_fall_back_to_search_and_a_frozen_planner_stops_the_robot(self, tmp_path: Path) -> None:
        """No assessment / random goal: waypoint search; planner frozen: robot stopped within the command
        timeout and the braking the wheels' acceleration limit takes."""
        path = tmp_path / "Procfile"
        path.write_text(without("item_assessment", "random_goal") + "\n")
        seen = Observed()
        # The seed strategy: the report's controller is the one that queries these two services
        # (the fleet strategy plans from the world model and asks neither).
        options = ChaosOptions(
            out=tmp_path / "out", duration=40.0, kills=0, seed=5, port=free_port(), procfile=path, namespace="degrade",
            verify_recording=False, strategy="seed",
        )  # fmt: skip
        report = await run_chaos(options, extra=lambda bus, chaos: freeze_nav(bus, chaos, seen))
        assert report.result.exit_code == 0
        assert report.restarts.get("controller-robot1") == 0
        # Search went on without the services: the fallback waypoints were used.
        assert any("random goal unavailable" in r for r in seen.reasons), seen.reasons
        assert seen.frozen_at is not None and seen.thawed_at is not None
        frozen, thawed = seen.frozen_at, seen.thawed_at
        during = [p for p in seen.truth if frozen + CMD_TIMEOUT + BRAKING + 2 * TRUTH_PERIOD <= p[0] <= thawed]
        assert len(during) >= 10
        assert max(math.dist(during[0][1:], p[1:]) for p in during) < 1e-6, "robot kept moving without commands"
        after = [p for p in seen.truth if p[0] > thawed]
        assert math.dist(after[0][1:], after[-1][1:]) > 0.1, "robot did not drive again after the planner thawed"
