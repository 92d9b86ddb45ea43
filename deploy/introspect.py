"""`auro topics`, `auro echo`, `auro call` and `auro nodes`: a running bus seen through its
registry, as `ros2 topic list -v` / `hz` / `bw`, `ros2 topic echo`, `ros2 service call` and
`ros2 node list` show a ROS graph.

Every message type comes from `bus_schema.registry`, the bus's one list of keys: samples are
validated with their key's type, so a payload that does not fit shows as an error line, and a
request is validated before it is sent.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import enum
import json
import os
import signal
import sys
import time
import types
import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import annotated_types
import zenoh
from pydantic import BaseModel, ValidationError
from pydantic.fields import FieldInfo

from bus_schema import keys, registry
from bus_schema.bus import Bus, QueryError, QueryTimeout
from bus_schema.codec import DecodeError, decode
from bus_schema.keys import DEFAULT_NAMESPACE
from bus_schema.messages import Clock, PaceAck
from bus_schema.zconfig import DEFAULT_PORT, ConfigError, ZenohSettings, env_namespace, mission_client, port
from deploy.argtypes import count, positive_wall_seconds
from deploy.runner import NODES_FILE, port_listening

EXIT_FAILED = 1  # no router, no reply, an error reply, fewer messages than asked for
EXIT_USAGE = 2  # a bad key, field or request: refused before anything is sent
CONNECT_TIMEOUT = 5.0  # [s] wall to reach the router
TOPICS_DURATION = 3.0  # [s] wall `auro topics` listens by default
CALL_TIMEOUT = 2.0  # [s] wall for a reply


class Refused(Exception):
    """Bad input: the message says what and why; the command exits EXIT_USAGE."""


# --- keys, types and fields -------------------------------------------------------------------


def _settings(port: int) -> ZenohSettings:
    # Fail instead of waiting for the router without end, as `auro estop` does.
    return mission_client(port, connect_timeout=CONNECT_TIMEOUT)


def _is_pattern(rel: str) -> bool:
    return "*" in rel or "$*" in rel


def _check_key(rel: str, namespace: str) -> None:
    """Refuse a key that is not a valid relative key expression."""
    if not rel or rel.startswith("/") or rel.endswith("/"):
        raise Refused(f"KEY {rel!r} is not a key expression such as robot1/pose or */pose")
    try:
        zenoh.KeyExpr(keys.absolute(rel, namespace))
    except (zenoh.ZError, ValueError) as exc:
        # zenoh's message ends with the Rust source location: not for users.
        raise Refused(f"KEY {rel!r} is not a valid key expression: {str(exc).split(' at /')[0]}") from None


def _unknown(rel: str, namespace: str) -> Refused:
    hint = ""
    for prefix in {namespace, DEFAULT_NAMESPACE}:
        if rel.startswith(f"{prefix}/"):
            hint = f" (keys are relative to the namespace: {keys.relative(rel, prefix)}, not {rel})"
    known = ", ".join(e.key for e in registry.ENTRIES if e.kind is not registry.Kind.TOKEN)
    return Refused(f"KEY {rel!r} is not a key of the bus registry{hint}; its keys: {known}")


def topic_entries(rel: str, namespace: str) -> list[registry.Entry]:
    """The registry's topics that `rel` (a key or a pattern) names; refuses anything else."""
    _check_key(rel, namespace)
    if _is_pattern(rel):
        entries = list(registry.matching(rel))
    else:
        found = registry.lookup(rel)
        entries = [found] if found is not None else []
    if not entries:
        raise _unknown(rel, namespace)
    topics = [e for e in entries if e.kind is registry.Kind.TOPIC]
    if not topics:
        entry = entries[0]
        if entry.kind is registry.Kind.QUERYABLE:
            raise Refused(f"KEY {rel!r} is a queryable ({entry.key}), not a topic: use `auro call {rel} '{{json}}'`")
        raise Refused(f"KEY {rel!r} is a liveliness token ({entry.key}): it carries no messages")
    return topics


