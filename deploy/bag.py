"""MCAP bus bags: every sample on `{namespace}/**` with its key, sim stamp and raw payload.

One channel per key (the topic is the absolute zenoh key, `auro/robot1/odom`), message encoding
`json`; a key the registry knows carries its pydantic model's JSON schema (`jsonschema`), so
Foxglove and the `mcap` CLI can open the file. Each message's log time is its sim stamp [ns]
(the payload's `stamp` field, else the newest clock), its publish time the wall time it was
received [ns] and its sequence the receive order. The writer finishes a chunk and flushes the
file at least every FLUSH_PERIOD wall seconds, so a crash loses at most that much; `read` reads
a file cut short by a crash up to its last whole record. `auro bag info FILE` summarises one.
"""

from __future__ import annotations

import argparse
import json
import math
import struct
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import zenoh
from mcap.exceptions import McapError
from mcap.records import Channel, Metadata
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from bus_schema import keys, registry
from bus_schema.keys import DEFAULT_NAMESPACE

PROFILE = "auro"
SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"
FLUSH_PERIOD = 0.5  # [s] wall: the most a crash of the writer can lose
CHUNK_SIZE = 256 * 1024  # [bytes] a chunk is also finished once it holds this much
EXIT_USAGE = 2


def sim_stamp(payload: bytes, clock: float) -> float:
    """The sim time [s] of a payload: its top-level `stamp` field where it has a finite one, else
    `clock` (the newest clock stamp: pace acks, e-stop requests, anything undecodable)."""
    try:
        doc = json.loads(payload)
    except (ValueError, RecursionError):
        return clock
    stamp = doc.get("stamp") if isinstance(doc, dict) else None
    if isinstance(stamp, int | float) and not isinstance(stamp, bool) and math.isfinite(stamp) and stamp >= 0:
        return float(stamp)
    return clock


def to_ns(stamp: float) -> int:
    return max(0, round(stamp * 1e9))


@dataclass(frozen=True)
class Sample:
    """One recorded sample."""

    seq: int  # receive order
    key: str  # relative to the bag's namespace
    stamp: float  # sim time [s]
    payload: bytes
    wall_ns: int  # wall clock at receipt (time.time_ns)


class BagWriter:
    """Writes samples to an MCAP file as they come; `flush()` finishes the chunk in progress."""

    def __init__(self, path: Path, namespace: str = DEFAULT_NAMESPACE) -> None:
        self.path = path
        self.namespace = namespace
        self._file: IO[bytes] = path.open("wb")
        self._writer = Writer(self._file, chunk_size=CHUNK_SIZE, compression=CompressionType.NONE)
        self._writer.start(profile=PROFILE, library="auro deploy.bag")
        self._writer.add_metadata("auro", {"namespace": namespace})
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self.clock = 0.0  # the newest clock stamp seen [s]
        self.count = 0
        self._flushed_at = time.monotonic()
        self._closed = False

    def _channel(self, rel: str) -> int:
        channel = self._channels.get(rel)
        if channel is not None:
            return channel
        entry = registry.lookup(rel)
        schema_id = 0
        if entry is not None and entry.message is not None and entry.kind is registry.Kind.TOPIC:
            name = entry.message.__name__
            if name not in self._schemas:
                data = json.dumps(entry.message.model_json_schema()).encode()
                self._schemas[name] = self._writer.register_schema(name, SCHEMA_ENCODING, data)
            schema_id = self._schemas[name]
        channel = self._writer.register_channel(keys.absolute(rel, self.namespace), MESSAGE_ENCODING, schema_id)
        self._channels[rel] = channel
        return channel

    def add(self, rel: str, payload: bytes, wall_ns: int | None = None) -> Sample:
        """Record one sample received on `rel` (relative key); returns what was written."""
        stamp = sim_stamp(payload, self.clock)
        if rel == keys.CLOCK:
            self.clock = max(self.clock, stamp)
        wall = time.time_ns() if wall_ns is None else wall_ns
        sample = Sample(self.count, rel, stamp, payload, wall)
        self._writer.add_message(self._channel(rel), to_ns(stamp), payload, wall, sequence=self.count % 2**32)
        self.count += 1
        return sample

    def maybe_flush(self) -> None:
        if time.monotonic() - self._flushed_at >= FLUSH_PERIOD:
            self.flush()

    def flush(self) -> None:
        if not self._closed:
            self._writer.flush()  # type: ignore[no-untyped-call]
            self._flushed_at = time.monotonic()

    def close(self) -> None:
        """Write the summary (statistics, indexes) and close the file."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()  # type: ignore[no-untyped-call]
        finally:
            self._file.close()


@dataclass
class Bag:
    """What `read` found in a file."""

    namespace: str = DEFAULT_NAMESPACE
    samples: list[Sample] = field(default_factory=list)
    complete: bool = True  # False: the file ends mid-record (a crashed writer); `samples` is what precedes
    problem: str = ""


def read(path: Path) -> Bag:
    """Every sample of the bag at `path` in receive order; a file cut short by a crash is read up to
    its last whole record (`complete` False). Raises OSError, or McapError when it is no MCAP."""
    bag = Bag()
    channels: dict[int, str] = {}
    topics: list[tuple[int, str, McapMessage]] = []
    with path.open("rb") as stream:
        # Record by record, CRCs checked: a chunk cut short by a crash fails its CRC instead of
        # yielding garbage, and everything before it stays.
        records = StreamReader(stream, validate_crcs=True).records
        first = True
        while True:
            try:
                record = next(records)
            except StopIteration:
                break
            except (McapError, EOFError, ValueError, IndexError, struct.error) as exc:
                if first:
                    raise McapError(f"{path} is not an MCAP file: {exc}") from None
                bag.complete, bag.problem = False, f"{type(exc).__name__}: {exc}"
                break
            first = False
            if isinstance(record, Metadata) and record.name == "auro":
                bag.namespace = record.metadata.get("namespace", DEFAULT_NAMESPACE)
            elif isinstance(record, Channel):
                channels[record.id] = record.topic
            elif isinstance(record, McapMessage):
                topics.append((len(topics), channels.get(record.channel_id, ""), record))
    for _, topic, msg in topics:
        rel = keys.relative(topic, bag.namespace)
        bag.samples.append(Sample(len(bag.samples), rel, msg.log_time / 1e9, bytes(msg.data), msg.publish_time))
    return bag


# --- auro bag info ---------------------------------------------------------------------------


@dataclass(frozen=True)
class KeyStats:
    key: str
    type: str
    count: int
    first: float  # [sim s]
    last: float  # [sim s]
    bytes: int

    @property
    def rate(self) -> float:
        """Samples per sim second over the key's own span (0 for a single sample)."""
        span = self.last - self.first
        return (self.count - 1) / span if self.count > 1 and span > 0 else 0.0


