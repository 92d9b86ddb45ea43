"""Replay of bus bags: the cursor's pacing rules (pure), the command's refusals, and a recorded
mission replayed into a fresh pose service, nav planner and controller, whose poses and commands
come back exactly in the lock step."""

from __future__ import annotations

import asyncio
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT, free_port, stop_group

from bus_schema import keys
from bus_schema.bus import Bus
from bus_schema.messages import Clock, Odometry
from deploy import bag
from deploy.cli import main as auro
from deploy.replay import Refused, ReplayCursor, choose


def _sample(seq: int, key: str, stamp: float) -> bag.Sample:
    if key == keys.CLOCK:
        payload = Clock(stamp=stamp, speed=0.0).model_dump_json().encode()
    else:
        payload = Odometry(stamp=stamp, x=0, y=0, yaw=0, linear_x=0, angular_z=0).model_dump_json().encode()
    return bag.Sample(seq, key, stamp, payload, 0)


def _samples(*rows: tuple[str, float]) -> list[bag.Sample]:
    return [_sample(i, k, t) for i, (k, t) in enumerate(rows)]


def _drain(cursor: ReplayCursor, live: list[str], inputs: list[str], acks: dict[str, float]) -> list[tuple[str, float]]:
    out = []
    while (action := cursor.step(live, inputs, acks, 0.0)) is not None:
        out.append((action.key, round(action.stamp, 9)))
    return out


ODOM = "robot1/odom"


class TestChoose:
    def test_patterns_pick_keys_and_the_clock_never_pace_acks(self) -> None:
        """A wildcard names keys of every robot; the clock always comes along, pace acks never."""
        samples = _samples((keys.CLOCK, 0.0), ("robot1/odom", 0.0), ("robot2/odom", 0.0), ("pace/pose-robot1", 0.0),
                           ("robot1/scan", 0.0))  # fmt: skip
        picked = choose(samples, ["*/odom", "**"], "auro")
        assert [s.key for s in picked] == [keys.CLOCK, "robot1/odom", "robot2/odom", "robot1/scan"]
        assert [s.key for s in choose(samples, ["*/odom"], "auro")] == [keys.CLOCK, "robot1/odom", "robot2/odom"]

    def test_refuses_a_pattern_naming_nothing_and_a_bad_expression(self) -> None:
        samples = _samples((keys.CLOCK, 0.0), ("robot1/odom", 0.0))
        with pytest.raises(Refused, match="'robot9/odom' names no key"):
            choose(samples, ["robot9/odom"], "auro")
        with pytest.raises(Refused, match="'robot1//odom' is not a relative key expression"):
            choose(samples, ["robot1//odom"], "auro")


