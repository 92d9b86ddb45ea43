"""The e-stop that must arrive and says so: `auro estop` against the real simulator and nav planner
processes on the real router (exit 0 only once the simulator applied it), the nav planner's
ACTIVE / ESTOP status while a goal is paused, and a stop that holds for a planner restarted during
it (it learns the stop from the simulator's latched `sim/estop`). The navigator's pause is also
checked as pure logic on a kinematic robot.
"""

from __future__ import annotations

import asyncio
import subprocess
import sys

from conftest import ROOT, stop_group, wait_queryable
from test_nav_control import KinematicSim
from test_nav_integration import Stack, stack_factory  # noqa: F401  (the fixture, used by name)

from bus_schema import keys
from bus_schema.bus import Bus
from bus_schema.messages import EStopState, NavGoal, NavReason, NavState, NavStatus, Twist
from bus_schema.zconfig import ZenohSettings
from services.nav.navigator import GoalSpec

ROBOT = "robot1"


def estop(env: dict[str, str], port: int, state: str) -> subprocess.CompletedProcess[str]:
    argv = [sys.executable, "-m", "deploy.cli", "estop", state, "--port", str(port), "--timeout", "20"]
    return subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True, timeout=60, check=False)


async def status_of(stack: Stack, goal_id: str, reason: NavReason, timeout: float = 30.0) -> NavStatus:
    """The first status of `goal_id` with `reason` (every earlier one must be ACTIVE)."""
    while True:
        msg = (await stack.status[ROBOT].recv(timeout)).msg
        if msg.goal_id == goal_id:
            assert msg.state is NavState.ACTIVE, msg
            if msg.reason is reason:
                return msg


class TestEStopOnTheBus:
    async def test_estop_is_acknowledged_pauses_the_goal_and_holds_for_a_restarted_planner(  # type: ignore[no-untyped-def]
        self,
        stack_factory,  # noqa: F811
        bus: Bus,
        zsettings: ZenohSettings,
        router_port: int,
        proc_env: dict[str, str],
    ) -> None:
        """`auro estop on` exits 0 with the simulator's stamp; a goal sent during the stop is
        accepted and paused, ACTIVE / ESTOP; a late subscriber gets the latched engaged state; a
        planner restarted during the stop holds a new goal (ESTOP, zero twists); `off` resumes it
        and it is reached. (The CLI takes a second of wall time to start, many sim seconds at
        --speed max, so the stop is engaged first; a stop during a drive is test_nav_integration's.)"""
        stack: Stack = stack_factory(1)
        await stack.start()
        on = await asyncio.to_thread(estop, proc_env, router_port, "on")
        assert on.returncode == 0, on.stderr
        assert "emergency stop engaged: the simulator applied it at sim" in on.stdout
        assert (await stack.goal(ROBOT, NavGoal(goal_id="far", x=2.0, y=-2.0))).accepted
        held = await status_of(stack, "far", NavReason.ESTOP)
        assert "emergency stop" in held.detail

        async with Bus.open(zsettings) as late:  # joins after the stop: the latch tells it
            state = (await late.reliable(keys.SIM_ESTOP, EStopState, history=1).recv(10)).msg
        assert (state.engaged, state.source) == (True, "cli") and state.since <= held.stamp

        planner = next(p for p in stack.procs if "services.nav_planner" in p.args)  # type: ignore[operator]
        alive = bus.alive(keys.ALL_ALIVE)
        token = keys.alive(f"nav_planner-{ROBOT}")
        await alive.wait_for(lambda tokens: token in tokens, 10)
        assert stop_group(planner) == 0
        await alive.wait_for(lambda tokens: token not in tokens, 10)
        stack.spawn("nav-restarted", "services.nav_planner", "--robot", ROBOT, "--robots", "1")
        await alive.wait_for(lambda tokens: token in tokens, 60)
        await wait_queryable(bus, keys.nav_goal(ROBOT))

        twists = bus.reliable(keys.cmd_vel(ROBOT), Twist, maxsize=10_000)
        assert (await stack.goal(ROBOT, NavGoal(goal_id="after", x=2.0, y=-2.0))).accepted
        paused = await status_of(stack, "after", NavReason.ESTOP)
        first_twist = (await twists.recv(10)).msg
        while (env := await twists.recv(10)).msg.stamp < paused.stamp + 2.0:  # two sim seconds held
            assert (env.msg.linear_x, env.msg.angular_z) == (0.0, 0.0), env.msg
        assert first_twist.stamp < paused.stamp + 2.0

        off = await asyncio.to_thread(estop, proc_env, router_port, "off")
        assert off.returncode == 0, off.stderr
        assert "emergency stop released: the simulator applied it at sim" in off.stdout
        resumed = await status_of(stack, "after", NavReason.NONE)
        assert resumed.detail == "e-stop released: resuming"
        final = await stack.final(ROBOT, "after", 60)
        assert final.state is NavState.SUCCEEDED, final
        assert stack.watch[ROBOT].collisions == 0


class TestNavigatorPause:
    def test_estop_pauses_the_goal_with_estop_statuses(self) -> None:
        """Engaging sends one ACTIVE / ESTOP, releasing one ACTIVE / NONE; the goal then succeeds."""
        sim = KinematicSim()
        sim.goal(GoalSpec("a", -2.0, 0.0, None))
        for _ in range(20):
            sim.tick()
        sim.events.clear()
        sim.estop = True
        for _ in range(100):
            assert sim.tick() is None
        assert [(e.state, e.reason) for e in sim.events] == [(NavState.ACTIVE, NavReason.ESTOP)]
        sim.estop = False
        final = sim.run()
        assert final is not None and final.state is NavState.SUCCEEDED
        assert [(e.state, e.reason) for e in sim.events[1:-1]] == [(NavState.ACTIVE, NavReason.NONE)]

    def test_time_held_does_not_count_against_the_time_limit(self) -> None:
        """A goal with a 30 s limit, held 60 s by the e-stop, still succeeds after release."""
        sim = KinematicSim()
        sim.goal(GoalSpec("a", -2.0, 0.0, None, time_limit=30.0))
        for _ in range(20):
            sim.tick()
        sim.estop = True
        for _ in range(1200):  # 60 s at 20 Hz
            assert sim.tick() is None
        sim.estop = False
        final = sim.run(25.0)
        assert final is not None and final.state is NavState.SUCCEEDED, final

    def test_another_hold_sends_no_estop_status(self) -> None:
        """A hold of the service's own (no fresh scans) stops the robot without claiming the e-stop;
        an e-stop during it still says ESTOP, and its release says the other hold remains."""
        sim = KinematicSim()
        sim.goal(GoalSpec("a", -2.0, 0.0, None))
        sim.tick()
        sim.events.clear()
        pose = sim.pose
        for estop in (False, True, False):
            for _ in range(10):
                res = sim.nav.step(sim.t, sim.pose, sim.t, estop, hold="no fresh scan")
                sim.events += res.statuses
                assert (res.linear, res.angular) == (0.0, 0.0)
                sim.t = round(sim.t + 0.05, 6)
        assert sim.pose == pose
        assert [(e.reason, e.detail) for e in sim.events] == [
            (NavReason.ESTOP, "held by the emergency stop: robot stopped, goal paused"),
            (NavReason.NONE, "e-stop released; still held: no fresh scan"),
        ]
