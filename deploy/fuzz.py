"""Malformed bus payloads for fault tests: hypothesis strategies and a bounded fuzzing campaign.

`malformed(message_type)` draws payloads that the message's schema must refuse: empty bodies,
bad JSON, JSON of the wrong shape, missing / unknown / wrongly typed fields, NaN and infinities,
negative or huge numbers, over-long lists and strings. Every drawn payload is checked against
`bus_schema.codec.decode` (the filter), so a payload the schema would accept is never sent.
`targets(robots)` lists every key of `bus_schema.keys` a mission uses, with its message type,
and `Fuzzer` publishes a seeded corpus to all of them, and malformed queries to every queryable,
spread over a mission's sim time.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import seed as hypothesis_seed
from hypothesis import strategies as st
from pydantic import BaseModel

from bus_schema import keys
from bus_schema.bus import Bus
from bus_schema.codec import ENCODING, MAX_PAYLOAD, DecodeError, decode
from bus_schema.messages import (
    CameraFrame,
    Clock,
    EStop,
    FsmState,
    ItemAssessmentRequest,
    ItemHolders,
    ItemList,
    ItemLog,
    ItemLogHistoryRequest,
    LaserScan,
    MissionInfo,
    NavCancel,
    NavFeedback,
    NavGoal,
    NavPlan,
    NavStatus,
    Odometry,
    PaceAck,
    RandomGoalRequest,
    RobotPose,
    ServiceError,
    SimTruth,
    Twist,
)
from bus_schema.world import robot_ids

log = logging.getLogger("auro.fuzz")

_ITEM = {"x": 10, "y": -5, "diameter": 20, "colour": "RED", "value": 5}
_ROBOT_TRUTH = {"robot_id": "robot1", "x": -3.5, "y": 0.0, "yaw": 0.0, "holding": None, "in_collision": False,
                "min_clearance": 0.5}  # fmt: skip
_ITEM_TRUTH = {"item_id": 0, "colour": "BLUE", "value": 15, "x": 1.0, "y": 1.5, "cluster": 0, "held_by": None}

# One valid payload per message type: the mutations below break one thing at a time in it.
EXAMPLES: dict[type[BaseModel], dict[str, Any]] = {
    Clock: {"stamp": 1.0, "speed": 0.0},
    PaceAck: {"participant": "controller-robot1", "awaiting": 1.0},
    Twist: {"stamp": 1.0, "linear_x": 0.1, "angular_z": 0.2},
    Odometry: {"stamp": 1.0, "x": 0.1, "y": 0.0, "yaw": 0.0, "linear_x": 0.1, "angular_z": 0.0},
    LaserScan: {
        "stamp": 1.0,
        "angle_min": 0.0,
        "angle_increment": 0.0175,
        "range_min": 0.12,
        "range_max": 3.5,
        "ranges": [1.0, None, 2.0],
    },
    ItemList: {"stamp": 1.0, "items": [_ITEM]},
    CameraFrame: {"stamp": 1.0, "width": 640, "height": 480, "jpeg_base64": "AAAA"},
    RobotPose: {"stamp": 1.0, "x": -3.5, "y": 0.0, "yaw": 0.0, "localised": True},
    ItemHolders: {"stamp": 1.0, "data": [{"robot_id": "robot1", "holding_item": False, "item_colour": None, "item_value": 0}]},
    ItemLog: {
        "stamp": 1.0,
        "red_count": 0,
        "green_count": 0,
        "blue_count": 0,
        "total_count": 0,
        "red_value": 0,
        "green_value": 0,
        "blue_value": 0,
        "total_value": 0,
    },
    NavGoal: {
        "goal_id": "fuzz-1",
        "x": 0.0,
        "y": 0.0,
        "yaw": None,
        "xy_tolerance": 0.25,
        "yaw_tolerance": 0.25,
        "time_limit": None,
        "behaviour": "SEARCH",
    },
    NavCancel: {"goal_id": "fuzz-1"},
    NavFeedback: {
        "stamp": 1.0,
        "goal_id": "fuzz-1",
        "distance_remaining": 1.0,
        "estimated_time_remaining": 4.0,
        "navigation_time": 1.0,
        "number_of_recoveries": 0,
        "x": 0.0,
        "y": 0.0,
        "yaw": 0.0,
    },
    NavStatus: {"stamp": 1.0, "goal_id": "fuzz-1", "state": "ACTIVE", "reason": "NONE", "detail": ""},
    NavPlan: {"stamp": 1.0, "goal_id": "fuzz-1", "points": [[0.0, 0.0], [0.5, 0.5]]},
    ItemAssessmentRequest: {"items": [_ITEM], "previous_value": 0, "value_threshold": 0},
    RandomGoalRequest: {"robot_id": "robot1", "x": -3.5, "y": 0.0, "yaw": 0.0},
    ItemLogHistoryRequest: {"after": 0.0, "limit": 10},
    FsmState: {
        "stamp": 1.0,
        "robot_id": "robot1",
        "state": "CHECK_ITEMS",
        "previous": None,
        "reason": "",
        "strategy": "seed",
    },
    EStop: {"stamp": 1.0, "engaged": False, "source": "fuzz"},
    SimTruth: {"stamp": 1.0, "robots": [_ROBOT_TRUTH], "items": [_ITEM_TRUTH], "score": 0},
    MissionInfo: {"stamp": 1.0, "robots": 1, "seed": 0, "duration": 60.0, "obstacles": True, "camera": "fast"},
}


def rejected(message_type: type[BaseModel], payload: bytes) -> bool:
    """Whether the schema of `message_type` refuses `payload` (what a fuzz payload must be)."""
    try:
        decode(message_type, payload)
    except DecodeError:
        return True
    return False


# --- strategies ---------------------------------------------------------------------------------

_WRONG_VALUES = st.one_of(
    st.none(), st.booleans(), st.text(max_size=8), st.lists(st.integers(), max_size=3),
    st.dictionaries(st.text(max_size=4), st.integers(), max_size=2), st.integers(), st.floats(allow_nan=False),
)  # fmt: skip
_HUGE_NUMBERS = st.sampled_from([-1e308, 1e308, -(2**63), 2**64, -1, -1e-9, 1e12, 10**30, -2.5e6, 7e5])
_NON_FINITE = st.sampled_from(["NaN", "Infinity", "-Infinity", "1e999", "-1e999"])


def _dumps(value: object) -> bytes:
    return json.dumps(value, separators=(",", ":")).encode()


def _with(example: dict[str, Any], name: str, raw: str) -> bytes:
    """The example with field `name` set to the raw JSON token `raw` (NaN is not valid JSON)."""
    marker = "\u0000FUZZ\u0000"
    text = json.dumps({**example, name: marker}, separators=(",", ":"))
    return text.replace(json.dumps(marker), raw).encode()


def _numeric_fields(example: dict[str, Any]) -> list[str]:
    return [k for k, v in example.items() if isinstance(v, int | float) and not isinstance(v, bool)]


def _list_fields(example: dict[str, Any]) -> list[str]:
    return [k for k, v in example.items() if isinstance(v, list) and v]


def malformed(message_type: type[BaseModel]) -> st.SearchStrategy[bytes]:
    """Payloads that `message_type`'s schema must refuse (see the module docstring)."""
    example = EXAMPLES[message_type]
    good = _dumps(example)
    names = sorted(example)
    numeric = _numeric_fields(example)
    lists = _list_fields(example)
    branches: list[st.SearchStrategy[bytes]] = [
        st.just(b""),
        st.binary(min_size=1, max_size=64),  # mostly not JSON at all
        st.integers(1, len(good) - 1).map(lambda n: good[:n]),  # truncated JSON
        st.sampled_from([b"null", b"true", b"0", b'"text"', b"[]", b"{}", b"[1,2,3]", b"\xff\xfe{}", b"{" * 2000]),
        _WRONG_VALUES.map(_dumps),  # the wrong JSON type at the root
        st.sampled_from(names).map(lambda n: _dumps({k: v for k, v in example.items() if k != n})),  # a field missing
        st.text(min_size=1, max_size=12).filter(lambda k: k not in example).map(lambda k: _dumps({**example, k: 1})),
        st.tuples(st.sampled_from(names), _WRONG_VALUES).map(lambda nv: _dumps({**example, nv[0]: nv[1]})),
        st.tuples(st.sampled_from(names), st.text(min_size=300, max_size=3000)).map(
            lambda nv: _dumps({**example, nv[0]: nv[1]})
        ),  # over-long strings where strings are bounded, strings where numbers belong
    ]
    if numeric:
        branches.append(st.tuples(st.sampled_from(numeric), _NON_FINITE).map(lambda nt: _with(example, *nt)))
        branches.append(st.tuples(st.sampled_from(numeric), _HUGE_NUMBERS).map(lambda nv: _dumps({**example, nv[0]: nv[1]})))
    if lists:
        # Far past every max_length of the schema (256 items, 4096 rays, 10000 plan points).
        branches.append(
            st.tuples(st.sampled_from(lists), st.integers(10_001, 20_000)).map(
                lambda nn: _dumps({**example, nn[0]: example[nn[0]][:1] * nn[1]})
            )
        )
    return st.one_of(*branches).filter(lambda p: rejected(message_type, p))