class TestReplayCursor:
    def test_without_participants_everything_goes_out_in_recorded_order(self) -> None:
        rows = ((ODOM, 0.0), (keys.CLOCK, 0.0), (ODOM, 0.02), (keys.CLOCK, 0.05), (ODOM, 0.04))
        cursor = ReplayCursor(_samples(*rows), lag=0.0)
        assert _drain(cursor, [], [], {}) == list(rows)
        assert cursor.done

    def test_a_paced_loop_holds_samples_past_what_it_awaits(self) -> None:
        """Lock step: nothing stamped past a loop's `awaiting` goes out until it acks further."""
        rows = ((ODOM, 0.0), (keys.CLOCK, 0.0), (ODOM, 0.02), (ODOM, 0.04), (keys.CLOCK, 0.05), (ODOM, 0.06))
        cursor = ReplayCursor(_samples(*rows), lag=0.0)
        acks: dict[str, float] = {}
        assert _drain(cursor, ["nav"], [], acks) == [(ODOM, 0.0), (keys.CLOCK, 0.0)]
        acks["nav"] = 0.05
        assert _drain(cursor, ["nav"], [], acks) == [(ODOM, 0.02), (ODOM, 0.04), (keys.CLOCK, 0.05)]
        acks["nav"] = 0.1
        assert _drain(cursor, ["nav"], [], acks) == [(ODOM, 0.06)]

    def test_the_lag_lets_samples_run_ahead_of_a_loop(self) -> None:
        rows = ((keys.CLOCK, 0.0), (ODOM, 0.02), (ODOM, 0.04), (ODOM, 0.06))
        cursor = ReplayCursor(_samples(*rows), lag=0.05)
        assert _drain(cursor, ["nav"], [], {"nav": 0.0}) == [(keys.CLOCK, 0.0), (ODOM, 0.02), (ODOM, 0.04)]

    def test_lock_step_clock_waits_for_input_driven_participants(self) -> None:
        """A clock stamp waits until each input-driven participant acked past the newest odometry."""
        rows = ((ODOM, 0.0), (keys.CLOCK, 0.0), (ODOM, 0.02))
        cursor = ReplayCursor(_samples(*rows), lag=0.0)
        acks: dict[str, float] = {}
        assert _drain(cursor, ["pose"], ["pose"], acks) == [(ODOM, 0.0)]
        acks["pose"] = 0.000001
        assert _drain(cursor, ["pose"], ["pose"], acks) == [(keys.CLOCK, 0.0), (ODOM, 0.02)]

    def test_with_a_lag_the_clock_does_not_wait_for_inputs(self) -> None:
        cursor = ReplayCursor(_samples((ODOM, 0.0), (keys.CLOCK, 0.0)), lag=0.05)
        assert _drain(cursor, ["pose"], ["pose"], {}) == [(ODOM, 0.0), (keys.CLOCK, 0.0)]

    def test_a_stamp_a_loop_awaits_gets_a_clock_sample_when_the_bag_has_none(self) -> None:
        rows = ((keys.CLOCK, 0.0), (ODOM, 0.02), (ODOM, 0.04), (keys.CLOCK, 0.05))
        cursor = ReplayCursor(_samples(*rows), lag=0.0)
        acks = {"nav": 0.02}
        assert _drain(cursor, ["nav"], [], acks) == [(keys.CLOCK, 0.0), (ODOM, 0.02), (keys.CLOCK, 0.02)]
        acks["nav"] = 0.05
        assert _drain(cursor, ["nav"], [], acks) == [(ODOM, 0.04), (keys.CLOCK, 0.05)]


class TestReplayCommand:
    def test_refuses_a_missing_file_and_unknown_keys(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """Bad FILE or --keys exit 2 naming the value, before any session opens."""
        with pytest.raises(SystemExit) as exc:
            auro(["replay", str(tmp_path / "none.mcap"), "--keys", "robot1/odom"])
        assert exc.value.code == 2 and "none.mcap" in capsys.readouterr().err
        writer = bag.BagWriter(tmp_path / "bus.mcap")
        writer.add(keys.CLOCK, Clock(stamp=0.0, speed=0.0).model_dump_json().encode())
        writer.close()
        with pytest.raises(SystemExit) as exc:
            auro(["replay", str(tmp_path / "bus.mcap"), "--keys", "robot1/odom", "--port", "1"])
        assert exc.value.code == 2 and "'robot1/odom' names no key" in capsys.readouterr().err
        with pytest.raises(SystemExit) as exc:
            auro(["replay", str(tmp_path / "bus.mcap"), "--keys", "a,,b"])
        assert exc.value.code == 2 and "'a,,b'" in capsys.readouterr().err


# --- a recorded mission, replayed ---------------------------------------------------------------

ROBOT_STACK = (
    ("pose-robot1", ["services.pose", "--robot", "robot1", "--robots", "1"]),
    ("nav_planner-robot1", ["services.nav_planner", "--robot", "robot1", "--robots", "1"]),
    ("controller-robot1", ["services.controller", "--robot", "robot1", "--robots", "1", "--strategy", "seed"]),
    ("item_assessment", ["services.item_assessment"]),
    ("random_goal", ["services.random_goal", "--seed", "0"]),
)
# What the simulator published that the robot stack reads (the seed strategy needs no world model).
SENSOR_KEYS = "robot1/odom,robot1/scan,robot1/items,item_holders"


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("recorded")
    cmd = [sys.executable, "-m", "deploy.cli", "up", "--bag", "--lockstep", "--robots", "1", "--duration", "8",
           "--seed", "0", "--strategy", "seed", "--port", str(free_port()), "--out", str(out)]  # fmt: skip
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, timeout=240, check=False)
    assert done.returncode == 0, done.stdout.decode()[-2000:] + done.stderr.decode()[-2000:]
    return out / "bus.mcap"