def stats(bag: Bag) -> list[KeyStats]:
    by_key: dict[str, list[Sample]] = {}
    for s in bag.samples:
        by_key.setdefault(s.key, []).append(s)
    out = []
    for key in sorted(by_key):
        samples = by_key[key]
        entry = registry.lookup(key)
        name = entry.message.__name__ if entry is not None and entry.message is not None else "(unknown key)"
        stamps = [s.stamp for s in samples]
        out.append(KeyStats(key, name, len(samples), min(stamps), max(stamps), sum(len(s.payload) for s in samples)))
    return out


def info_text(path: Path, bag: Bag) -> str:
    lines = [f"file:      {path}", f"namespace: {bag.namespace}", f"samples:   {len(bag.samples)}"]
    if not bag.complete:
        lines.append(f"truncated: read up to the last whole record ({bag.problem})")
    clock = [s.stamp for s in bag.samples if s.key == keys.CLOCK]
    if clock:
        lines.append(f"sim span:  {min(clock):.3f} .. {max(clock):.3f} s ({max(clock) - min(clock):.3f} s of clock)")
    else:
        lines.append("sim span:  no clock samples")
    rows = stats(bag)
    width = max([len("key"), *(len(r.key) for r in rows)])
    lines.append("")
    lines.append(f"{'key':<{width}}  {'type':<16} {'count':>7} {'rate Hz':>8} {'first s':>9} {'last s':>9} {'bytes':>10}")
    for r in rows:
        lines.append(
            f"{r.key:<{width}}  {r.type:<16} {r.count:>7} {r.rate:>8.2f} {r.first:>9.3f} {r.last:>9.3f} {r.bytes:>10}"
        )
    return "\n".join(lines)


def cmd_info(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    path: Path = args.file
    if not path.is_file():
        parser.error(f"FILE {str(path)!r} is not a file")
    try:
        bag = read(path)
    except (OSError, McapError) as exc:
        parser.error(f"FILE {str(path)!r}: {exc}")
    sys.stdout.write(info_text(path, bag) + "\n")
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("bag", help="MCAP bus bags written by `auro up --bag`")
    bag_sub = p.add_subparsers(dest="bag_command", required=True, metavar="BAG_COMMAND")
    info = bag_sub.add_parser("info", help="keys, types, counts, rates and the sim span of a bag")
    info.add_argument("file", type=Path, metavar="FILE", help="an OUT/bus.mcap")
    info.set_defaults(func=cmd_info, subparser=info)


def key_matches(pattern: str, rel: str, namespace: str = DEFAULT_NAMESPACE) -> bool:
    """Whether the relative key `rel` is among those the relative pattern names (`*/scan`)."""
    return zenoh.KeyExpr(keys.absolute(pattern, namespace)).includes(zenoh.KeyExpr(keys.absolute(rel, namespace)))
