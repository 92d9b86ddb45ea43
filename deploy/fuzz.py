"""Bad bus input for fault tests: hypothesis strategies and a bounded fuzzing campaign.

`malformed(message_type)` draws payloads that the message's schema must refuse: empty bodies,
bad JSON, JSON of the wrong shape, missing / unknown / wrongly typed fields, NaN and infinities,
negative or huge numbers, over-long lists and strings (each checked against
`bus_schema.codec.decode`, so a payload the schema would accept is never sent as malformed).
`hostile(message_type)` draws messages the schema accepts but a careless receiver would not
survive: every bound at its edge (the fastest speed, the longest list), stamps far in the future
and at zero, any robot's id, totals that go down, detections of items that do not exist, goals
inside obstacles or outside the arena. `targets(robots)` takes every topic and queryable of
`bus_schema.registry`, and `Fuzzer` sends a seeded corpus of both kinds to all of them, spread
over a mission's sim time.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import enum
import json
import logging
import math
import os
import sys
import time
import types
import typing
from collections import Counter
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh
from annotated_types import Ge, Le
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import seed as hypothesis_seed
from hypothesis import strategies as st
from pydantic import BaseModel
from pydantic.fields import FieldInfo

from bus_schema import registry
from bus_schema.bus import Bus
from bus_schema.clock import Clock as SimClock
from bus_schema.codec import ENCODING, MAX_PAYLOAD, DecodeError, decode, encode
from bus_schema.keys import DEFAULT_NAMESPACE
from bus_schema.messages import (
    CameraFrame,
    Clock,
    EStop,
    FsmState,
    InitialPose,
    ItemAssessmentRequest,
    ItemHolders,
    ItemList,
    ItemLog,
    ItemLogHistoryRequest,
    LaserScan,
    MissionInfo,
    NavBackUp,
    NavCancel,
    NavDriveOnHeading,
    NavFeedback,
    NavGoal,
    NavGoalResponse,
    NavPlan,
    NavSpin,
    NavStatus,
    NavThroughPoses,
    Odometry,
    PaceAck,
    RandomGoalRequest,
    RobotPose,
    ServiceError,
    SimTruth,
    Teleport,
    Twist,
    Waypoint,
)
from bus_schema.world import DEFAULT_STRATEGY, MAX_ROBOTS, robot_ids
from bus_schema.zconfig import DEFAULT_PORT
from deploy.argtypes import count, positive_seconds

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
    InitialPose: {
        "x": -3.5,
        "y": 0.0,
        "yaw": 0.0,
        "covariance": [0.01, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0, 0.01],
        "global_localisation": False,
    },
    Teleport: {"robot_id": "robot1", "x": -3.5, "y": 0.0, "yaw": 0.0, "reset_odometry": False},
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
    example = example_payload(message_type)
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


# --- valid but hostile messages ------------------------------------------------------------------

# Stamps a receiver must not trust: zero, far in the future, the largest finite float.
_STAMPS = st.sampled_from([0.0, 1e-9, 3.0e3, 1.0e6, 1.0e9, 1.0e12, 1.7976931348623157e308])
_CHUNK_LIST = 8  # longest list drawn element by element; longer ones repeat one element
_LONGEST_TEXT = 65536  # [chars] a camera frame may hold 4 MB; the oversize payload covers that


def _bounds(constraints: list[Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for c in constraints:
        for name in ("ge", "gt", "le", "lt", "min_length", "max_length", "pattern"):
            value = getattr(c, name, None)
            if value is not None:
                out[name] = value
    return out


def _annotated(tp: Any) -> tuple[Any, list[Any]]:
    """The base type of an Annotated type and its constraints (FieldInfo ones unpacked)."""
    base, *meta = typing.get_args(tp)
    constraints: list[Any] = []
    for item in meta:
        constraints.extend(item.metadata if isinstance(item, FieldInfo) else [item])
    return base, constraints


def _number(tp: type, b: dict[str, Any]) -> st.SearchStrategy[Any]:
    if tp is int:
        lo = b.get("ge", b["gt"] + 1 if "gt" in b else -(2**63))
        hi = b.get("le", b["lt"] - 1 if "lt" in b else 2**63)
        return st.one_of(st.sampled_from(sorted({lo, hi, max(lo, min(hi, 0))})), st.integers(lo, hi))
    lo_f = float(b.get("ge", b.get("gt", -1.7976931348623157e308)))
    hi_f = float(b.get("le", b.get("lt", 1.7976931348623157e308)))
    edges = [
        v for v in (b.get("ge"), b.get("le"), 0.0, 1e-300, 1.0e6)
        if v is not None and (lo_f < v if "gt" in b else lo_f <= v) and (v < hi_f if "lt" in b else v <= hi_f)
    ]  # fmt: skip
    edges += [math.nextafter(lo_f, math.inf)] if "gt" in b else []
    edges += [math.nextafter(hi_f, -math.inf)] if "lt" in b else []
    floats = st.floats(lo_f, hi_f, allow_nan=False, allow_infinity=False, exclude_min="gt" in b, exclude_max="lt" in b)
    return st.one_of(st.sampled_from(sorted(set(edges))), floats) if edges else floats


def field_strategy(tp: Any, constraints: list[Any] | None = None) -> st.SearchStrategy[Any]:
    """Values of annotation `tp` that its pydantic constraints accept, biased to their edges.
    hypothesis' `from_type` reads `Ge`/`Le` but not pydantic's patterns, `allow_inf_nan` or
    constraints inside Optional, so the bus schema's fields are mapped here once."""
    constraints = list(constraints or [])
    origin = typing.get_origin(tp)
    if origin is typing.Annotated:
        base, inner = _annotated(tp)
        return field_strategy(base, constraints + inner)
    b = _bounds(constraints)
    if tp is type(None):
        return st.none()
    if origin in (typing.Union, types.UnionType):
        return st.one_of(*(field_strategy(arg, constraints) for arg in typing.get_args(tp)))
    if origin is list:
        (item,) = typing.get_args(tp)
        element = field_strategy(item)
        lo, hi = b.get("min_length", 0), b.get("max_length", 64)
        short = st.lists(element, min_size=lo, max_size=max(lo, min(hi, _CHUNK_LIST)))
        longest = element.map(lambda e: [e] * hi)  # every list at its limit, cheaply
        return st.one_of(short, longest) if hi > _CHUNK_LIST else short
    if origin is tuple:
        return st.tuples(*(field_strategy(arg) for arg in typing.get_args(tp)))
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        return valid(tp)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return st.sampled_from(list(tp))
    if tp is bool:
        return st.booleans()
    if tp in (int, float):
        return _number(tp, b)
    if tp is str:
        if "pattern" in b:
            return st.from_regex(b["pattern"], fullmatch=True)
        lo, hi = b.get("min_length", 0), b.get("max_length", 64)
        text = st.text(min_size=lo, max_size=min(hi, 16))
        longest_text = min(hi, _LONGEST_TEXT)
        wide = st.just("\u00e9\u2603" * (min(hi, 64) // 2)).filter(lambda t: len(t) >= lo)  # non-ASCII
        return st.one_of(text, st.just("x" * longest_text), wide)
    return st.from_type(tp)


def valid(model: type[BaseModel], **overrides: st.SearchStrategy[Any]) -> st.SearchStrategy[Any]:
    """`st.builds(model)` with every field drawn by `field_strategy` (edges first), `overrides`
    replacing fields; optional fields are sometimes left to their defaults."""
    fields = {}
    for name, info in model.model_fields.items():
        strategy = overrides.get(name, field_strategy(info.annotation, list(info.metadata)))
        fields[name] = strategy
    return st.builds(model, **fields)


def _inside_obstacle() -> st.SearchStrategy[tuple[float, float]]:
    """A point at most 0.071 m from an obstacle's centre: 0.18 m or more inside it (each reaches 0.25 m from its centre)."""
    centres = st.sampled_from([(-1.0, 1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, -1.0)])
    return st.tuples(centres, st.floats(-0.05, 0.05), st.floats(-0.05, 0.05)).map(lambda c: (c[0][0] + c[1], c[0][1] + c[2]))


def _outside_arena() -> st.SearchStrategy[tuple[float, float]]:
    """A point beyond the walls (the interior ends at x -3.975 / 2.975, y +-2.975; walls 0.15 m)."""
    any_ = st.floats(-10.0, 10.0)
    return st.one_of(
        st.tuples(st.floats(3.3, 10.0), any_), st.tuples(st.floats(-10.0, -4.3), any_),
        st.tuples(any_, st.floats(3.3, 10.0)), st.tuples(any_, st.floats(-10.0, -3.3)),
    )  # fmt: skip


# Where a field's hostile values need knowledge of the world, not only of the schema.
_UNREACHABLE = st.one_of(_inside_obstacle(), _outside_arena())
_COORD = field_strategy(float, [Ge(-10.0), Le(10.0)])  # a map coordinate or heading the schema takes
_FUZZ_GOAL_ID = st.text("abcdef0123456789", min_size=1, max_size=8).map(lambda t: f"fuzz-{t}")


def _unreachable_goal(xy: tuple[float, float]) -> st.SearchStrategy[Any]:
    return valid(NavGoal, x=st.just(xy[0]), y=st.just(xy[1]), xy_tolerance=st.floats(0.01, 0.1), goal_id=_FUZZ_GOAL_ID)


def _unreachable_route(xy: tuple[float, float]) -> st.SearchStrategy[Any]:
    """A route with one unreachable waypoint among free ones near home: refused as a whole."""
    bad = st.builds(Waypoint, x=st.just(xy[0]), y=st.just(xy[1]), yaw=st.none() | _COORD)
    free = st.builds(Waypoint, x=st.floats(-3.5, -2.0), y=st.floats(-2.0, 2.0), yaw=st.none())
    poses = st.tuples(st.lists(free, max_size=3), bad, st.lists(free, max_size=3)).map(lambda t: [*t[0], t[1], *t[2]])
    return valid(NavThroughPoses, poses=poses, xy_tolerance=st.floats(0.01, 0.1), goal_id=_FUZZ_GOAL_ID)


HOSTILE_OVERRIDES: dict[type[BaseModel], Callable[[], st.SearchStrategy[Any]]] = {
    # Goals no robot can reach: the planner must refuse them with a reason.
    NavGoal: lambda: _UNREACHABLE.flatmap(_unreachable_goal),
    NavThroughPoses: lambda: _UNREACHABLE.flatmap(_unreachable_route),
    # Motions the planner must refuse with a reason: a time allowance below the shortest it takes.
    NavSpin: lambda: valid(NavSpin, time_allowance=st.floats(0.001, 0.09), goal_id=_FUZZ_GOAL_ID),
    NavBackUp: lambda: valid(NavBackUp, time_allowance=st.floats(0.001, 0.09), goal_id=_FUZZ_GOAL_ID),
    NavDriveOnHeading: lambda: valid(NavDriveOnHeading, time_allowance=st.floats(0.001, 0.09), goal_id=_FUZZ_GOAL_ID),
    # A cancel for a goal that is not active (null would cancel the controller's goal: a legal act).
    NavCancel: lambda: valid(NavCancel, goal_id=_FUZZ_GOAL_ID),
    # InitialPose's validator takes a pose or global relocalisation, never a mix of them.
    InitialPose: lambda: st.one_of(
        valid(InitialPose, x=st.none(), y=st.none(), yaw=st.none(), covariance=st.none(), global_localisation=st.just(True)),
        valid(
            InitialPose,
            x=_COORD,
            y=_COORD,
            yaw=_COORD,
            global_localisation=st.just(False),
            covariance=st.none() | st.lists(field_strategy(float, [Ge(0.0)]), min_size=9, max_size=9),
        ),
    ),
    # The fastest commands the schema allows, beyond the robot's limits.
    Twist: lambda: valid(
        Twist,
        linear_x=st.sampled_from([-5.0, 5.0, 0.27, -0.27]) | st.floats(-5.0, 5.0),
        angular_z=st.sampled_from([-20.0, 20.0, 1.83]) | st.floats(-20.0, 20.0),
    ),
}


def hostile(message_type: type[BaseModel]) -> st.SearchStrategy[bytes]:
    """Encoded messages that `message_type`'s schema accepts, at its edges (see the module docstring)."""
    make = HOSTILE_OVERRIDES.get(message_type)
    stamp = {"stamp": _STAMPS | field_strategy(float, [Ge(0.0)])} if "stamp" in message_type.model_fields else {}
    strategy = make() if make is not None else valid(message_type, **stamp)
    return strategy.map(encode)


def example_payload(message_type: type[BaseModel]) -> dict[str, Any]:
    """A valid payload of `message_type` to mutate: the hand-written one, or one drawn for a new type."""
    if message_type in EXAMPLES:
        return EXAMPLES[message_type]
    drawn = draw(valid(message_type).map(encode), 1, seed=0)
    return dict(json.loads(drawn[0]))


# --- the keys of a mission -----------------------------------------------------------------------


@dataclass(frozen=True)
class Target:
    rel: str  # relative key
    message_type: type[BaseModel]  # the payload of a topic, the request of a queryable
    query: bool = False  # a queryable (queries) rather than a subscription (puts)
    entry: str = ""  # the registry key it comes from, e.g. `{robot}/odom`


def targets(robots: int) -> list[Target]:
    """Every topic and queryable of `bus_schema.registry` in a mission of `robots` robots."""
    found: list[Target] = []
    for entry in registry.ENTRIES:
        if entry.kind is registry.Kind.TOKEN or entry.message is None:
            continue
        query = entry.kind is registry.Kind.QUERYABLE
        found += [Target(rel, entry.message, query, entry.key) for rel in registry.instances(entry, robot_ids(robots))]
    return found


# --- the campaign ---------------------------------------------------------------------------------


@dataclass
class FuzzStats:
    puts: Counter[str] = field(default_factory=Counter)  # per key, malformed and hostile
    hostile_puts: Counter[str] = field(default_factory=Counter)  # per key, the valid but hostile ones
    queries: Counter[str] = field(default_factory=Counter)
    hostile_queries: Counter[str] = field(default_factory=Counter)
    replies: Counter[str] = field(default_factory=Counter)  # "key: code" of each malformed query's answer
    hostile_replies: Counter[str] = field(default_factory=Counter)  # "key: code" of each hostile query's answer
    bad_replies: list[str] = field(default_factory=list)  # malformed queries answered with anything but an error
    accepted_goals: list[str] = field(default_factory=list)  # unreachable goals a planner accepted

    @property
    def total(self) -> int:
        return sum(self.puts.values()) + sum(self.queries.values())

    def per_target(self) -> Counter[str]:
        return self.puts + self.queries


async def query_raw(bus: Bus, rel: str, payload: bytes, timeout: float = 2.0) -> str:
    """Send `payload` as the body of a query on `rel`; returns the ServiceError code of the
    answer, "OK" for a normal reply, or "NO_REPLY"."""
    code, _ = await query_reply(bus, rel, payload, timeout)
    return code


async def query_reply(bus: Bus, rel: str, payload: bytes, timeout: float = 2.0) -> tuple[str, bytes]:
    """Like `query_raw`, also returning the body of the first answer."""
    loop = asyncio.get_running_loop()
    done: asyncio.Future[tuple[str, bytes]] = loop.create_future()

    def settle(code: str, body: bytes) -> None:
        if not done.done():
            done.set_result((code, body))

    def on_reply(reply: zenoh.Reply) -> None:
        if reply.ok is not None:
            code, body = "OK", reply.ok.payload.to_bytes()
        else:
            body = reply.err.payload.to_bytes() if reply.err is not None else b""
            try:
                code = decode(ServiceError, body).error
            except DecodeError:
                code = "UNDECODABLE_ERROR"
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(settle, code, body)

    def on_drop() -> None:
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(settle, "NO_REPLY", b"")

    try:
        bus.session.get(
            bus.key(rel), zenoh.handlers.Callback(on_reply, on_drop), payload=payload, encoding=ENCODING, timeout=timeout,
            target=zenoh.QueryTarget.BEST_MATCHING,
        )  # fmt: skip
    except zenoh.ZError:  # the session closed under a query still queued (the mission ended)
        return "NO_REPLY", b""
    try:
        return await asyncio.wait_for(done, timeout + 0.5)
    except TimeoutError:
        return "NO_REPLY", b""


class Fuzzer:
    """Sends `per_key` payloads to every target: puts to topics, queries to queryables, half of
    them malformed and half valid but hostile (all malformed on targets whose registry key is not
    in `hostile_keys`; None means every key), in `rounds` bursts spread evenly over sim time.

    Each kind's corpus holds at most `corpus` distinct draws per message type, cycled when a
    target gets more (drawing 10,000 examples of each type would take longer than the mission).
    Up to `concurrency` queries are in flight at once on each queryable, so a slow one (the
    simulator answering item log histories between steps) does not hold up the others."""

    def __init__(
        self, robots: int, per_key: int = 12, seed: int = 0, rounds: int = 6, *, hostile_keys: Collection[str] | None = None,
        corpus: int = 1000, concurrency: int = 16,
    ) -> None:  # fmt: skip
        self.targets = targets(robots)
        self.per_key = per_key
        self.rounds = rounds
        self.hostile_keys = None if hostile_keys is None else frozenset(hostile_keys)
        self.stats = FuzzStats()
        self._concurrency = concurrency
        self._in_flight: dict[str, asyncio.Semaphore] = {}
        self._queries: set[asyncio.Task[None]] = set()
        n = min(per_key, corpus)
        types_ = sorted({t.message_type for t in self.targets}, key=lambda m: m.__name__)
        self.corpora = {m: draw(malformed(m), n, seed * 1000 + i) for i, m in enumerate(types_)}
        self.hostile_corpora = {m: draw(hostile(m), n, seed * 1000 + 500 + i) for i, m in enumerate(types_)}
        self._plan = {t.rel: self._payloads(t) for t in self.targets}

    def hostile_for(self, target: Target) -> bool:
        return self.hostile_keys is None or target.entry in self.hostile_keys

    def _payloads(self, target: Target) -> list[tuple[bool, bytes]]:
        """(hostile?, payload) for every send to `target`, alternating kinds, corpora cycled."""
        bad = self.corpora[target.message_type]
        good = self.hostile_corpora[target.message_type] if self.hostile_for(target) else []
        out: list[tuple[bool, bytes]] = []
        for i in range(self.per_key):
            if good and i % 2 == 1:
                out.append((True, good[(i // 2) % len(good)]))
            else:
                out.append((False, bad[(i // 2 if good else i) % len(bad)]))
        return out

    async def run(self, bus: Bus, now: Callable[[], float], start: float, end: float) -> FuzzStats:
        """Fuzz while sim time (`now()`) goes from `start` to `end` [s]."""
        rounds = max(1, self.rounds)
        for r in range(rounds):
            due = start + (end - start) * r / rounds
            while now() < due:  # noqa: ASYNC110  (sim time is polled: it has no wall schedule)
                await asyncio.sleep(0.02)
            await self._round(bus, r, rounds)
        if self._queries:
            await asyncio.gather(*self._queries)
        return self.stats

    async def _query(self, bus: Bus, target: Target, hostile_: bool, payload: bytes) -> None:
        in_flight = self._in_flight.setdefault(target.rel, asyncio.Semaphore(self._concurrency))
        async with in_flight:
            code, body = await query_reply(bus, target.rel, payload)
        st_ = self.stats
        if not hostile_:
            st_.queries[target.rel] += 1
            st_.replies[f"{target.rel}: {code}"] += 1
            if code == "OK":
                st_.bad_replies.append(f"{target.rel} accepted {payload[:80]!r}")
            return
        st_.queries[target.rel] += 1
        st_.hostile_queries[target.rel] += 1
        st_.hostile_replies[f"{target.rel}: {code}"] += 1
        if target.message_type is NavGoal and code == "OK":
            with contextlib.suppress(DecodeError):
                reply = decode(NavGoalResponse, body)
                if reply.accepted or not reply.reason:
                    st_.accepted_goals.append(f"{target.rel}: {payload[:120]!r} -> {reply}")

    async def _round(self, bus: Bus, r: int, rounds: int) -> None:
        for target in self.targets:
            for hostile_, payload in self._plan[target.rel][r::rounds]:
                if target.query:
                    task = asyncio.create_task(self._query(bus, target, hostile_, payload))
                    self._queries.add(task)
                    task.add_done_callback(self._queries.discard)
                else:
                    bus.put_raw(target.rel, payload)
                    self.stats.puts[target.rel] += 1
                    if hostile_:
                        self.stats.hostile_puts[target.rel] += 1
            await asyncio.sleep(0)
        puts = [t for t in self.targets if not t.query]
        big = puts[r * 7 % len(puts)]
        bus.put_raw(big.rel, oversize_payload())  # over the 4 MiB limit: refused before parsing
        self.stats.puts[big.rel] += 1


def oversize_payload() -> bytes:
    """A JSON array just over the codec's 4 MiB limit."""
    n = MAX_PAYLOAD // 2 + 8
    return b"[" + b"0," * n + b"0]"


def _codes(replies: Counter[str]) -> str:
    codes: Counter[str] = Counter()
    for key, n in replies.items():
        codes[key.rsplit(": ", 1)[1]] += n
    return ", ".join(f"{c} {n}" for c, n in sorted(codes.items())) or "none"


def summarise(stats: FuzzStats) -> str:
    hostile_puts = sum(stats.hostile_puts.values())
    hostile_queries = sum(stats.hostile_queries.values())
    return (
        f"{sum(stats.puts.values())} puts on {len(stats.puts)} keys ({hostile_puts} valid but hostile), "
        f"{sum(stats.queries.values())} queries on {len(stats.queries)} queryables ({hostile_queries} hostile); "
        f"malformed answered {_codes(stats.replies)}; hostile answered {_codes(stats.hostile_replies)}; "
        f"unreachable goals accepted {len(stats.accepted_goals)}"
    )


# --- `auro fuzz` ------------------------------------------------------------------------------------

LOGGED_REFUSALS = ("dropped message on", "refused query on")  # the bus's rate-limited refusal lines


@dataclass
class FuzzRun:
    """A fuzzed mission's outcome: what was sent, what the processes logged and how they ended."""

    stats: FuzzStats | None  # None when the mission ended before the fuzzer did
    report: Any  # deploy.chaos.ChaosReport
    refusal_lines: dict[str, int]  # per process log: rate-limited refusal lines
    tracebacks: dict[str, int]  # per process log: Python tracebacks (crashes caught or not)

    @property
    def restarted(self) -> dict[str, int]:
        return {k: v for k, v in self.report.restarts.items() if v}

    @property
    def ok(self) -> bool:
        s = self.stats
        return (
            s is not None and self.report.result.exit_code == 0 and not self.restarted and not any(self.tracebacks.values())
            and not s.bad_replies and not s.accepted_goals
        )  # fmt: skip


async def fuzz_mission(options: Any, fuzzer: Fuzzer, start: float = 3.0, end_margin: float = 5.0) -> FuzzRun:
    """Run the mission of `options` (a `deploy.chaos.ChaosOptions`) with `fuzzer` sending from sim
    time `start` until `end_margin` before its end, then read the processes' logs."""
    from deploy.chaos import Chaos, run_chaos  # noqa: PLC0415  (the runner is needed only for a mission)

    done: list[FuzzStats] = []

    async def fuzz(bus: Bus, chaos: Chaos) -> None:
        # Its own guarded clock, not the monitor's newest sample: the fuzzer forges clock samples
        # too, and one stamped far ahead would set off every remaining round at once.
        clock = SimClock(bus)
        try:
            done.append(await fuzzer.run(bus, lambda: clock.now, start=start, end=options.duration - end_margin))
        except zenoh.ZError as exc:  # the mission ended and closed the session under a put
            log.warning("fuzzer stopped after %d payloads: %s", fuzzer.stats.total, exc)

    report = await run_chaos(options, extra=fuzz)
    refusals: dict[str, int] = {}
    tracebacks: dict[str, int] = {}
    for path in sorted((options.out / "logs").glob("*.log")):
        text = path.read_text(encoding="utf-8", errors="replace")
        refusals[path.stem] = sum(1 for line in text.splitlines() if any(s in line for s in LOGGED_REFUSALS))
        tracebacks[path.stem] = text.count("Traceback (most recent call last)")
    return FuzzRun(done[0] if done else None, report, refusals, tracebacks)


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "fuzz",
        help="run a mission while every key and queryable of the bus registry gets malformed and hostile payloads",
        description="Run a mission (as `auro chaos` does, without kills) while every topic and queryable of "
        "bus_schema.registry gets PER_KEY payloads, half malformed, half valid but hostile. Exits 1 on any "
        "crash, restart, malformed query answered OK, or unreachable goal accepted.",
    )
    p.add_argument("--per-key", type=count(1, 10**7), default=10_000, help="payloads per target (default %(default)s)")
    p.add_argument("--robots", type=count(1, MAX_ROBOTS), default=1, help="fleet size (default %(default)s)")
    p.add_argument("--duration", type=positive_seconds, default=120.0, help="mission length [sim s] (default %(default)g)")
    p.add_argument("--seed", type=int, default=0, help="item placement and corpus seed (default %(default)s)")
    p.add_argument("--speed", default="max", help="real-time factor or max, as `auro up` (default %(default)s)")
    p.add_argument("--strategy", default=DEFAULT_STRATEGY, help="controller strategy, as `auro up` (default %(default)s)")
    p.add_argument("--rounds", type=count(1, 10**4), default=20, help="bursts spread over the mission (default %(default)s)")
    p.add_argument(
        "--corpus", type=count(1, 10**6), default=1000, help="distinct draws per message type and kind (default %(default)s)"
    )
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help="router port on 127.0.0.1 (default %(default)s)")
    p.add_argument("--out", type=Path, default=Path("out/fuzz"), help="output folder (default %(default)s)")
    p.set_defaults(func=cmd_fuzz, subparser=p)


def cmd_fuzz(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from deploy.chaos import ChaosOptions, check_strategy  # noqa: PLC0415  (see fuzz_mission)

    try:
        check_strategy(args.strategy)
    except ValueError as exc:
        parser.error(str(exc))
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)-7s %(message)s", datefmt="%H:%M:%S")
    namespace = os.environ.get("AURO_NAMESPACE", DEFAULT_NAMESPACE)
    options = ChaosOptions(
        out=args.out.expanduser().resolve(), duration=args.duration, kills=0, robots=args.robots, seed=args.seed,
        port=args.port, namespace=namespace, strategy=args.strategy, verify_recording=False, speed=args.speed,
    )  # fmt: skip
    started = time.monotonic()
    fuzzer = Fuzzer(args.robots, per_key=args.per_key, seed=args.seed, rounds=args.rounds, corpus=args.corpus)
    drawn = time.monotonic()
    run = asyncio.run(fuzz_mission(options, fuzzer))
    wall = time.monotonic() - drawn
    out = sys.stdout
    out.write(f"corpora drawn in {drawn - started:.1f} s; mission {run.report.sim_seconds:.1f} sim s in {wall:.1f} s wall, "
              f"exit {run.report.result.exit_code} ({run.report.result.reason}), score {run.report.score}\n")  # fmt: skip
    # The line above reads the bus's newest clock and item log, which the fuzzer forges too; the
    # simulator's own log says where the mission ended and what it scored.
    sim_log = options.out / "logs" / "simulator.log"
    said = [ln for ln in sim_log.read_text(errors="replace").splitlines() if "mission over" in ln] if sim_log.exists() else []
    out.write(f"simulator: {said[-1].split('| ', 1)[-1] if said else 'no mission-over line'}\n")
    stats = run.stats
    if stats is None:
        out.write(f"the mission ended before the fuzzer finished ({fuzzer.stats.total} of "
                  f"{len(fuzzer.targets) * args.per_key} sent): raise --duration or lower --speed or --per-key\n")  # fmt: skip
        return 1
    out.write(f"{'target':<34} {'sent':>8} {'hostile':>8}  answers\n")
    for target in fuzzer.targets:
        sent = stats.puts[target.rel] + stats.queries[target.rel]
        hostile_n = stats.hostile_puts[target.rel] + stats.hostile_queries[target.rel]
        replies = stats.replies + stats.hostile_replies
        answers = {k.rsplit(": ", 1)[1]: v for k, v in replies.items() if k.rsplit(": ", 1)[0] == target.rel}
        out.write(f"{target.rel:<34} {sent:>8} {hostile_n:>8}  {', '.join(f'{c} {n}' for c, n in sorted(answers.items()))}\n")
    out.write(f"total {stats.total} in {wall:.1f} s wall ({stats.total / max(wall, 1e-9):.0f} per s)\n")
    out.write("refusal log lines (rate-limited) per process: "
              + ", ".join(f"{k} {v}" for k, v in run.refusal_lines.items()) + "\n")  # fmt: skip
    crashed = {k: v for k, v in run.tracebacks.items() if v}
    out.write(f"crashes (tracebacks in logs): {sum(crashed.values())} {crashed}\n")
    out.write(f"restarts: {sum(run.restarted.values())} {run.restarted}\n")
    out.write(f"malformed queries answered OK: {len(stats.bad_replies)}; "
              f"unreachable goals accepted: {len(stats.accepted_goals)}\n")  # fmt: skip
    for line in (stats.bad_replies + stats.accepted_goals)[:5]:
        out.write(f"  {line}\n")
    low = [t.rel for t in fuzzer.targets if stats.puts[t.rel] + stats.queries[t.rel] < args.per_key]
    if low:
        out.write(f"targets below {args.per_key}: {', '.join(low)}\n")
    out.write(("OK" if run.ok and not low else "FAILED") + "\n")
    return 0 if run.ok and not low else 1
