"""The async Bus: typed publish, `latest` / `reliable` subscriptions, queries, queryables and
liveliness over one zenoh session.

Zenoh calls its callbacks on its own threads; every callback here only copies the key and the
payload bytes and hands them to the event loop. Decoding, validation and user code run on the
loop. A payload that fails validation is logged (rate limited) with its key and error and
dropped; the subscription keeps working.

Handing a sample to the loop costs far more than decoding it (a thread switch, the GIL and a
wake-up of the loop), so the bus keeps that cost down two ways: subscriber callbacks run on the
zenoh thread that received the sample (no Python thread per subscription, and samples of one
session reach the loop in arrival order), and samples that arrive while the loop has not yet
run the previous hand-over join it instead of waking the loop again. A loop that reads its
inputs only at its own ticks goes further: its subscriptions share an `Inbox`, whose samples
wait in zenoh's own channels (no Python on zenoh's thread, no wake-up of the loop), and the loop
drains it when it ticks.
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import itertools
import logging
import threading
import time
from collections import deque
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import zenoh
import zenoh.ext
from pydantic import BaseModel

from bus_schema import keys
from bus_schema.codec import ENCODING, DecodeError, decode, encode
from bus_schema.messages import ServiceError
from bus_schema.zconfig import ZenohSettings, build_config

M = TypeVar("M", bound=BaseModel)
R = TypeVar("R", bound=BaseModel)

log = logging.getLogger("auro.bus")


class BusError(Exception):
    """Base of the bus's own errors."""


class QueryError(BusError):
    """A query got an error reply, no reply, or an undecodable reply."""

    def __init__(self, key: str, code: str, detail: str) -> None:
        super().__init__(f"query {key}: {code}: {detail}")
        self.key = key
        self.code = code
        self.detail = detail


class QueryTimeout(QueryError):
    """No queryable answered within the timeout."""


class RateLimitedLog:
    """Logs at most one line per `period` [s] wall time per key, counting what it suppressed."""

    def __init__(self, logger: logging.Logger, period: float = 5.0) -> None:
        self._logger = logger
        self._period = period
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def warning(self, key: str, message: str, *args: object) -> None:
        now = time.monotonic()
        if now - self._last.get(key, -1e9) < self._period:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return
        suppressed = self._suppressed.pop(key, 0)
        self._last[key] = now
        suffix = f" ({suppressed} similar suppressed)" if suppressed else ""
        self._logger.warning(message + suffix, *args)


@dataclass(frozen=True)
class Envelope(Generic[M]):
    key: str  # relative to the namespace
    msg: M
    received: float  # wall clock, time.monotonic() [s]


class Inbox:
    """Subscriptions whose samples wait in zenoh's own channels until the loop drains them.

    A subscription of an inbox has no Python callback at all: zenoh keeps its samples in a
    ring channel (the oldest dropped past `capacity`) without taking the GIL or waking the loop.
    `drain()`, called by the loop at its own pace (a control tick), decodes and dispatches them:
    subscription by subscription in the order they were declared, each in arrival order. Until
    then a subscription of the inbox shows the samples drained so far.
    """

    def __init__(self) -> None:
        self._subs: list[_Subscription[Any]] = []

    def _add(self, sub: _Subscription[Any]) -> None:
        self._subs.append(sub)

    def drain(self) -> int:
        """Dispatch every sample received so far; returns how many."""
        n = 0
        for sub in self._subs:
            zsub = sub._zsub
            if zsub is None:
                continue
            try:
                while (sample := zsub.try_recv()) is not None:
                    sub._on_payload(str(sample.key_expr), sample.payload.to_bytes())
                    n += 1
            except zenoh.ZError:  # undeclared meanwhile (the bus is closing)
                continue
        return n


INBOX_CAPACITY = 256  # samples a `latest` subscription of an inbox keeps between two drains


class _Subscription(Generic[M]):
    def __init__(self, bus: Bus, rel: str, message_type: type[M]) -> None:
        self._bus = bus
        self.rel = rel
        self.message_type = message_type
        self.received = 0
        self.rejected = 0
        self._zsub: Any = None

    def _on_payload(self, key: str, payload: bytes) -> None:
        raise NotImplementedError

    def _accept(self, key: str, payload: bytes) -> Envelope[M] | None:
        try:
            msg = decode(self.message_type, payload)
        except DecodeError as exc:
            self.rejected += 1
            self._bus.rejections.warning(f"sub:{self.rel}", "dropped message on %s: %s", key, exc)
            return None
        self.received += 1
        return Envelope(keys.relative(key, self._bus.namespace), msg, time.monotonic())

    def close(self) -> None:
        if self._zsub is not None:
            with contextlib.suppress(Exception):
                self._zsub.undeclare()
            self._zsub = None


