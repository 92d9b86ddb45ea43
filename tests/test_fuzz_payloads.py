"""Bad input on the bus: the fuzz targets are the registry's, hostile draws are valid and reach
the schema's edges, malformed payloads are dropped and logged, queryables refuse malformed
requests with BAD_REQUEST, and the pure services never fail on valid requests."""

from __future__ import annotations

import asyncio
import json
import logging

import pytest
from conftest import wait_matching, wait_queryable
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import BaseModel

from bus_schema import keys, registry, world
from bus_schema.bus import Bus
from bus_schema.codec import decode
from bus_schema.messages import (
    Colour,
    EStop,
    Item,
    ItemAssessmentReply,
    ItemAssessmentRequest,
    ItemHolders,
    NavCancel,
    NavCancelResponse,
    NavGoal,
    NavThroughPoses,
    RandomGoalRequest,
    Twist,
)
from deploy.fuzz import (
    EXAMPLES,
    _with,
    draw,
    example_payload,
    hostile,
    malformed,
    oversize_payload,
    query_raw,
    rejected,
    targets,
)
from services.item_assessment.assess import Camera, assess
from services.nav.costmap import Costmap
from services.nav.navigator import GoalSpec, Navigator
from services.random_goal.goal import RandomGoalGenerator

_TYPES = sorted({t.message_type for t in targets(1)}, key=lambda t: t.__name__)


class TestStrategies:
    @pytest.mark.parametrize("message_type", list(EXAMPLES), ids=lambda t: t.__name__)
    def test_every_example_is_a_valid_message(self, message_type: type[BaseModel]) -> None:
        """The payloads the mutations start from decode, so each mutation breaks exactly what it changes."""
        decode(message_type, json.dumps(EXAMPLES[message_type]).encode())

    def test_targets_are_every_topic_and_queryable_of_the_registry(self) -> None:
        """The fuzz targets are the registry's, fleet keys included, expanded per robot and per paced participant."""
        found = targets(2)
        entries = {t.entry for t in found}
        assert entries == {e.key for e in registry.ENTRIES if e.kind is not registry.Kind.TOKEN}
        rels = {t.rel for t in found}
        for robot in world.robot_ids(2):
            assert {keys.fleet_state(robot), keys.nav_goal(robot), keys.cmd_vel(robot)} <= rels
        assert {keys.WORLD_ITEMS, keys.WORLD_COVERAGE, keys.ITEM_LOG, keys.SIM_ITEM_LOG_HISTORY} <= rels
        assert {t.rel for t in found if t.query} == {
            keys.SIM_ITEM_LOG_HISTORY, keys.SIM_TELEPORT, keys.SVC_ITEM_ASSESSMENT, keys.SVC_RANDOM_GOAL,
            *(k(r) for r in world.robot_ids(2)
              for k in (keys.nav_goal, keys.nav_cancel, keys.nav_through_poses, keys.nav_result, keys.pose_initial,
                        keys.nav_spin, keys.nav_backup, keys.nav_drive_on_heading, keys.nav_wait, keys.nav_clear_costmap)),
            *(f"{p}/param/{verb}" for verb in ("get", "set")
              for p in registry.process_names(registry.BY_KEY["{process}/param/get"].publishers, world.robot_ids(2))),
        }  # fmt: skip

    @pytest.mark.parametrize("message_type", _TYPES, ids=lambda t: t.__name__)
    def test_hostile_messages_are_valid_and_reach_the_edges(self, message_type: type[BaseModel]) -> None:
        """Every hostile draw decodes (the schema accepts it), and the draws are varied."""
        corpus = draw(hostile(message_type), 60, seed=3)
        assert len(set(corpus)) >= 30
        for payload in corpus:
            decode(message_type, payload)

    @pytest.mark.parametrize("message_type", _TYPES, ids=lambda t: t.__name__)
    def test_every_message_type_can_be_malformed(self, message_type: type[BaseModel]) -> None:
        """A type without a hand-written example still gets malformed payloads (from a drawn example)."""
        assert all(rejected(message_type, p) for p in draw(malformed(message_type), 10, seed=4))

    def test_hostile_extremes(self) -> None:
        """The hostile corpora hold the named hostile cases: top speeds, far-future stamps, unreachable goals."""
        twists = [decode(Twist, p) for p in draw(hostile(Twist), 200, seed=5)]
        assert any(abs(t.linear_x) == 5.0 for t in twists) and any(abs(t.angular_z) == 20.0 for t in twists)
        assert any(t.stamp >= 1e9 for t in twists) and any(t.stamp == 0.0 for t in twists)
        grid = world.occupancy_grid(True)
        costmap = Costmap(grid)
        goals = [decode(NavGoal, p) for p in draw(hostile(NavGoal), 200, seed=6)]
        assert all(not costmap.in_bounds(g.x, g.y) or not costmap.static_free_near(g.x, g.y, g.xy_tolerance) for g in goals)
        assert any(world.distance_to_static(g.x, g.y) < 0 and costmap.in_bounds(g.x, g.y) for g in goals)
        navigator = Navigator(costmap)
        routes = [decode(NavThroughPoses, p) for p in draw(hostile(NavThroughPoses), 100, seed=8)]
        for r in routes:
            *via, last = r.poses
            spec = GoalSpec(r.goal_id, last.x, last.y, last.yaw, r.xy_tolerance, via=tuple((w.x, w.y) for w in via),
                            through_poses=True)  # fmt: skip
            assert navigator.refusal(spec) is not None, r
        assert any(len(r.poses) > 1 for r in routes)
        holders = [decode(ItemHolders, p) for p in draw(hostile(ItemHolders), 100, seed=7)]
        assert any(h.robot_id not in world.robot_ids(3) for msg in holders for h in msg.data)

    def test_every_float_field_refuses_nan_and_infinity(self) -> None:
        """No float of any bus message accepts NaN or inf (so hostile floats are finite by construction)."""
        for message_type in _TYPES:
            example = example_payload(message_type)
            for name, value in example.items():
                if isinstance(value, float):
                    for bad in ("NaN", "Infinity", "-Infinity"):
                        assert rejected(message_type, _with(example, name, bad)), (message_type.__name__, name, bad)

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
        await wait_matching(bus, keys.ESTOP)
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
        await wait_queryable(bus, "svc/cancel")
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
