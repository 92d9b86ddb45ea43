"""Bad input on the bus: hypothesis-drawn malformed payloads are dropped and logged, queryables
refuse malformed requests with BAD_REQUEST, and the pure services never fail on valid requests."""

from __future__ import annotations

import asyncio
import json
import logging

import pytest
from conftest import settle
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import BaseModel

from bus_schema import keys, world
from bus_schema.bus import Bus
from bus_schema.codec import decode
from bus_schema.messages import (
    Colour,
    EStop,
    Item,
    ItemAssessmentReply,
    ItemAssessmentRequest,
    NavCancel,
    NavCancelResponse,
    RandomGoalRequest,
)
from deploy.fuzz import EXAMPLES, draw, malformed, oversize_payload, query_raw, rejected, targets
from services.item_assessment.assess import Camera, assess
from services.random_goal.goal import RandomGoalGenerator


class TestStrategies:
    @pytest.mark.parametrize("message_type", list(EXAMPLES), ids=lambda t: t.__name__)
    def test_every_example_is_a_valid_message(self, message_type: type[BaseModel]) -> None:
        """The payloads the mutations start from decode, so each mutation breaks exactly what it changes."""
        decode(message_type, json.dumps(EXAMPLES[message_type]).encode())

    def test_every_mission_key_has_a_message_type_with_an_example(self) -> None:
        """The fuzz targets cover every robot key and every global key, each with an example."""
        found = targets(2)
        rels = {t.rel for t in found}
        for robot in world.robot_ids(2):
            for key in (keys.cmd_vel, keys.odom, keys.scan, keys.items, keys.camera, keys.pose, keys.state,
                        keys.nav_feedback, keys.nav_status, keys.nav_plan, keys.nav_goal, keys.nav_cancel):  # fmt: skip
                assert key(robot) in rels
        assert {keys.CLOCK, keys.ITEM_LOG, keys.ITEM_HOLDERS, keys.ESTOP, keys.SIM_TRUTH, keys.SVC_RANDOM_GOAL} <= rels
        assert all(t.message_type in EXAMPLES for t in found)

    def test_draws_are_reproducible_and_varied(self) -> None:
        """The same seed draws the same corpus; a corpus holds many distinct payloads."""
        first = draw(malformed(EStop), 30, seed=7)
        assert first == draw(malformed(EStop), 30, seed=7)
        assert len(set(first)) >= 20
        assert all(rejected(EStop, p) for p in first)

    def test_oversize_payload_is_refused(self) -> None:
        """A payload over the codec's limit is refused before parsing."""
        assert rejected(EStop, oversize_payload())


class TestOnTheBus:
    async def test_subscription_drops_and_logs_malformed_payloads_and_keeps_working(
        self, bus: Bus, bus2: Bus, caplog: pytest.LogCaptureFixture
    ) -> None:
        """Every malformed payload is dropped (counted, logged rate-limited); a valid message after them arrives."""
        corpus = draw(malformed(EStop), 40, seed=1)
        sub = bus2.latest(keys.ESTOP, EStop)
        await settle()
        with caplog.at_level(logging.WARNING, logger="auro.bus.rejected"):
            for payload in corpus:
                bus.put_raw(keys.ESTOP, payload)
                await asyncio.sleep(0.005)  # raw puts drop under congestion: no burst to lose
            bus.publish(keys.ESTOP, EStop(engaged=True, source="valid"))
            msg = await sub.next(10)
        while sub.rejected + sub.received < len(corpus) + 1:  # the valid one may overtake late drops
            await sub.next(10)
        assert msg.source == "valid"
        assert sub.rejected == len(corpus)
        lines = [r for r in caplog.records if "dropped message on" in r.getMessage()]
        assert 1 <= len(lines) <= 2  # rate-limited: one line per key per 5 s

    async def test_queryable_refuses_malformed_requests(self, bus: Bus, bus2: Bus) -> None:
        """Each malformed request gets a BAD_REQUEST error reply; the queryable still answers valid ones."""
        bus2.serve("svc/cancel", NavCancel, lambda m: NavCancelResponse(goal_id=m.goal_id, canceled=True))
        await settle()
        codes = [await query_raw(bus, "svc/cancel", p) for p in draw(malformed(NavCancel), 25, seed=2)]
        assert set(codes) == {"BAD_REQUEST"}
        reply = await bus.query("svc/cancel", NavCancel(goal_id="ok"), NavCancelResponse)
        assert reply.canceled


_ITEMS = st.builds(
    Item,
    x=st.integers(-2000, 2000),
    y=st.integers(-2000, 2000),
    diameter=st.integers(0, 2000),
    colour=st.sampled_from(list(Colour)),
    value=st.integers(0, 1000),
)
_COORD = st.floats(-10.0, 10.0, allow_nan=False)


class TestPureServicesOnEdgeRequests:
    @settings(max_examples=150, deadline=None)
    @given(
        items=st.lists(_ITEMS, max_size=40),
        previous=st.integers(0, 1000),
        threshold=st.integers(0, 1000),
    )
    def test_item_assessment_answers_any_valid_request(self, items: list[Item], previous: int, threshold: int) -> None:
        """Zero diameters, huge pixel offsets and extreme thresholds still give a valid reply."""
        request = ItemAssessmentRequest(items=items, previous_value=previous, value_threshold=threshold)
        reply = assess(request, Camera(world.FOCAL_LENGTH, world.ITEM_DIAMETER))
        ItemAssessmentReply.model_validate(reply.model_dump())

    @settings(max_examples=60, deadline=None)
    @given(x=_COORD, y=_COORD, yaw=st.floats(-10.0, 10.0, allow_nan=False))
    def test_random_goal_answers_from_anywhere(self, x: float, y: float, yaw: float) -> None:
        """A request from outside the arena or inside a wall still yields a free goal in the arena."""
        generator = _generator()
        request = RandomGoalRequest(robot_id="robot1", x=x, y=y, yaw=yaw)
        gx, gy, _ = generator.goal(request.x, request.y)
        assert world.INTERIOR_X[0] < gx < world.INTERIOR_X[1] and world.INTERIOR_Y[0] < gy < world.INTERIOR_Y[1]


_GENERATOR: list[RandomGoalGenerator] = []


def _generator() -> RandomGoalGenerator:
    if not _GENERATOR:
        _GENERATOR.append(RandomGoalGenerator(world.occupancy_grid(True), seed=0))
    return _GENERATOR[0]