def _models_in(annotation: Any) -> tuple[list[type[BaseModel]], Any]:
    """The models an annotation can hold (through Optional and unions), and the element
    annotation when it is a list (else None)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation], None
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin is typing.Annotated:
        return _models_in(args[0])
    if origin in (list, tuple, Sequence):
        return [], args[0] if args else Any
    if origin in (typing.Union, types.UnionType):
        models: list[type[BaseModel]] = []
        element = None
        for arg in args:
            sub, elem = _models_in(arg)
            models.extend(sub)
            element = element if elem is None else elem
        return models, element
    return [], None


def field_problem(model: type[BaseModel], path: Sequence[str]) -> str | None:
    """Why the dotted `path` names nothing in `model`'s messages, or None. A number indexes a list."""
    annotation: Any = model
    walked = model.__name__
    for name in path:
        models, element = _models_in(annotation)
        if element is not None and name.isdigit():
            annotation = element
        elif models:
            owners = [m for m in models if name in m.model_fields]
            if not owners:
                fields = sorted({f for m in models for f in m.model_fields})
                return f"{walked} has no field {name!r} (its fields: {', '.join(fields)})"
            annotation = owners[0].model_fields[name].annotation
        elif element is not None:
            return f"{walked} is a list: index it with a number, not {name!r}"
        else:
            return f"{walked} is a plain value: it has no field {name!r}"
        walked = f"{walked}.{name}"
    return None


def pick(data: Any, path: Sequence[str]) -> Any:
    """The value at `path` in a message's JSON data; raises KeyError with the missing part."""
    for i, name in enumerate(path):
        where = ".".join(path[: i + 1])
        if isinstance(data, dict) and name in data:
            data = data[name]
        elif isinstance(data, list) and name.isdigit() and int(name) < len(data):
            data = data[int(name)]
        else:
            raise KeyError(f"no {where} in this message")
    return data


# --- raw samples ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Sample:
    key: str  # relative to the namespace
    payload: bytes
    received: float  # time.monotonic() on arrival [s]
    source: str | None  # the publishing session's zid when the sample carries source info


def _source(sample: zenoh.Sample) -> str | None:
    info = sample.source_info
    return None if info is None else str(info.source_id.zid)


def subscribe(bus: Bus, rel: str, on_sample: Callable[[Sample], None], history: bool = False) -> Any:
    """Every PUT on `rel`, handed to the loop with its arrival time. With `history`, a zenoh-ext
    advanced subscriber that also receives the samples kept by `publish_kept` publishers."""
    loop, namespace = bus.loop, bus.namespace

    def callback(sample: zenoh.Sample) -> None:
        # zenoh thread: copy out and hand over, nothing more.
        if sample.kind != zenoh.SampleKind.PUT:
            return
        item = Sample(keys.relative(str(sample.key_expr), namespace), sample.payload.to_bytes(), time.monotonic(),
                      _source(sample))  # fmt: skip
        with contextlib.suppress(RuntimeError):  # the loop is closing
            loop.call_soon_threadsafe(on_sample, item)

    handler = zenoh.handlers.Callback(callback, indirect=False)
    if history:
        return zenoh.ext.declare_advanced_subscriber(
            bus.session,
            bus.key(rel),
            handler,
            history=zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=1),
        )
    return bus.session.declare_subscriber(bus.key(rel), handler)


def _stop_on_signals(stop: asyncio.Event) -> None:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)


# --- auro topics -------------------------------------------------------------------------------


@dataclass
class KeyStats:
    """What one key carried while `auro topics` listened."""

    count: int = 0
    size: int = 0  # [bytes] in all
    first: float = 0.0  # arrival of the first sample, monotonic [s]
    last: float = 0.0
    invalid: int = 0  # samples that failed the registry type's validation
    error: str = ""  # the last validation error
    sources: set[str] = field(default_factory=set)

    def add(self, sample: Sample) -> None:
        if self.count == 0:
            self.first = sample.received
        self.count += 1
        self.size += len(sample.payload)
        self.last = sample.received
        if sample.source is not None:
            self.sources.add(sample.source)

    @property
    def rate(self) -> float | None:
        """[Hz] from the intervals between samples (None under two samples)."""
        span = self.last - self.first
        return (self.count - 1) / span if self.count >= 2 and span > 0 else None

    @property
    def bandwidth(self) -> float | None:
        """[B/s]: the rate times the mean sample size."""
        rate = self.rate
        return None if rate is None else rate * self.size / self.count


@dataclass
class BusSnapshot:
    duration: float  # [s] wall listened
    stats: dict[str, KeyStats]
    processes: set[str]  # names that held an `alive/{process}` token while it listened


def _process_names(tokens: set[str]) -> set[str]:
    return {t.removeprefix("alive/") for t in tokens if t.startswith("alive/")}