def draw(strategy: st.SearchStrategy[bytes], count: int, seed: int) -> list[bytes]:
    """Up to `count` examples of `strategy`, reproducibly for `seed`, through hypothesis's
    ordinary test runner (so its shrinking-free generation and health checks apply)."""
    drawn: list[bytes] = []

    @hypothesis_seed(seed)
    @settings(
        max_examples=count, database=None, phases=[Phase.generate], deadline=None,
        suppress_health_check=list(HealthCheck),
    )  # fmt: skip
    @given(strategy)
    def collect(payload: bytes) -> None:
        drawn.append(payload)

    collect()
    return drawn[:count]


# --- the keys of a mission -----------------------------------------------------------------------


@dataclass(frozen=True)
class Target:
    rel: str  # relative key
    message_type: type[BaseModel]
    query: bool = False  # a queryable (malformed queries) rather than a subscription (puts)


def targets(robots: int) -> list[Target]:
    """Every key of `bus_schema.keys` that a mission of `robots` robots publishes or serves."""
    found = [
        Target(keys.CLOCK, Clock), Target(keys.ITEM_HOLDERS, ItemHolders), Target(keys.ITEM_LOG, ItemLog),
        Target(keys.ESTOP, EStop), Target(keys.SIM_TRUTH, SimTruth), Target(keys.SIM_MISSION, MissionInfo),
        Target(keys.SVC_ITEM_ASSESSMENT, ItemAssessmentRequest, query=True),
        Target(keys.SVC_RANDOM_GOAL, RandomGoalRequest, query=True),
        Target(keys.SIM_ITEM_LOG_HISTORY, ItemLogHistoryRequest, query=True),
    ]  # fmt: skip
    for robot in robot_ids(robots):
        found += [
            Target(keys.cmd_vel(robot), Twist), Target(keys.odom(robot), Odometry), Target(keys.scan(robot), LaserScan),
            Target(keys.items(robot), ItemList), Target(keys.camera(robot), CameraFrame), Target(keys.pose(robot), RobotPose),
            Target(keys.state(robot), FsmState), Target(keys.nav_feedback(robot), NavFeedback),
            Target(keys.nav_status(robot), NavStatus), Target(keys.nav_plan(robot), NavPlan),
            Target(keys.pace(f"controller-{robot}"), PaceAck), Target(keys.pace(f"nav_planner-{robot}"), PaceAck),
            Target(keys.nav_goal(robot), NavGoal, query=True), Target(keys.nav_cancel(robot), NavCancel, query=True),
        ]  # fmt: skip
    return found