class Latest(_Subscription[M]):
    """Keeps the newest message per key; readers may skip messages (odometry, pose, detections)."""

    def __init__(self, bus: Bus, rel: str, message_type: type[M]) -> None:
        super().__init__(bus, rel, message_type)
        self._by_key: dict[str, Envelope[M]] = {}
        self._newest: Envelope[M] | None = None
        self._changed = asyncio.Event()
        self.on_update: list[Callable[[Envelope[M]], None]] = []

    def _on_payload(self, key: str, payload: bytes) -> None:
        env = self._accept(key, payload)
        if env is None:
            return
        self._by_key[env.key] = env
        self._newest = env
        self._changed.set()
        for callback in self.on_update:
            callback(env)

    @property
    def value(self) -> M | None:
        """The newest message on any matching key, or None before the first."""
        return self._newest.msg if self._newest else None

    @property
    def envelope(self) -> Envelope[M] | None:
        return self._newest

    def by_key(self) -> dict[str, Envelope[M]]:
        """The newest message of each matching key (for wildcard subscriptions)."""
        return dict(self._by_key)

    async def next(self, timeout: float | None = None) -> M:
        """Wait for a message newer than the last call's; raises TimeoutError."""
        self._changed.clear()
        # asyncio.timeout, not wait_for: on Python 3.11 wait_for can swallow the cancellation of
        # an enclosing timeout that fires at the same moment, and a retry loop then never ends.
        async with asyncio.timeout(timeout):
            await self._changed.wait()
        assert self._newest is not None
        return self._newest.msg

    async def first(self, timeout: float | None = None) -> M:
        """The current value, waiting for one if none has arrived yet."""
        if self._newest is not None:
            return self._newest.msg
        return await self.next(timeout)


class Reliable(_Subscription[M]):
    """A bounded queue of every message (goals, commands, item events); drops the oldest when full."""

    def __init__(self, bus: Bus, rel: str, message_type: type[M], maxsize: int) -> None:
        super().__init__(bus, rel, message_type)
        self._queue: deque[Envelope[M]] = deque()
        self._maxsize = maxsize
        self._ready = asyncio.Event()
        self.overflowed = 0

    def _on_payload(self, key: str, payload: bytes) -> None:
        env = self._accept(key, payload)
        if env is None:
            return
        if len(self._queue) >= self._maxsize:
            self._queue.popleft()
            self.overflowed += 1
            self._bus.rejections.warning(f"overflow:{self.rel}", "queue for %s full, dropped the oldest message", self.rel)
        self._queue.append(env)
        self._ready.set()

    def __len__(self) -> int:
        return len(self._queue)

    def get_nowait(self) -> Envelope[M] | None:
        if not self._queue:
            return None
        env = self._queue.popleft()
        if not self._queue:
            self._ready.clear()
        return env

    async def recv(self, timeout: float | None = None) -> Envelope[M]:
        """The next queued message; raises TimeoutError."""
        async with asyncio.timeout(timeout):
            while not self._queue:
                self._ready.clear()
                await self._ready.wait()
        env = self._queue.popleft()
        if not self._queue:
            self._ready.clear()
        return env

    def __aiter__(self) -> AsyncIterator[Envelope[M]]:
        return self._iterate()

    async def _iterate(self) -> AsyncIterator[Envelope[M]]:
        while True:
            yield await self.recv()


class Alive:
    """The set of live liveliness tokens matching a pattern, kept current."""

    def __init__(self, bus: Bus, rel: str) -> None:
        self._bus = bus
        self.rel = rel
        self.tokens: set[str] = set()
        self._changed = asyncio.Event()
        self._zsub: Any = None
        self.listeners: list[Callable[[str, bool], None]] = []

    def _on_token(self, key: str, alive: bool) -> None:
        rel = keys.relative(key, self._bus.namespace)
        if alive:
            self.tokens.add(rel)
        else:
            self.tokens.discard(rel)
        for listener in self.listeners:
            listener(rel, alive)
        self._changed.set()

    async def wait_for(self, predicate: Callable[[set[str]], bool], timeout: float | None = None) -> None:
        """Wait until `predicate(tokens)` holds; raises TimeoutError."""

        async def _wait() -> None:
            while not predicate(self.tokens):
                self._changed.clear()
                await self._changed.wait()

        await asyncio.wait_for(_wait(), timeout)

    def close(self) -> None:
        if self._zsub is not None:
            with contextlib.suppress(Exception):
                self._zsub.undeclare()
            self._zsub = None