async def snapshot(bus: Bus, duration: float) -> BusSnapshot:
    """Listen to every key of the namespace for `duration` [s] wall and validate what arrives."""
    stats: dict[str, KeyStats] = {}

    def on_sample(sample: Sample) -> None:
        entry = registry.lookup(sample.key)
        stat = stats.setdefault(sample.key, KeyStats())
        stat.add(sample)
        if entry is not None and entry.message is not None:
            try:
                decode(entry.message, sample.payload)
            except DecodeError as exc:
                stat.invalid += 1
                stat.error = str(exc)

    alive = bus.alive(keys.ALL_ALIVE)
    seen_alive: set[str] = set()  # every token alive at some point of the window
    alive.listeners.append(lambda token, up: seen_alive.add(token) if up else None)
    sub = subscribe(bus, keys.ALL, on_sample)
    stop = asyncio.Event()
    _stop_on_signals(stop)
    with contextlib.suppress(TimeoutError):
        await asyncio.wait_for(stop.wait(), duration)
    sub.undeclare()
    return BusSnapshot(duration, stats, _process_names(seen_alive | alive.tokens))


def _robot_of(rel: str, entry: registry.Entry) -> str | None:
    return rel.split("/", maxsplit=1)[0] if entry.per_robot else None


def _live(kinds: Sequence[str], robot: str | None, processes: set[str]) -> list[str]:
    """The live processes of the given kinds (`pose-robot1` for kind pose and robot1)."""
    names = {kind if robot is None else f"{kind}-{robot}" for kind in kinds} | set(kinds)
    return sorted(names & processes)


def _publishers(entry: registry.Entry, rel: str, processes: set[str]) -> str:
    if "{participant}" in entry.key:  # `pace/pose-robot1` is put by the process `pose-robot1`
        name = rel.rsplit("/", 1)[-1]
        live = [name] if name in processes else []
    else:
        live = _live(entry.publishers, _robot_of(rel, entry), processes)
    return f"{','.join(entry.publishers)} (alive: {','.join(live) if live else 'none'})"


def _number(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def format_topics(snap: BusSnapshot, namespace: str) -> str:
    """The table of `auro topics`: live keys, then the registry's queryables, then unknown keys."""
    lines = [
        f"keys live on {namespace}/** over {snap.duration:g} s wall; HZ from the intervals between samples, "
        "B/S = HZ x mean size, BAD = samples failing the registry type; PUBLISHERS: the registry's "
        "declared process kinds, alive: those holding their alive/ token (zenoh source info: "
        + ("see SOURCES)" if any(s.sources for s in snap.stats.values()) else "none carried by these samples)"),
    ]
    rows = [("KEY", "TYPE", "HZ", "B/S", "N", "BAD", "PUBLISHERS")]
    unknown = []
    for rel in sorted(snap.stats):
        stat = snap.stats[rel]
        entry = registry.lookup(rel)
        if entry is None or entry.message is None:
            unknown.append(rel)
            type_name, publishers = "-", "NOT IN THE REGISTRY"
        else:
            type_name, publishers = entry.message.__name__, _publishers(entry, rel, snap.processes)
        if stat.sources:
            publishers += f" sources: {','.join(sorted(stat.sources))}"
        rows.append((rel, type_name, _number(stat.rate, 2), _number(stat.bandwidth, 0), str(stat.count),
                     str(stat.invalid), publishers))  # fmt: skip
    if len(rows) == 1:
        lines.append(f"no samples on {namespace}/** in {snap.duration:g} s (is a mission running on this port and namespace?)")
    else:
        lines.extend(_table(rows))
    for rel in sorted(snap.stats):
        if snap.stats[rel].invalid:
            lines.append(f"BAD {rel}: {snap.stats[rel].error}")

    robots = sorted(
        {r for rel in snap.stats if (e := registry.lookup(rel)) is not None and (r := _robot_of(rel, e))}
        | {p.rsplit("-", 1)[1] for p in snap.processes if "-" in p and registry.lookup(f"{p.rsplit('-', 1)[1]}/pose")}
    )
    lines.append("")
    lines.append("queryables of the registry; SERVED: a process of the serving kind holds its alive/ token")
    qrows = [("KEY", "REQUEST -> REPLY", "SERVED BY")]
    for entry in registry.queryables():
        assert entry.message is not None and entry.reply is not None
        for rel in registry.instances(entry, robots) if entry.per_robot else [entry.key]:
            live = _live(entry.publishers, _robot_of(rel, entry), snap.processes)
            qrows.append((rel, f"{entry.message.__name__} -> {entry.reply.__name__}",
                          ",".join(live) if live else f"none alive ({','.join(entry.publishers)})"))  # fmt: skip
    lines.extend(_table(qrows))
    lines.append("")
    if unknown:
        lines.append(f"{len(unknown)} key(s) seen on the bus that the registry does not know: {', '.join(unknown)}")
    else:
        lines.append("every key seen is in the registry")
    lines.append(f"processes alive: {', '.join(sorted(snap.processes)) or 'none'}")
    return "\n".join(lines)


def _table(rows: Sequence[Sequence[str]]) -> list[str]:
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]) - 1)]
    return ["  ".join([*(cell.ljust(w) for cell, w in zip(row, widths, strict=False)), row[-1]]) for row in rows]