# --- the campaign ---------------------------------------------------------------------------------


@dataclass
class FuzzStats:
    puts: Counter[str] = field(default_factory=Counter)  # per key
    queries: Counter[str] = field(default_factory=Counter)
    replies: Counter[str] = field(default_factory=Counter)  # "key: code" of each query's answer
    bad_replies: list[str] = field(default_factory=list)  # queries answered with anything but an error

    @property
    def total(self) -> int:
        return sum(self.puts.values()) + sum(self.queries.values())


async def query_raw(bus: Bus, rel: str, payload: bytes, timeout: float = 2.0) -> str:
    """Send `payload` as the body of a query on `rel`; returns the ServiceError code of the
    answer, "OK" for a normal reply, or "NO_REPLY"."""
    loop = asyncio.get_running_loop()
    done: asyncio.Future[str] = loop.create_future()

    def settle(code: str) -> None:
        if not done.done():
            done.set_result(code)

    def on_reply(reply: zenoh.Reply) -> None:
        if reply.ok is not None:
            code = "OK"
        else:
            body = reply.err.payload.to_bytes() if reply.err is not None else b""
            try:
                code = decode(ServiceError, body).error
            except DecodeError:
                code = "UNDECODABLE_ERROR"
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(settle, code)

    def on_drop() -> None:
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(settle, "NO_REPLY")

    bus.session.get(
        bus.key(rel), zenoh.handlers.Callback(on_reply, on_drop), payload=payload, encoding=ENCODING, timeout=timeout,
        target=zenoh.QueryTarget.BEST_MATCHING,
    )  # fmt: skip
    try:
        return await asyncio.wait_for(done, timeout + 0.5)
    except TimeoutError:
        return "NO_REPLY"