Handler = Callable[[M], "Awaitable[BaseModel] | BaseModel"]


class Bus:
    """One zenoh session with typed helpers. Create it inside a running event loop."""

    def __init__(self, session: zenoh.Session, namespace: str = keys.DEFAULT_NAMESPACE, owns_session: bool = True) -> None:
        """`owns_session`: close() closes the session too; False for services composed in one
        process, each with its own Bus over the process's one session (runtime.serve_composed)."""
        self.session = session
        self.owns_session = owns_session
        self.namespace = namespace
        self.loop = asyncio.get_running_loop()
        self.rejections = RateLimitedLog(logging.getLogger("auro.bus.rejected"))
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._kept: dict[str, zenoh.ext.AdvancedPublisher] = {}  # publish_kept's, with a cache
        self._declared: list[Any] = []
        self._tasks: set[asyncio.Task[None]] = set()
        self._closed = False
        self._ids = itertools.count()
        # Samples handed to the loop, and whether a hand-over is already scheduled (see hand_over).
        self._pending: deque[tuple[Callable[[str, bytes], None], str, bytes]] = deque()
        self._scheduled = False

    @classmethod
    @contextlib.asynccontextmanager
    async def open(cls, settings: ZenohSettings) -> AsyncIterator[Bus]:
        """Open a session for `settings` and close everything declared on it at exit."""
        config = build_config(settings)
        session = await asyncio.to_thread(zenoh.open, config)
        bus = cls(session, settings.namespace)
        try:
            yield bus
        finally:
            await bus.close()

    def key(self, rel: str) -> str:
        return keys.absolute(rel, self.namespace)

    # --- publish ----------------------------------------------------------------------------

    def publish(self, rel: str, message: BaseModel) -> None:
        """Publish `message` on `rel`. Streams drop under congestion; events that must arrive
        (`keys.must_arrive`) block briefly instead."""
        if self._closed:
            return
        publisher = self._publishers.get(rel)
        if publisher is None:
            congestion = zenoh.CongestionControl.BLOCK if keys.must_arrive(rel) else zenoh.CongestionControl.DROP
            publisher = self.session.declare_publisher(self.key(rel), encoding=ENCODING, congestion_control=congestion)
            self._publishers[rel] = publisher
        publisher.put(encode(message))

    def publish_kept(self, rel: str, message: BaseModel, history: int) -> None:
        """Publish `message` on `rel` through a zenoh-ext AdvancedPublisher that keeps the last
        `history` samples, so a `reliable(..., history=...)` subscriber that (re)starts late or
        loses the router for a while recovers every sample it missed (used for the item log)."""
        if self._closed:
            return
        publisher = self._kept.get(rel)
        if publisher is None:
            publisher = zenoh.ext.declare_advanced_publisher(
                self.session,
                self.key(rel),
                encoding=ENCODING,
                congestion_control=zenoh.CongestionControl.BLOCK,
                cache=zenoh.ext.CacheConfig(max_samples=history),
                sample_miss_detection=zenoh.ext.MissDetectionConfig(heartbeat=0.5, sporadic_heartbeat=None),
                publisher_detection=True,
            )
            self._kept[rel] = publisher
        publisher.put(encode(message))

    def put_raw(self, rel: str, payload: bytes, encoding: zenoh.Encoding = ENCODING) -> None:
        """Publish bytes as they are: for tools and fault tests, not for services. It blocks
        rather than drops under congestion: a fault injected must arrive."""
        self.session.put(self.key(rel), payload, encoding=encoding, congestion_control=zenoh.CongestionControl.BLOCK)

    # --- subscribe --------------------------------------------------------------------------

    def _dispatch(self) -> None:
        # The loop: run every sample handed over so far, in arrival order.
        self._scheduled = False
        pending = self._pending
        while pending:
            on_payload, key, payload = pending.popleft()
            on_payload(key, payload)

    def hand_over(self, on_payload: Callable[[str, bytes], None]) -> Any:
        """A zenoh handler that runs `on_payload(key, payload)` on the loop for each sample, in
        arrival order, with one loop wake-up for all the samples that arrive meanwhile."""
        loop = self.loop
        pending = self._pending
        loop_thread = threading.get_ident()  # a Bus is made on its loop's thread

        def callback(sample: zenoh.Sample) -> None:
            # zenoh thread: copy out and hand over, nothing more (the loop may be closing).
            pending.append((on_payload, str(sample.key_expr), sample.payload.to_bytes()))
            # `_scheduled` is True only while a dispatch is scheduled and has not started (it
            # clears the flag first), so that dispatch will see this sample: no wake-up needed.
            if not self._scheduled:
                self._scheduled = True
                try:
                    if threading.get_ident() == loop_thread:
                        # Local delivery (a publisher of this process, composed services): the
                        # put runs this on the loop's thread; no wake-up through the self-pipe.
                        loop.call_soon(self._dispatch)
                    else:
                        loop.call_soon_threadsafe(self._dispatch)
                except RuntimeError:
                    self._scheduled = False

        # zenoh-python runs a plain callable on a Python thread of its own per subscription
        # ("indirect"); this one only copies bytes and appends, so it runs on zenoh's thread.
        return zenoh.handlers.Callback(callback, indirect=False)

    def latest(self, rel: str, message_type: type[M], inbox: Inbox | None = None) -> Latest[M]:
        """The newest message per key on `rel`. With an `inbox`, samples wait there (no loop
        wake-up) until the owner drains it; `next()` then only returns after a drain."""
        sub = Latest(self, rel, message_type)
        if inbox is None:
            sub._zsub = self.session.declare_subscriber(self.key(rel), self.hand_over(sub._on_payload))
        else:
            sub._zsub = self.session.declare_subscriber(self.key(rel), zenoh.handlers.RingChannel(INBOX_CAPACITY))
            inbox._add(sub)
        self._declared.append(sub)
        return sub

    def reliable(
        self, rel: str, message_type: type[M], maxsize: int = 1000, history: int = 0, inbox: Inbox | None = None
    ) -> Reliable[M]:
        """A bounded queue of every message on `rel`. With `history` > 0 it is a zenoh-ext
        AdvancedSubscriber: it first receives up to `history` cached samples of each
        `publish_kept` publisher, and recovers samples missed while the router was away. With an
        `inbox`, samples reach the queue when the owner drains the inbox."""
        sub = Reliable(self, rel, message_type, maxsize)
        handler = self.hand_over(sub._on_payload) if inbox is None else zenoh.handlers.RingChannel(maxsize)
        if history > 0:
            sub._zsub = zenoh.ext.declare_advanced_subscriber(
                self.session,
                self.key(rel),
                handler,
                history=zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=history),
                recovery=zenoh.ext.RecoveryConfig(periodic_queries=None, heartbeat=True),
                subscriber_detection=True,
            )
        else:
            sub._zsub = self.session.declare_subscriber(self.key(rel), handler)
        if inbox is not None:
            inbox._add(sub)
        self._declared.append(sub)
        return sub

    # --- liveliness -------------------------------------------------------------------------

    def declare_token(self, rel: str) -> zenoh.LivelinessToken:
        token = self.session.liveliness().declare_token(self.key(rel))
        self._declared.append(token)
        return token

    def alive(self, rel: str) -> Alive:
        watch = Alive(self, rel)
        loop = self.loop

        def callback(sample: zenoh.Sample) -> None:
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(watch._on_token, str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        # Every zenoh callback here runs on zenoh's own thread (`indirect=False`): it only copies
        # out and hands over to the loop. The default would run it on a Python thread of its
        # own, one more thread hop (and, for a query, one more thread) per sample.
        handler = zenoh.handlers.Callback(callback, indirect=False)
        watch._zsub = self.session.liveliness().declare_subscriber(self.key(rel), handler, history=True)
        self._declared.append(watch)
        return watch

    # --- query / serve ----------------------------------------------------------------------

    async def query(self, rel: str, request: BaseModel, reply_type: type[R], timeout: float = 2.0) -> R:
        """Ask the queryable on `rel`; the first reply wins.

        Raises QueryTimeout when nothing answers in `timeout` [s] wall time (or no queryable
        exists), QueryError for an error reply or an undecodable reply.
        """
        loop = self.loop
        done: asyncio.Future[tuple[str, bytes, bool]] = loop.create_future()

        def settle(result: tuple[str, bytes, bool] | None) -> None:
            if done.done():
                return
            if result is None:
                done.set_exception(QueryTimeout(rel, "NO_REPLY", f"no queryable answered within {timeout:g} s"))
            else:
                done.set_result(result)

        def on_reply(reply: zenoh.Reply) -> None:
            try:
                if reply.ok is not None:
                    item = (str(reply.ok.key_expr), reply.ok.payload.to_bytes(), True)
                else:
                    item = (rel, reply.err.payload.to_bytes() if reply.err is not None else b"", False)
                loop.call_soon_threadsafe(settle, item)
            except RuntimeError:
                pass

        def on_drop() -> None:
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(settle, None)

        self.session.get(
            self.key(rel),
            zenoh.handlers.Callback(on_reply, on_drop, indirect=False),
            payload=encode(request),
            encoding=ENCODING,
            timeout=timeout,
            target=zenoh.QueryTarget.BEST_MATCHING,
        )
        try:
            _, payload, ok = await asyncio.wait_for(done, timeout + 0.5)
        except TimeoutError:
            raise QueryTimeout(rel, "NO_REPLY", f"no queryable answered within {timeout:g} s") from None
        if not ok:
            try:
                err = decode(ServiceError, payload)
            except DecodeError:
                raise QueryError(rel, "ERROR_REPLY", payload[:200].decode("utf-8", "replace")) from None
            raise QueryError(rel, err.error, err.detail)
        try:
            return decode(reply_type, payload)
        except DecodeError as exc:
            raise QueryError(rel, "BAD_REPLY", str(exc)) from None

    def serve(
        self, rel: str, request_type: type[M], handler: Callable[[M], Awaitable[BaseModel] | BaseModel]
    ) -> zenoh.Queryable[None]:
        """Answer queries on `rel` with `handler`; a bad request or a failing handler gets a
        ServiceError reply (BAD_REQUEST / HANDLER_FAILED) instead of silence."""
        loop = self.loop

        def on_query_loop(query: zenoh.Query, payload: bytes) -> None:
            task = loop.create_task(self._answer(rel, query, payload, request_type, handler))
            self._tasks.add(task)
            task.add_done_callback(self._tasks.discard)

        def on_query(query: zenoh.Query) -> None:
            try:
                payload = query.payload.to_bytes() if query.payload is not None else b""
                loop.call_soon_threadsafe(on_query_loop, query, payload)
            except RuntimeError:
                pass

        queryable = self.session.declare_queryable(self.key(rel), zenoh.handlers.Callback(on_query, indirect=False))
        self._declared.append(queryable)
        return queryable

    async def _answer(
        self,
        rel: str,
        query: zenoh.Query,
        payload: bytes,
        request_type: type[M],
        handler: Callable[[M], Awaitable[BaseModel] | BaseModel],
    ) -> None:
        try:
            try:
                request = decode(request_type, payload)
            except DecodeError as exc:
                self.rejections.warning(f"query:{rel}", "refused query on %s: %s", rel, exc)
                query.reply_err(encode(ServiceError(error="BAD_REQUEST", detail=str(exc)[:2000])), encoding=ENCODING)
                return
            try:
                result = handler(request)
                if inspect.isawaitable(result):
                    result = await result
                assert isinstance(result, BaseModel), f"handler returned {type(result).__name__}"
            except asyncio.CancelledError:
                raise
            except Exception as exc:
                log.exception("handler for %s failed", rel)
                detail = f"{type(exc).__name__}: {exc}"[:2000]
                query.reply_err(encode(ServiceError(error="HANDLER_FAILED", detail=detail)), encoding=ENCODING)
                return
            query.reply(query.key_expr, encode(result), encoding=ENCODING)
        except zenoh.ZError as exc:
            log.warning("could not reply on %s: %s", rel, exc)
        finally:
            with contextlib.suppress(Exception):
                query.drop()  # type: ignore[no-untyped-call]

    # --- lifecycle --------------------------------------------------------------------------

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for task in list(self._tasks):
            task.cancel()
        for item in reversed(self._declared):
            with contextlib.suppress(Exception):
                if hasattr(item, "close"):
                    item.close()
                else:
                    item.undeclare()
        for publisher in self._publishers.values():
            with contextlib.suppress(Exception):
                publisher.undeclare()  # type: ignore[no-untyped-call]
        for kept in self._kept.values():
            with contextlib.suppress(Exception):
                kept.undeclare()  # type: ignore[no-untyped-call]
        if self.owns_session:
            await asyncio.to_thread(self.session.close)
