"""Item assessment and random goal as real processes on the test router."""

from __future__ import annotations

import asyncio
import math
import subprocess
import sys
from collections.abc import Iterator

import pytest
import zenoh
from conftest import ROOT, stop_group, wait_alive, wait_queryable

from bus_schema import keys, world
from bus_schema.bus import Bus, QueryError
from bus_schema.codec import ENCODING, decode
from bus_schema.messages import (
    Colour,
    Item,
    ItemAssessmentReply,
    ItemAssessmentRequest,
    RandomGoalReply,
    RandomGoalRequest,
    ServiceError,
)


def start(module: str, env: dict[str, str], *args: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", module, *args], cwd=ROOT, env=env, start_new_session=True, stderr=subprocess.PIPE
    )


@pytest.fixture
def services(proc_env: dict[str, str]) -> Iterator[list[subprocess.Popen[bytes]]]:
    procs = [start("services.item_assessment", proc_env), start("services.random_goal", proc_env, "--seed", "3")]
    yield procs
    for proc in procs:
        stop_group(proc)


class TestServiceProcesses:
    async def test_answer_and_refuse(self, bus: Bus, services: list[subprocess.Popen[bytes]]) -> None:
        """Both services answer valid requests, refuse invalid ones with an error reply, and exit 0 on SIGTERM."""
        await wait_alive(bus, "item_assessment", "random_goal", timeout=20)
        for rel in (keys.SVC_ITEM_ASSESSMENT, keys.SVC_RANDOM_GOAL):  # what they serve
            await wait_queryable(bus, rel)

        items = [
            Item(x=10, y=0, diameter=20, colour=Colour.BLUE, value=15),
            Item(x=-30, y=0, diameter=0, colour=Colour.RED, value=5),
            Item(x=-60, y=0, diameter=50, colour=Colour.GREEN, value=10),
        ]
        reply = await bus.query(keys.SVC_ITEM_ASSESSMENT, ItemAssessmentRequest(items=items), ItemAssessmentReply)
        assert reply.found and reply.item == items[2]
        assert reply.distance == pytest.approx(world.FOCAL_LENGTH * 0.15 / 50)
        assert reply.bearing == pytest.approx(math.atan2(-60, world.FOCAL_LENGTH))
        empty = await bus.query(keys.SVC_ITEM_ASSESSMENT, ItemAssessmentRequest(items=[]), ItemAssessmentReply)
        assert not empty.found

        goal = await bus.query(keys.SVC_RANDOM_GOAL, RandomGoalRequest(robot_id="robot1", x=-3.5, y=0.0), RandomGoalReply)
        assert 1.0 <= math.hypot(goal.x + 3.5, goal.y) <= 1.5
        assert world.distance_to_static(goal.x, goal.y) > world.PLANNING_RADIUS

        # Invalid requests: the wrong message type, and a NaN coordinate.
        with pytest.raises(QueryError) as bad_items:
            await bus.query(keys.SVC_ITEM_ASSESSMENT, RandomGoalRequest(x=0.0, y=0.0), ItemAssessmentReply)
        assert bad_items.value.code == "BAD_REQUEST"
        with pytest.raises(QueryError) as bad_goal:
            await _raw_query(bus, keys.SVC_RANDOM_GOAL, b'{"x": NaN, "y": 0.0}')
        assert bad_goal.value.code == "BAD_REQUEST"

        # Still serving after the bad requests.
        again = await bus.query(keys.SVC_ITEM_ASSESSMENT, ItemAssessmentRequest(items=items[:1]), ItemAssessmentReply)
        assert again.found
        for proc in services:
            assert stop_group(proc) == 0, proc.stderr.read().decode() if proc.stderr else ""

    @pytest.mark.parametrize(
        ("module", "args", "message"),
        [
            ("services.item_assessment", ["--focal-length", "-3"], b"--focal-length"),
            ("services.item_assessment", ["--item-diameter", "nan"], b"--item-diameter"),
            ("services.random_goal", ["--seed", "x"], b"--seed"),
        ],
    )
    def test_bad_flags_are_refused(self, module: str, args: list[str], message: bytes) -> None:
        """Nonsense flag values are refused with exit code 2 and a message."""
        command = [sys.executable, "-m", module, *args]
        result = subprocess.run(command, cwd=ROOT, capture_output=True, timeout=30, check=False)
        assert result.returncode == 2
        assert message in result.stderr


async def _raw_query(bus: Bus, rel: str, payload: bytes) -> RandomGoalReply:
    """Query with raw bytes (which a typed query cannot send); an error reply raises QueryError."""
    loop = asyncio.get_running_loop()
    done: asyncio.Future[tuple[bool, bytes]] = loop.create_future()

    def settle_once(result: tuple[bool, bytes]) -> None:
        if not done.done():
            done.set_result(result)

    def on_reply(reply: zenoh.Reply) -> None:
        ok = reply.ok is not None
        sample = reply.ok if reply.ok is not None else reply.err
        loop.call_soon_threadsafe(settle_once, (ok, sample.payload.to_bytes() if sample is not None else b""))

    bus.session.get(bus.key(rel), on_reply, payload=payload, encoding=ENCODING, timeout=2.0)
    ok, data = await asyncio.wait_for(done, 5)
    if not ok:
        err = decode(ServiceError, data)
        raise QueryError(rel, err.error, err.detail)
    return decode(RandomGoalReply, data)
