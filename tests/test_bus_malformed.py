"""Malformed payloads (bad JSON, wrong schema, NaN, huge, empty) are logged and dropped; the
subscriber, the reliable queue and the queryable keep working."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math

import pytest
from conftest import wait_matching, wait_queryable

from bus_schema import keys
from bus_schema.bus import Bus, QueryError
from bus_schema.codec import MAX_PAYLOAD, DecodeError, decode, encode
from bus_schema.messages import LaserScan, Odometry, RandomGoalReply, RandomGoalRequest

GOOD = Odometry(stamp=1.0, x=0.5, y=-0.5, yaw=0.1, linear_x=0.2, angular_z=0.0)

BAD_PAYLOADS = {
    "bad_json": b'{"stamp": 1.0, "x": ',
    "wrong_schema": b'{"stamp": 1.0, "engaged": true}',
    "wrong_type": b'{"stamp": "soon", "x": 0, "y": 0, "yaw": 0, "linear_x": 0, "angular_z": 0}',
    "nan": b'{"stamp": 1.0, "x": NaN, "y": 0.0, "yaw": 0.0, "linear_x": 0.0, "angular_z": 0.0}',
    "infinity": b'{"stamp": 1.0, "x": 0.0, "y": Infinity, "yaw": 0.0, "linear_x": 0.0, "angular_z": 0.0}',
    "out_of_range": b'{"stamp": -1.0, "x": 0.0, "y": 0.0, "yaw": 0.0, "linear_x": 0.0, "angular_z": 0.0}',
    "extra_field": b'{"stamp": 1.0, "x": 0.0, "y": 0.0, "yaw": 0.0, "linear_x": 0.0, "angular_z": 0.0, "z": 1}',
    "huge": b'{"pad": "' + b"x" * (MAX_PAYLOAD + 16) + b'"}',
    "empty": b"",
    "not_utf8": b"\xff\xfe\x00{",
    "deep_nesting": b"[" * 100_000 + b"]" * 100_000,
}


class TestMalformedPayloads:
    @pytest.mark.parametrize("kind", list(BAD_PAYLOADS))
    async def test_latest_drops_and_logs_then_keeps_working(
        self, bus: Bus, bus2: Bus, kind: str, caplog: pytest.LogCaptureFixture
    ) -> None:
        """A bad payload is counted, logged with its key, dropped; the next good one arrives."""
        sub = bus.latest(keys.odom("robot1"), Odometry)
        await wait_matching(bus2, keys.odom("robot1"))
        with caplog.at_level(logging.WARNING, logger="auro.bus.rejected"):
            bus2.put_raw(keys.odom("robot1"), BAD_PAYLOADS[kind])
            # Zenoh drops (rather than blocks) a sample behind a congested link, as after the
            # huge payload, so the good message is repeated until it lands.
            async with asyncio.timeout(20):
                while sub.value is None or sub.rejected == 0:
                    bus2.publish(keys.odom("robot1"), GOOD)
                    with contextlib.suppress(TimeoutError):
                        await sub.next(0.5)
        assert sub.rejected == 1
        assert sub.received >= 1
        assert sub.value == GOOD
        messages = [r.getMessage() for r in caplog.records if r.name == "auro.bus.rejected"]
        assert len(messages) == 1
        assert f"{bus.namespace}/robot1/odom" in messages[0]
        assert "not a valid Odometry" in messages[0]

    async def test_reliable_queue_keeps_good_messages_around_bad_ones(self, bus: Bus, bus2: Bus) -> None:
        """Bad payloads between good ones leave the queue holding exactly the good ones, in order."""
        sub = bus.reliable(keys.odom("robot1"), Odometry, maxsize=100)
        await wait_matching(bus2, keys.odom("robot1"))
        for i, payload in enumerate(BAD_PAYLOADS.values()):
            bus2.publish(keys.odom("robot1"), GOOD.model_copy(update={"stamp": float(i)}))
            bus2.put_raw(keys.odom("robot1"), payload)
            await asyncio.sleep(0.005)  # odometry is a dropping stream: no burst for a loaded router to drop
        bus2.publish(keys.odom("robot1"), GOOD.model_copy(update={"stamp": 99.0}))
        stamps = [(await sub.recv(10)).msg.stamp for _ in range(len(BAD_PAYLOADS) + 1)]
        assert stamps == [*map(float, range(len(BAD_PAYLOADS))), 99.0]
        assert sub.rejected == len(BAD_PAYLOADS)

    async def test_repeated_bad_payloads_are_rate_limited_in_the_log(
        self, bus: Bus, bus2: Bus, caplog: pytest.LogCaptureFixture
    ) -> None:
        """A flood of bad payloads on one key logs one line, yet every one is counted."""
        sub = bus.latest(keys.odom("robot1"), Odometry)
        await wait_matching(bus2, keys.odom("robot1"))
        with caplog.at_level(logging.WARNING, logger="auro.bus.rejected"):
            for _ in range(50):
                bus2.put_raw(keys.odom("robot1"), b"{")
            bus2.publish(keys.odom("robot1"), GOOD)
            await sub.next(10)
        assert sub.rejected == 50
        assert len([r for r in caplog.records if r.name == "auro.bus.rejected"]) == 1

    async def test_queryable_refuses_raw_garbage_with_bad_request(self, bus: Bus, bus2: Bus) -> None:
        """A query whose payload is not JSON gets BAD_REQUEST and the queryable still answers."""
        bus.serve("svc/echo", RandomGoalRequest, lambda r: RandomGoalReply(x=r.x, y=r.y, yaw=r.yaw))
        await wait_queryable(bus2, "svc/echo")
        # The raw get blocks its thread until the reply, and the queryable answers on this loop.
        replies = await asyncio.to_thread(lambda: list(bus2.session.get(bus2.key("svc/echo"), payload=b"{garbage", timeout=5)))
        reply = replies[0]
        assert reply.err is not None
        assert b"BAD_REQUEST" in reply.err.payload.to_bytes()
        ok = await bus2.query("svc/echo", RandomGoalRequest(x=1.0, y=2.0), RandomGoalReply, timeout=5)
        assert ok.y == 2.0
        with pytest.raises(QueryError, match="BAD_REQUEST"):
            await bus2.query("svc/echo", GOOD, RandomGoalReply, timeout=5)


class TestLaserScanBounds:
    @pytest.mark.parametrize(
        ("angle_min", "angle_increment"),
        [(1e300, 0.0175), (-7.0, 0.0175), (0.0, 1e300), (0.0, 7.0), (0.0, 0.0)],
    )
    def test_angles_beyond_one_turn_are_refused(self, angle_min: float, angle_increment: float) -> None:
        """angle_min beyond +-2 pi and an increment outside (0, 2 pi] fail validation."""
        payload = encode(LaserScan(stamp=0.0, angle_min=0.0, angle_increment=0.0175, range_min=0.12, range_max=3.5,
                                   ranges=[1.0]))  # fmt: skip
        body = json.loads(payload) | {"angle_min": angle_min, "angle_increment": angle_increment}
        with pytest.raises(DecodeError, match="angle"):
            decode(LaserScan, json.dumps(body).encode())

    def test_the_simulators_scan_is_valid(self) -> None:
        """A full turn of 360 rays starting at -pi or 0 validates."""
        for start in (0.0, -math.pi, 2 * math.pi):
            LaserScan(stamp=0.0, angle_min=start, angle_increment=2 * math.pi / 360, range_min=0.12, range_max=3.5,
                      ranges=[1.0] * 360)  # fmt: skip