class Fuzzer:
    """Publishes `per_key` malformed payloads to every put target and sends `per_key` malformed
    queries to every queryable, in `rounds` bursts spread evenly over sim time [start, end]."""

    def __init__(self, robots: int, per_key: int = 12, seed: int = 0, rounds: int = 6) -> None:
        self.targets = targets(robots)
        self.rounds = rounds
        self.stats = FuzzStats()
        corpora: dict[type[BaseModel], list[bytes]] = {}
        for i, message_type in enumerate(sorted({t.message_type for t in self.targets}, key=lambda m: m.__name__)):
            corpora[message_type] = draw(malformed(message_type), per_key, seed * 1000 + i)
        self.corpora = corpora

    async def run(self, bus: Bus, now: Callable[[], float], start: float, end: float) -> FuzzStats:
        """Fuzz while sim time (`now()`) goes from `start` to `end` [s]."""
        rounds = max(1, self.rounds)
        for r in range(rounds):
            due = start + (end - start) * r / rounds
            while now() < due:  # noqa: ASYNC110  (sim time is polled: it has no wall schedule)
                await asyncio.sleep(0.02)
            await self._round(bus, r, rounds)
        return self.stats

    async def _round(self, bus: Bus, r: int, rounds: int) -> None:
        for target in self.targets:
            corpus = self.corpora[target.message_type]
            share = corpus[r::rounds]
            for payload in share:
                if target.query:
                    code = await query_raw(bus, target.rel, payload)
                    self.stats.queries[target.rel] += 1
                    self.stats.replies[f"{target.rel}: {code}"] += 1
                    if code == "OK":
                        self.stats.bad_replies.append(f"{target.rel} accepted {payload[:80]!r}")
                else:
                    bus.put_raw(target.rel, payload)
                    self.stats.puts[target.rel] += 1
            await asyncio.sleep(0)
        puts = [t for t in self.targets if not t.query]
        big = puts[r * 7 % len(puts)]
        bus.put_raw(big.rel, oversize_payload())  # over the 4 MiB limit: refused before parsing
        self.stats.puts[big.rel] += 1


def oversize_payload() -> bytes:
    """A JSON array just over the codec's 4 MiB limit."""
    n = MAX_PAYLOAD // 2 + 8
    return b"[" + b"0," * n + b"0]"


def summarise(stats: FuzzStats) -> str:
    codes: Counter[str] = Counter()
    for key, n in stats.replies.items():
        codes[key.rsplit(": ", 1)[1]] += n
    return (
        f"{sum(stats.puts.values())} malformed puts on {len(stats.puts)} keys, "
        f"{sum(stats.queries.values())} malformed queries on {len(stats.queries)} queryables "
        f"(answers: {', '.join(f'{c} {n}' for c, n in sorted(codes.items())) or 'none'})"
    )
