"""`auro topics`, `auro echo` and `auro call` as real processes against the test router, with
real publishers (a Bus in the test) and a real random_goal service."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass, field

import pytest
from conftest import ROOT, WAIT, free_port, stop_group, wait_queryable

from bus_schema import keys
from bus_schema.bus import Bus
from bus_schema.codec import encode
from bus_schema.messages import (
    Colour,
    EStopState,
    Item,
    ItemAssessmentReply,
    ItemAssessmentRequest,
    ItemList,
    RandomGoalReply,
    RandomGoalRequest,
    RobotPose,
)
from deploy import cli

RATE = 20.0  # [Hz] the test publisher aims at
X = 1.25  # robot1's published x [m]


@dataclass(frozen=True)
class Run:
    code: int
    out: str
    err: str


async def auro(env: dict[str, str], *args: str) -> Run:
    """Run `auro ARGS` (python -m deploy.cli) to its end."""
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "deploy.cli", *args, cwd=ROOT, env=env,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
    )  # fmt: skip
    out, err = await asyncio.wait_for(proc.communicate(), 60)
    assert proc.returncode is not None
    return Run(proc.returncode, out.decode(), err.decode())


@dataclass
class Publisher:
    """What the test publisher sent: robot1/pose at RATE, robot2/pose alternately invalid and
    valid, robot1/items, and a key the registry does not know."""

    times: list[float] = field(default_factory=list)  # monotonic [s] of each robot1/pose
    sizes: list[int] = field(default_factory=list)  # [bytes] of each robot1/pose

    def rate(self) -> float:
        return (len(self.times) - 1) / (self.times[-1] - self.times[0])


@contextlib.asynccontextmanager
async def publishing(bus: Bus) -> AsyncIterator[Publisher]:
    record = Publisher()

    async def loop() -> None:
        i = 0
        while True:
            pose = RobotPose(stamp=i / RATE, x=X, y=-0.5, yaw=0.1)
            bus.publish(keys.pose("robot1"), pose)
            record.times.append(time.monotonic())
            record.sizes.append(len(encode(pose)))
            # robot2: an invalid pose (x out of range, no yaw), then a valid one, in turn.
            if i % 2 == 0:
                bus.put_raw(keys.pose("robot2"), b'{"stamp": 1.0, "x": 99.0, "y": 0.0}')
            else:
                bus.publish(keys.pose("robot2"), RobotPose(stamp=i / RATE, x=0.0, y=0.0, yaw=0.0))
            bus.publish(
                keys.items("robot1"), ItemList(stamp=i / RATE, items=[Item(x=5, y=-3, diameter=40, colour=Colour.BLUE, value=15)])
            )
            bus.put_raw("mystery/key", b"hello")
            i += 1
            await asyncio.sleep(1 / RATE)

    task = asyncio.create_task(loop())
    try:
        yield record
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


def row(text: str, key: str) -> list[str]:
    """The table row of `key` split into its cells (KEY TYPE HZ B/S N BAD PUBLISHERS...)."""
    lines = [line for line in text.splitlines() if line.split(" ", 1)[0] == key]
    assert len(lines) == 1, text
    return lines[0].split()


class TestTopics:
    async def test_lists_keys_with_type_rate_and_bandwidth(self, bus: Bus, proc_env: dict[str, str], router_port: int) -> None:
        """A key published at a known rate is listed with its registry type, a rate near the
        published one, rate x size bandwidth, and the registry's publishers; an unknown key and
        invalid samples are flagged."""
        bus.declare_token(keys.alive("pose-robot1"))  # as the pose process of robot1 does
        async with publishing(bus) as sent:
            run = await auro(proc_env, "topics", "--duration", "2", "--port", str(router_port))
            published = sent.rate()
        assert run.code == 0, run.err
        _, type_name, hz, bw, n, bad, *publishers = row(run.out, "robot1/pose")
        assert type_name == "RobotPose"
        assert 0.3 * published <= float(hz) <= 3 * published, (hz, published)
        assert min(sent.sizes) * float(hz) * 0.99 <= float(bw) <= max(sent.sizes) * float(hz) * 1.01
        assert int(n) >= 2 and bad == "0"
        assert publishers == ["pose", "(alive:", "pose-robot1)"]
        assert row(run.out, "robot2/pose")[6:] == ["pose", "(alive:", "none)"]
        assert "processes alive: pose-robot1" in run.out

        assert row(run.out, "robot1/items")[1] == "ItemList"
        robot2 = row(run.out, "robot2/pose")
        assert robot2[1] == "RobotPose" and int(robot2[5]) >= 1  # BAD: half its samples are invalid
        assert "BAD robot2/pose: not a valid RobotPose" in run.out

        assert row(run.out, "mystery/key")[1:2] == ["-"]
        assert "NOT IN THE REGISTRY" in " ".join(row(run.out, "mystery/key"))
        assert "registry does not know: mystery/key" in run.out

    async def test_no_router_fails(self, proc_env: dict[str, str]) -> None:
        """With no router on the port it exits 1 saying so."""
        run = await auro(proc_env, "topics", "--duration", "1", "--port", str(free_port()))
        assert run.code == 1 and "no router listens" in run.err


class TestEcho:
    async def test_once_prints_one_validated_message(self, bus: Bus, proc_env: dict[str, str], router_port: int) -> None:
        """--once prints one message that validates as the key's type and exits 0."""
        async with publishing(bus):
            run = await auro(proc_env, "echo", "robot1/pose", "--once", "--timeout", "30", "--port", str(router_port))
        assert run.code == 0, run.err
        lines = run.out.splitlines()
        assert len(lines) == 1
        pose = RobotPose.model_validate_json(lines[0])
        assert pose.x == X and pose.localised

    async def test_field_picks_a_dotted_field(self, bus: Bus, proc_env: dict[str, str], router_port: int) -> None:
        """--field prints one value: a top-level float, and a field of a list element."""
        async with publishing(bus):
            x = await auro(
                proc_env, "echo", "robot1/pose", "--once", "--field", "x", "--timeout", "30", "--port", str(router_port)
            )
            colour = await auro(proc_env, "echo", "robot1/items", "--count", "2", "--field", "items.0.colour",
                                "--timeout", "30", "--port", str(router_port))  # fmt: skip
        assert x.code == 0, x.err
        assert float(x.out.strip()) == X
        assert colour.code == 0, colour.err
        assert colour.out.splitlines() == ["BLUE", "BLUE"]

    async def test_invalid_sample_is_an_error_line(self, bus: Bus, proc_env: dict[str, str], router_port: int) -> None:
        """On a pattern, invalid samples are error lines and the valid ones are printed with their key."""
        async with publishing(bus):
            run = await auro(proc_env, "echo", "robot2/*", "--count", "3", "--timeout", "30", "--port", str(router_port))
        assert run.code == 0, run.err
        lines = run.out.splitlines()
        assert len(lines) == 3 and all(line.startswith("robot2/pose: ") for line in lines)
        for line in lines:
            RobotPose.model_validate_json(line.removeprefix("robot2/pose: "))
        # Invalid and valid samples alternate: at least one came between the first and the third.
        assert "auro echo: robot2/pose: not a valid RobotPose: x: Input should be less than or equal to 10" in run.err
        assert "Traceback" not in run.err

    async def test_closed_pipe_ends_it_quietly(self, bus: Bus, proc_env: dict[str, str], router_port: int) -> None:
        """When its reader goes away (`| head -1`), echo exits 0 without a traceback."""
        read_end, write_end = os.pipe()
        async with publishing(bus):
            proc = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "deploy.cli", "echo", "robot1/pose", "--port", str(router_port),
                cwd=ROOT, env=proc_env, stdout=write_end, stderr=asyncio.subprocess.PIPE,
            )  # fmt: skip
            os.close(write_end)
            try:
                with os.fdopen(read_end, "rb") as reader:
                    first = await asyncio.to_thread(reader.readline)
                RobotPose.model_validate_json(first)  # and the reader's end is closed
                assert proc.stderr is not None
                err = await asyncio.wait_for(proc.stderr.read(), 60)
                code = await asyncio.wait_for(proc.wait(), 60)
            finally:
                if proc.returncode is None:
                    proc.kill()
                    await proc.wait()
        assert code == 0, err
        assert b"Traceback" not in err and b"BrokenPipe" not in err

    async def test_kept_key_gets_the_latched_sample(
        self, bus: Bus, bus2: Bus, proc_env: dict[str, str], router_port: int
    ) -> None:
        """A key published with a cache (sim/estop) is echoed to a late reader."""
        state = EStopState(stamp=3.0, engaged=True, source="test", command_id="abc", since=2.0)
        bus.publish_kept(keys.SIM_ESTOP, state, history=1)
        await bus2.reliable(keys.SIM_ESTOP, EStopState, history=1).recv(WAIT)  # the cache answers another session
        run = await auro(proc_env, "echo", "sim/estop", "--once", "--timeout", "30", "--port", str(router_port))
        assert run.code == 0, run.err
        assert EStopState.model_validate_json(run.out) == state

    async def test_nothing_within_timeout_fails(self, proc_env: dict[str, str], router_port: int) -> None:
        """With no publisher, --once --timeout exits 1 saying how many arrived."""
        run = await auro(proc_env, "echo", "world/items", "--once", "--timeout", "1", "--port", str(router_port))
        assert run.code == 1
        assert "0 of 1 message(s) on world/items" in run.err

    @pytest.mark.parametrize(
        ("args", "message"),
        [
            (["robot1/posex"], "is not a key of the bus registry"),
            (["auro/robot1/pose"], "keys are relative to the namespace"),
            (["robot1//pose"], "is not a valid key expression"),
            (["svc/random_goal"], "is a queryable"),
            (["robot1/pose", "--field", "z"], "RobotPose has no field 'z'"),
            (["robot1/pose", "--field", "x.y"], "RobotPose.x is a plain value"),
            (["robot1/scan", "--field", "ranges.first"], "index it with a number"),
        ],
    )
    def test_bad_key_or_field_is_refused(self, capsys: pytest.CaptureFixture[str], args: list[str], message: str) -> None:
        """A key or field that names nothing in the registry is refused with a message and exit 2
        (in-process: it is refused before any connection)."""
        assert cli.main(["echo", *args, "--once", "--port", str(free_port())]) == 2
        captured = capsys.readouterr()
        assert message in captured.err
        assert captured.out == ""