async def _topics(port: int, duration: float) -> str:
    settings = _settings(port)
    async with Bus.open(settings) as bus:
        snap = await snapshot(bus, duration)
    return format_topics(snap, settings.namespace)


def cmd_topics(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    if not port_listening(args.port):
        return _fail("topics", f"no router listens on 127.0.0.1:{args.port}; is `auro up` running?")
    try:
        text = asyncio.run(_topics(args.port, args.duration))
    except (zenoh.ZError, ConfigError) as exc:
        return _fail("topics", str(exc))
    _write(text + "\n")
    return 0


# --- auro echo ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class EchoRequest:
    key: str  # relative key or pattern
    field: tuple[str, ...]  # () for the whole message
    count: int | None  # stop after this many messages; None: until interrupted
    timeout: float | None  # [s] wall; None: no limit


def check_echo(key: str, field_path: str | None, namespace: str) -> tuple[list[registry.Entry], tuple[str, ...]]:
    """The topics `key` names and the parsed `--field`; raises Refused."""
    entries = topic_entries(key, namespace)
    path: tuple[str, ...] = ()
    if field_path is not None:
        path = tuple(field_path.split("."))
        if not all(path):
            raise Refused(f"--field {field_path!r} must be dotted names such as pose.x or ranges.0")
        problems = [field_problem(e.message, path) for e in entries if e.message is not None]
        if all(problems):
            raise Refused(f"--field {field_path!r}: {problems[0]}")
    return entries, path


def render(message: BaseModel, path: Sequence[str]) -> str:
    data = message.model_dump(mode="json")
    value = pick(data, path) if path else data
    return value if isinstance(value, str) else json.dumps(value)


async def echo(bus: Bus, request: EchoRequest, entries: Sequence[registry.Entry], out: TextIO, err: TextIO) -> int:
    """Print typed messages on `request.key` until enough arrived, the timeout or a signal."""
    stop = asyncio.Event()
    printed = 0
    prefix = _is_pattern(request.key)

    def on_sample(sample: Sample) -> None:
        nonlocal printed
        if stop.is_set():
            return
        entry = registry.lookup(sample.key)
        if entry is None or entry.message is None:
            err.write(f"auro echo: {sample.key}: not a topic of the registry, no type to validate it with\n")
            return
        try:
            text = render(decode(entry.message, sample.payload), request.field)
        except (DecodeError, KeyError) as exc:
            err.write(f"auro echo: {sample.key}: {exc.args[0] if isinstance(exc, KeyError) else exc}\n")
            return
        try:
            out.write(f"{sample.key}: {text}\n" if prefix else f"{text}\n")
            out.flush()
        except BrokenPipeError:  # the reader went away (`| head`): done, not a failure
            _quiet_stdout()
            stop.set()
            return
        printed += 1
        if request.count is not None and printed >= request.count:
            stop.set()

    history = any(e.delivery is registry.Delivery.KEPT for e in entries)
    sub = subscribe(bus, request.key, on_sample, history=history)
    _stop_on_signals(stop)
    try:
        await asyncio.wait_for(stop.wait(), request.timeout)
    except TimeoutError:
        if request.count is not None:
            err.write(f"auro echo: {printed} of {request.count} message(s) on {request.key} within {request.timeout:g} s\n")
            return EXIT_FAILED
    finally:
        sub.undeclare()
    return 0


def cmd_echo(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    namespace = env_namespace()
    try:
        entries, path = check_echo(args.key, args.field, namespace)
    except Refused as exc:
        return _refuse("echo", str(exc))
    if not port_listening(args.port):
        return _fail("echo", f"no router listens on 127.0.0.1:{args.port}; is `auro up` running?")
    count = 1 if args.once else args.count
    request = EchoRequest(args.key, path, count, args.timeout)

    async def run() -> int:
        async with Bus.open(_settings(args.port)) as bus:
            return await echo(bus, request, entries, sys.stdout, sys.stderr)

    try:
        return asyncio.run(run())
    except (zenoh.ZError, ConfigError) as exc:
        return _fail("echo", str(exc))


# --- auro call ---------------------------------------------------------------------------------


def _fields(model: type[BaseModel]) -> str:
    return ", ".join(f"{name}{'' if info.is_required() else ' (optional)'}" for name, info in model.model_fields.items())


def check_call(key: str, text: str, namespace: str) -> tuple[registry.Entry, BaseModel]:
    """The queryable `key` names and the request `text` validated as its type; raises Refused."""
    _check_key(key, namespace)
    if _is_pattern(key):
        raise Refused(f"KEY {key!r} has a wildcard: a call goes to one queryable, e.g. robot1/nav/cancel")
    entry = registry.lookup(key)
    served = ", ".join(e.key for e in registry.queryables())
    if entry is None:
        raise _unknown(key, namespace)
    if entry.kind is not registry.Kind.QUERYABLE:
        raise Refused(f"KEY {key!r} is a {entry.kind.value}, not a queryable; the queryables: {served}")
    assert entry.message is not None and entry.reply is not None
    name = entry.message.__name__
    try:
        json.loads(text)
    except json.JSONDecodeError as exc:
        raise Refused(f"the request is not valid JSON: {exc}; {name} has fields {_fields(entry.message)}") from None
    try:
        request = entry.message.model_validate_json(text)
    except ValidationError as exc:
        problems = "; ".join(
            f"field {'.'.join(str(p) for p in e['loc']) or '<root>'}: {e['msg']}"
            for e in exc.errors(include_url=False, include_input=False)
        )
        raise Refused(f"not a valid {name}: {problems}; {name} has fields {_fields(entry.message)}") from None
    return entry, request


# Values a reader recognises, where a field's name says what it holds (else the type's plainest value).
EXAMPLE_HINTS: dict[str, Any] = {"robot_id": "robot1", "goal_id": "example-1", "colour": "BLUE", "value": 15, "diameter": 40}


def _bounded(kind: type[int] | type[float], info: FieldInfo | None) -> int | float:
    """0 of `kind`, moved inside the field's ge/gt/le/lt bounds."""
    value: float = 0
    for bound in info.metadata if info is not None else ():
        if isinstance(bound, annotated_types.Ge):
            value = max(value, float(bound.ge))  # type: ignore[arg-type]
        elif isinstance(bound, annotated_types.Gt):
            value = max(value, float(bound.gt) + (1 if kind is int else 0.5))  # type: ignore[arg-type]
        elif isinstance(bound, annotated_types.Le):
            value = min(value, float(bound.le))  # type: ignore[arg-type]
        elif isinstance(bound, annotated_types.Lt):
            value = min(value, float(bound.lt) - (1 if kind is int else 0.5))  # type: ignore[arg-type]
    return int(value) if kind is int else float(value)


def _example_of(annotation: Any, name: str, info: FieldInfo | None) -> Any:
    """A JSON value for one field: a hint by name when it fits the type, else built from the type."""
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is typing.Annotated:
        inner = FieldInfo.merge_field_infos(*(a for a in args[1:] if isinstance(a, FieldInfo)), info or FieldInfo())
        return _example_of(args[0], name, inner)
    if origin in (typing.Union, types.UnionType):
        return _example_of(next(a for a in args if a is not type(None)), name, info)
    if origin is list:
        return [_example_of(args[0], name, None)]
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return example_data(annotation)
    if isinstance(annotation, type) and issubclass(annotation, enum.Enum):
        hint = EXAMPLE_HINTS.get(name)
        return hint if hint in {m.value for m in annotation} else next(iter(annotation)).value
    hint = EXAMPLE_HINTS.get(name)
    if annotation is bool:
        return False
    if annotation in (int, float):
        return hint if isinstance(hint, int) else _bounded(annotation, info)
    if annotation is str:
        if isinstance(hint, str):
            return hint
        least = max([getattr(m, "min_length", 0) or 0 for m in (info.metadata if info else [])] + [0])
        return "x" * least
    return None


def example_data(model: type[BaseModel]) -> dict[str, Any]:
    """The required fields of `model` with example values (a list holds one example element)."""
    return {name: _example_of(f.annotation, name, f) for name, f in model.model_fields.items() if f.is_required()}


def example_request(key: str, namespace: str) -> str:
    """A valid request for the queryable `key`, as JSON, built from the registry's request type
    (only its required fields; `auro call` validates it as it would any request). Raises Refused."""
    _check_key(key, namespace)
    entry = registry.lookup(key)
    if entry is None:
        raise _unknown(key, namespace)
    if entry.kind is not registry.Kind.QUERYABLE or entry.message is None:
        served = ", ".join(e.key for e in registry.queryables())
        raise Refused(f"KEY {key!r} is a {entry.kind.value}, not a queryable; the queryables: {served}")
    text = json.dumps(example_data(entry.message))
    try:
        check_call(key, text, namespace)  # only an example that validates is printed
    except Refused as exc:
        raise Refused(f"no example can be built for {key} (a field's pattern or rule the builder cannot meet): "
                      f"{exc}") from None  # fmt: skip
    return text


async def call(bus: Bus, key: str, entry: registry.Entry, request: BaseModel, timeout: float) -> BaseModel:
    assert entry.reply is not None
    return await bus.query(key, request, entry.reply, timeout)


def cmd_call(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    if args.example:
        try:
            text = example_request(args.key, env_namespace())
        except Refused as exc:
            return _refuse("call", str(exc))
        entry = registry.lookup(args.key)
        assert entry is not None and entry.message is not None and entry.reply is not None
        _write(f"{text}\n")
        sys.stderr.write(
            f"# {entry.message.__name__} -> {entry.reply.__name__}; its fields: {_fields(entry.message)}\n"
            f"# send it: auro call {args.key} '{text}'\n"
        )
        return 0
    try:
        entry, request = check_call(args.key, args.request, env_namespace())
    except Refused as exc:
        return _refuse("call", str(exc))
    if not port_listening(args.port):
        return _fail("call", f"no router listens on 127.0.0.1:{args.port}; is `auro up` running?")

    async def run() -> BaseModel:
        async with Bus.open(_settings(args.port)) as bus:
            return await call(bus, args.key, entry, request, args.timeout)

    try:
        reply = asyncio.run(run())
    except QueryTimeout:
        return _fail("call", f"{args.key}: no reply within {args.timeout:g} s (is its server alive? see `auro topics`)")
    except QueryError as exc:
        return _fail("call", f"{args.key}: error reply {exc.code}: {exc.detail}")
    except (zenoh.ZError, ConfigError) as exc:
        return _fail("call", str(exc))
    _write(reply.model_dump_json() + "\n")
    return 0


# --- auro nodes --------------------------------------------------------------------------------

NODES_DURATION = 1.0  # [s] wall `auro nodes` listens for pace acks and the clock by default


@dataclass
class PaceState:
    """A paced participant as `auro nodes` saw it: its token and its newest ack."""

    input_driven: bool  # holds alive/pace_input/{name} (acks each input) rather than alive/pace/{name}
    awaiting: float | None = None  # the newest ack's sim time [s]; None: no ack in the window
    acks: int = 0  # acks in the window


@dataclass
class NodesSnapshot:
    duration: float  # [s] wall listened
    processes: set[str]  # names holding alive/{process}
    pace: dict[str, PaceState]  # by participant name
    clock: float | None  # the newest sim time seen [s]


async def nodes_snapshot(bus: Bus, duration: float) -> NodesSnapshot:
    """The live processes (alive/ tokens), the paced participants (alive/pace/ and alive/pace_input/
    tokens) with their newest `pace/{name}` ack, and the sim clock, over `duration` [s] wall."""
    processes, paced, inputs = bus.alive(keys.ALL_ALIVE), bus.alive(keys.ALL_PACE_ALIVE), bus.alive(keys.ALL_PACE_INPUT_ALIVE)
    clock = bus.latest(keys.CLOCK, Clock)
    acks: dict[str, PaceState] = {}

    def on_ack(env: Any) -> None:
        state = acks.setdefault(env.msg.participant, PaceState(False))
        state.awaiting, state.acks = env.msg.awaiting, state.acks + 1

    pace = bus.latest(keys.ALL_PACE, PaceAck)
    pace.on_update.append(on_ack)
    stop = asyncio.Event()
    _stop_on_signals(stop)
    with contextlib.suppress(TimeoutError):
        await asyncio.wait_for(stop.wait(), duration)
    states: dict[str, PaceState] = {}
    for tokens, driven in ((paced.tokens, False), (inputs.tokens, True)):
        for token in tokens:
            name = token.rsplit("/", 1)[-1]
            seen = acks.get(name)
            states[name] = PaceState(driven, seen.awaiting, seen.acks) if seen is not None else PaceState(driven)
    for name, state in acks.items():  # acks of a participant whose token is gone (it is stopping)
        states.setdefault(name, state)
    stamp = clock.value.stamp if clock.value is not None else None
    return NodesSnapshot(duration, _process_names(processes.tokens), states, stamp)


def load_nodes(path: Path) -> dict[str, Any] | None:
    """The runner's OUT/nodes.json (None when missing or unreadable: restarts are then unknown)."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and isinstance(data.get("processes"), list) else None


def pace_text(state: PaceState | None, clock: float | None) -> str:
    """A participant's pace state: what it waits for and whether the simulator waits for it."""
    if state is None:
        return "-"
    kind = "input-driven" if state.input_driven else "paced loop"
    if state.awaiting is None:
        # Input-driven participants ack only while the clock waits for them (the lock step).
        return f"{kind}: no ack in the window" + (" (it acks only in the lock step)" if state.input_driven else "")
    if clock is None:
        return f"{kind}: awaits sim {state.awaiting:.3f} s, no clock seen"
    if state.awaiting > clock:
        return f"{kind}: awaits sim {state.awaiting:.3f} s (clock {clock:.3f}): waits for the clock"
    return f"{kind}: awaits sim {state.awaiting:.3f} s (clock {clock:.3f}): working, the clock waits for it"


def format_nodes(snap: NodesSnapshot, runner: dict[str, Any] | None, where: str) -> str:
    """The table of `auro nodes`: one row per process the runner started or that holds a token."""
    started = {p["name"]: p for p in runner["processes"]} if runner is not None else {}
    names = sorted(set(started) | snap.processes | set(snap.pace), key=lambda n: (n not in started, n))
    rows = [("PROCESS", "ALIVE", "PID", "RESTARTS", "PACE")]
    for name in names:
        proc = started.get(name)
        if name in snap.processes:
            alive = "yes"
        elif proc is not None and proc.get("role") == "router":
            alive = "running" if proc.get("running") else "DOWN"  # the router holds no token: it is the bus
        elif proc is not None:
            alive = "NO" + ("" if proc.get("running") else " (exited)")
        else:
            alive = "no token"
        restarts = "-" if proc is None else str(proc.get("restarts", "?"))
        if proc is not None and proc.get("exit_codes"):
            restarts += f" (exit codes {','.join(str(c) for c in proc['exit_codes'])})"
        pid = "-" if proc is None or proc.get("pid") is None else str(proc["pid"])
        rows.append((name, alive, pid, restarts, pace_text(snap.pace.get(name), snap.clock)))
    clock = "no clock" if snap.clock is None else f"sim {snap.clock:.3f} s"
    lines = [f"processes of the mission on {where} over {snap.duration:g} s wall ({clock}); "
             "ALIVE: holds its alive/ token; PACE: its newest pace/ ack against the clock"]  # fmt: skip
    lines.extend(_table(rows))
    if runner is None:
        lines.append("restarts unknown: no readable nodes.json (pass --out, the mission's output folder)")
    else:
        state, updated = runner.get("state", "?"), runner.get("updated", "?")
        lines.append(f"restarts and pids from the runner's nodes.json (run {state}, updated {updated}); "
                     "RESTARTS -: not a process the runner started (a composed service: see its process); "
                     "PACE -: not paced")  # fmt: skip
    return "\n".join(lines)


def cmd_nodes(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    nodes_file = args.out / NODES_FILE
    runner = load_nodes(nodes_file)
    if args.port is not None:
        mission_port = args.port
    elif runner is not None and isinstance(runner.get("port"), int):
        mission_port = runner["port"]
    else:
        mission_port = DEFAULT_PORT
    if not port_listening(mission_port):
        hint = f" ({nodes_file} names it)" if args.port is None and runner is not None else ""
        return _fail("nodes", f"no router listens on 127.0.0.1:{mission_port}{hint}; is `auro up` running?")
    if runner is not None and runner.get("port") != mission_port:
        sys.stderr.write(f"auro nodes: {nodes_file} is of a mission on port {runner.get('port')}, not {mission_port}: "
                         "restarts not shown\n")  # fmt: skip
        runner = None

    async def run() -> NodesSnapshot:
        async with Bus.open(_settings(mission_port)) as bus:
            return await nodes_snapshot(bus, args.duration)

    try:
        snap = asyncio.run(run())
    except (zenoh.ZError, ConfigError) as exc:
        return _fail("nodes", str(exc))
    _write(format_nodes(snap, runner, f"127.0.0.1:{mission_port}") + "\n")
    return 0


# --- registration ------------------------------------------------------------------------------


def _quiet_stdout() -> None:
    """Point stdout at /dev/null once its reader is gone, so the interpreter's final flush does
    not raise BrokenPipeError again."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    os.close(devnull)


def _write(text: str) -> None:
    try:
        sys.stdout.write(text)
        sys.stdout.flush()
    except BrokenPipeError:
        _quiet_stdout()


def _refuse(command: str, why: str) -> int:
    sys.stderr.write(f"auro {command}: {why}\n")
    return EXIT_USAGE


def _fail(command: str, why: str) -> int:
    sys.stderr.write(f"auro {command}: {why}\n")
    return EXIT_FAILED


def _add_port(p: argparse.ArgumentParser) -> None:
    where = "port of the mission's router on 127.0.0.1 (default %(default)s); namespace from AURO_NAMESPACE"
    p.add_argument("--port", type=port, default=DEFAULT_PORT, help=where)


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("topics", help="list the live keys with their types, rates, bandwidths and publishers")
    p.add_argument("--duration", type=positive_wall_seconds, default=TOPICS_DURATION,
                   help="wall seconds to listen (default %(default)s)")  # fmt: skip
    _add_port(p)
    p.set_defaults(func=cmd_topics, subparser=p)

    p = sub.add_parser("nodes", help="list the live processes, their pace state and their restarts")
    p.add_argument("--out", type=Path, default=Path("out"),
                   help=f"the mission's output folder; its {NODES_FILE} gives restarts, pids, port (default %(default)s)")
    p.add_argument("--port", type=port, default=None,
                   help=f"router port on 127.0.0.1 (default: the one in OUT/{NODES_FILE}, else {DEFAULT_PORT}); "
                   "namespace from AURO_NAMESPACE")  # fmt: skip
    p.add_argument("--duration", type=positive_wall_seconds, default=NODES_DURATION,
                   help="wall seconds to listen for pace acks (default %(default)s)")  # fmt: skip
    p.set_defaults(func=cmd_nodes, subparser=p)

    p = sub.add_parser("echo", help="print the typed messages of a key (relative, e.g. robot1/pose; patterns allowed)")
    p.add_argument("key", metavar="KEY", help="relative key or pattern, e.g. robot1/pose or */nav/status")
    how_many = p.add_mutually_exclusive_group()
    how_many.add_argument("--once", action="store_true", help="print one message and exit")
    how_many.add_argument("--count", type=count(1, 10**9), help="exit after N messages")
    p.add_argument("--field", help="print only this dotted field, e.g. x or items.0.colour")
    p.add_argument("--timeout", type=positive_wall_seconds,
                   help="wall seconds to wait at most; exit 1 if fewer messages than asked arrived")  # fmt: skip
    _add_port(p)
    p.set_defaults(func=cmd_echo, subparser=p)

    p = sub.add_parser("call", help="send a typed request to a queryable and print the reply")
    p.add_argument("key", metavar="KEY", help="a queryable's relative key, e.g. svc/random_goal or robot1/nav/cancel")
    p.add_argument("request", metavar="JSON", nargs="?", default="{}", help="the request as JSON (default {})")
    p.add_argument("--timeout", type=positive_wall_seconds, default=CALL_TIMEOUT,
                   help="wall seconds to wait for the reply (default %(default)s)")  # fmt: skip
    p.add_argument("--example", action="store_true",
                   help="print a valid request for KEY (built from its registry type) and exit; sends nothing")  # fmt: skip
    _add_port(p)
    p.set_defaults(func=cmd_call, subparser=p)
