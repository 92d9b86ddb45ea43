"""The event loop every process runs on (bus_schema.runtime.event_loop_factory / run_loop)."""

from __future__ import annotations

import asyncio

import pytest
import uvloop

from bus_schema import runtime


def test_uvloop_is_the_default(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(runtime.EVENT_LOOP_ENV, raising=False)
    assert runtime.event_loop_factory() is uvloop.new_event_loop


def test_the_standard_loop_on_request(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(runtime.EVENT_LOOP_ENV, "asyncio")
    assert runtime.event_loop_factory() is None


def test_an_unknown_loop_is_refused_by_name(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(runtime.EVENT_LOOP_ENV, "trio")
    with pytest.raises(ValueError, match=r"AURO_EVENT_LOOP must be uvloop or asyncio, got 'trio'"):
        runtime.event_loop_factory()


@pytest.mark.parametrize(("choice", "loop_type"), [("uvloop", uvloop.Loop), ("asyncio", asyncio.BaseEventLoop)])
def test_run_loop_runs_the_coroutine_on_the_chosen_loop(
    monkeypatch: pytest.MonkeyPatch, choice: str, loop_type: type[asyncio.AbstractEventLoop]
) -> None:
    monkeypatch.setenv(runtime.EVENT_LOOP_ENV, choice)

    async def main() -> int:
        loop = asyncio.get_running_loop()
        assert isinstance(loop, loop_type)
        assert isinstance(loop, uvloop.Loop) == (choice == "uvloop")
        fut: asyncio.Future[int] = loop.create_future()
        loop.call_soon_threadsafe(fut.set_result, 7)  # a wake-up from outside, as zenoh's thread does
        return await fut

    assert runtime.run_loop(main()) == 7