@pytest.fixture
def random_goal(proc_env: dict[str, str]) -> Iterator[subprocess.Popen[bytes]]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.random_goal", "--seed", "3"],
        cwd=ROOT, env=proc_env, start_new_session=True, stderr=subprocess.PIPE,
    )  # fmt: skip
    yield proc
    stop_group(proc)


class TestCall:
    async def test_gets_the_typed_reply(
        self, bus: Bus, proc_env: dict[str, str], router_port: int, random_goal: subprocess.Popen[bytes]
    ) -> None:
        """A valid request to the real random_goal service prints its RandomGoalReply; topics shows it served."""
        watch = bus.alive(keys.ALL_ALIVE)
        await watch.wait_for(lambda tokens: keys.alive("random_goal") in tokens, timeout=30)
        await wait_queryable(bus, keys.SVC_RANDOM_GOAL)
        request = RandomGoalRequest(robot_id="robot1", x=-3.5, y=0.0).model_dump_json()
        run = await auro(proc_env, "call", "svc/random_goal", request, "--timeout", "10", "--port", str(router_port))
        assert run.code == 0, run.err
        goal = RandomGoalReply.model_validate_json(run.out)
        assert 1.0 - 1e-9 <= math.hypot(goal.x + 3.5, goal.y) <= 1.5 + 1e-9

        topics = await auro(proc_env, "topics", "--duration", "1", "--port", str(router_port))
        assert row(topics.out, "svc/random_goal")[-1] == "random_goal"
        assert "none alive (item_assessment)" in " ".join(row(topics.out, "svc/item_assessment"))

    async def test_invalid_request_is_refused_before_sending(
        self, bus: Bus, bus2: Bus, proc_env: dict[str, str], router_port: int
    ) -> None:
        """A request failing validation exits 2 naming the field and never reaches the queryable; a valid one does."""
        received: list[ItemAssessmentRequest] = []

        def handle(request: ItemAssessmentRequest) -> ItemAssessmentReply:
            received.append(request)
            return ItemAssessmentReply(found=False)

        bus.serve(keys.SVC_ITEM_ASSESSMENT, ItemAssessmentRequest, handle)
        await wait_queryable(bus2, keys.SVC_ITEM_ASSESSMENT)  # the router has it: the CLI, joining later, is told
        bad = json.dumps({"items": [{"x": 1, "y": 2, "diameter": 3, "colour": "PURPLE", "value": 5}]})
        run = await auro(proc_env, "call", "svc/item_assessment", bad, "--port", str(router_port))
        assert run.code == 2
        assert "field items.0.colour" in run.err
        not_json = await auro(proc_env, "call", "svc/item_assessment", "{items: [", "--port", str(router_port))
        assert not_json.code == 2 and "not valid JSON" in not_json.err
        assert received == []

        good = await auro(proc_env, "call", "svc/item_assessment", '{"items": []}', "--timeout", "10", "--port", str(router_port))
        assert good.code == 0, good.err
        assert ItemAssessmentReply.model_validate_json(good.out) == ItemAssessmentReply(found=False)
        assert received == [ItemAssessmentRequest(items=[])]

    async def test_error_reply_and_timeout_exit_1(self, bus: Bus, bus2: Bus, proc_env: dict[str, str], router_port: int) -> None:
        """An error reply is printed with its code, and no reply is a timeout; both exit 1."""

        def fail(request: RandomGoalRequest) -> RandomGoalReply:
            raise RuntimeError("no goal today")

        bus.serve(keys.SVC_RANDOM_GOAL, RandomGoalRequest, fail)
        await wait_queryable(bus2, keys.SVC_RANDOM_GOAL)
        run = await auro(proc_env, "call", "svc/random_goal", '{"x": 0, "y": 0}', "--timeout", "10", "--port", str(router_port))
        assert run.code == 1
        assert "error reply HANDLER_FAILED: RuntimeError: no goal today" in run.err

        silent = await auro(proc_env, "call", "robot1/nav/cancel", "--timeout", "0.5", "--port", str(router_port))
        assert silent.code == 1 and "no reply within 0.5 s" in silent.err

    @pytest.mark.parametrize(
        ("key", "message"),
        [
            ("robot1/pose", "is a topic, not a queryable"),
            ("svc/*", "has a wildcard"),
            ("svc/nothing", "not a key of the bus registry"),
        ],
    )
    def test_bad_key_is_refused(self, capsys: pytest.CaptureFixture[str], key: str, message: str) -> None:
        """A key that is not one queryable of the registry is refused with exit 2 (in-process)."""
        assert cli.main(["call", key, "{}", "--port", str(free_port())]) == 2
        assert message in capsys.readouterr().err