def _by_stamp(samples: list[bag.Sample], key: str) -> dict[float, bytes]:
    return {round(s.stamp, 6): s.payload for s in samples if s.key == key}


def _start(argv: list[str], env: dict[str, str]) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-m", *argv], cwd=ROOT, env=env, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip


async def _replay_into_stack(recorded: Path, out: Path, env: dict[str, str], bus: Bus, lockstep: bool) -> bag.Bag:
    """Start a fresh robot stack and a bagger on the test's router, replay the sensor keys, return the new bag."""
    alive = bus.alive("alive/*")
    names = {keys.alive(name) for name, _ in ROBOT_STACK} | {keys.alive("bagger")}
    procs = [_start(argv, env) for _, argv in ROBOT_STACK]
    procs.append(_start(["deploy.bagger", "--out", str(out)], env))
    try:
        await alive.wait_for(lambda tokens: names <= tokens, 60)
        port = env["AURO_ZENOH_CONNECT"].rsplit(":", 1)[1]
        cmd = [sys.executable, "-m", "deploy.cli", "replay", str(recorded), "--keys", SENSOR_KEYS,
               "--await-participants", "3", "--port", port, *(["--lockstep"] if lockstep else [])]  # fmt: skip
        done = await asyncio.to_thread(subprocess.run, cmd, cwd=ROOT, env=env, capture_output=True, timeout=120, check=False)
        assert done.returncode == 0, done.stderr.decode()[-2000:]
        assert b"replayed" in done.stdout
    finally:
        codes = [stop_group(p) for p in reversed(procs)]
    assert codes == [0] * len(procs)
    return bag.read(out / "bus.mcap")


@pytest.mark.slow
class TestReplayMission:
    async def test_lock_step_replay_gives_back_the_recorded_poses_and_commands(
        self, recorded: Path, bus: Bus, proc_env: dict[str, str], tmp_path: Path
    ) -> None:
        """Every recorded pose and cmd_vel comes back byte for byte at its stamp."""
        before = bag.read(recorded)
        after = await _replay_into_stack(recorded, tmp_path, proc_env, bus, lockstep=True)
        for key in ("robot1/pose", "robot1/cmd_vel"):
            want, got = _by_stamp(before.samples, key), _by_stamp(after.samples, key)
            assert len(want) > 100
            assert got == want, key
        moving = [s for s in before.samples if s.key == "robot1/cmd_vel" and b'"linear_x":0.0,' not in s.payload]
        assert moving  # the robot drove: the commands compared are not all zero

    async def test_replay_with_a_lag_gives_back_the_poses(
        self, recorded: Path, bus: Bus, proc_env: dict[str, str], tmp_path: Path
    ) -> None:
        """With the lag the bound on poses is still 0: the pose service, driven by the replayed odometry
        and scans alone, gives back every pose exactly; commands may differ (loops read inputs up to 0.05 s newer)."""
        before = bag.read(recorded)
        after = await _replay_into_stack(recorded, tmp_path, proc_env, bus, lockstep=False)
        want, got = _by_stamp(before.samples, "robot1/pose"), _by_stamp(after.samples, "robot1/pose")
        assert len(want) > 100 and got == want
        # The stack ran on the replay (it is not bounded to the recorded commands: loops that read
        # newer inputs choose other goals and wake at other stamps).
        assert len(_by_stamp(after.samples, "robot1/cmd_vel")) > 100
