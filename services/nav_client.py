"""An async NavigateToPose client over the bus, as Nav2's BasicNavigator / ActionClient.

A goal is sent by a query to `{robot}/nav/goal` (NavGoal -> NavGoalResponse); the navigator then
publishes `{robot}/nav/feedback` and `{robot}/nav/status` (ACTIVE, then one final SUCCEEDED /
ABORTED / CANCELED) and answers cancels on `{robot}/nav/cancel`. Status arrives on a reliable
subscription so the final status of a goal is never skipped; feedback is latest-only. Everything
is filtered by goal_id, so late messages about an older goal never leak into the current one.
When the navigator's liveliness token goes away (it died, or the router restarts) every goal it
had accepted ends ABORTED at once: a restarted navigator knows nothing of them, and waiting for
the navigation timeout would stall the robot for tens of seconds.
"""

from __future__ import annotations

import asyncio
import itertools
import uuid
from collections import OrderedDict, deque

from bus_schema import keys
from bus_schema.bus import Bus, Envelope, Inbox
from bus_schema.messages import (
    NavCancel,
    NavCancelResponse,
    NavFeedback,
    NavGoal,
    NavGoalResponse,
    NavReason,
    NavState,
    NavStatus,
)

TERMINAL = frozenset({NavState.SUCCEEDED, NavState.ABORTED, NavState.CANCELED})
_KEEP = 64  # goals whose status / feedback are remembered
_RECENT = 16  # feedback messages kept for ticks that run after newer ones arrived


class NavClient:
    """NavigateToPose client for one robot. Create it inside the running event loop."""

    def __init__(self, bus: Bus, robot: str, goal_timeout: float = 2.0, inbox: Inbox | None = None) -> None:
        """With an `inbox`, status and feedback arrive when its owner drains it (before `poll`)."""
        self.bus = bus
        self.robot = robot
        self.goal_timeout = goal_timeout  # wall [s] to wait for the goal / cancel reply
        self._nonce = uuid.uuid4().hex[:6]
        self._ids = itertools.count(1)
        self._status: OrderedDict[str, NavStatus] = OrderedDict()
        self._feedback: OrderedDict[str, NavFeedback] = OrderedDict()
        self._recent_feedback: deque[NavFeedback] = deque(maxlen=_RECENT)
        self._fresh: list[NavStatus] = []
        self._later: list[NavStatus] = []  # received, stamped after the time polled for
        self._inbox = inbox
        self._status_sub = bus.reliable(keys.nav_status(robot), NavStatus, maxsize=256, inbox=inbox)
        self._feedback_sub = bus.latest(keys.nav_feedback(robot), NavFeedback, inbox=inbox)
        self._feedback_sub.on_update.append(self._on_feedback)
        self._open: set[str] = set()  # goals accepted and not yet final
        self._navigator = bus.alive(keys.alive(f"nav_planner-{robot}"))
        self._navigator.listeners.append(self._on_navigator)

    # --- ids and bookkeeping -----------------------------------------------------------------

    def new_goal_id(self, tag: str = "") -> str:
        """A goal id unique to this client (a restarted client never reuses one)."""
        suffix = f"-{tag.lower()}" if tag else ""
        return f"{self.robot}-{self._nonce}-{next(self._ids)}{suffix}"[:64]

    def _remember(self, store: OrderedDict[str, NavStatus] | OrderedDict[str, NavFeedback], goal_id: str, msg: object) -> None:
        store[goal_id] = msg  # type: ignore[assignment]
        store.move_to_end(goal_id)
        while len(store) > _KEEP:
            store.popitem(last=False)

    def _on_feedback(self, env: Envelope[NavFeedback]) -> None:
        self._remember(self._feedback, env.msg.goal_id, env.msg)
        self._recent_feedback.append(env.msg)

    def _on_navigator(self, key: str, alive: bool) -> None:
        del key
        if alive or not self._open:
            return
        stamp = max((m.stamp for m in self._feedback.values()), default=0.0)
        for goal_id in sorted(self._open):
            self._ingest(NavStatus(stamp=stamp, goal_id=goal_id, state=NavState.ABORTED, reason=NavReason.NONE,
                                   detail="navigator lost (its liveliness token went away)"))  # fmt: skip

    def _ingest(self, status: NavStatus) -> None:
        known = self._status.get(status.goal_id)
        if known is not None and known.state in TERMINAL:
            return  # a final status is sticky: a late ACTIVE for an ended goal is ignored
        if status.state in TERMINAL:
            self._open.discard(status.goal_id)
        self._remember(self._status, status.goal_id, status)
        self._fresh.append(status)

    def poll(self, until: float | None = None) -> list[NavStatus]:
        """Drain the status queue; returns the statuses received since the last call, in order.

        With `until` [sim s], statuses stamped later stay queued for a later call: a loop that
        runs its ticks after the fact (services.controller) sees each at the tick of its stamp.
        """
        while (env := self._status_sub.get_nowait()) is not None:
            self._later.append(env.msg)
        if until is None:
            ready, self._later = self._later, []
        else:
            ready = [m for m in self._later if m.stamp <= until + 1e-9]
            if ready:
                self._later = [m for m in self._later if m.stamp > until + 1e-9]
        for msg in ready:
            self._ingest(msg)
        fresh, self._fresh = self._fresh, []
        return fresh

    def status(self, goal_id: str) -> NavStatus | None:
        """The newest status of `goal_id` seen by `poll`."""
        return self._status.get(goal_id)

    def feedback(self, goal_id: str, until: float | None = None) -> NavFeedback | None:
        """The newest feedback about `goal_id` (stamped at or before `until` [sim s], if given)."""
        if until is None:
            return self._feedback.get(goal_id)
        for msg in reversed(self._recent_feedback):
            if msg.goal_id == goal_id and msg.stamp <= until + 1e-9:
                return msg
        newest = self._feedback.get(goal_id)
        return newest if newest is not None and newest.stamp <= until + 1e-9 else None

    # --- requests ------------------------------------------------------------------------------

    async def send_goal(self, goal: NavGoal) -> NavGoalResponse:
        """Send `goal`; returns the navigator's answer. Raises QueryTimeout / QueryError."""
        response = await self.bus.query(keys.nav_goal(self.robot), goal, NavGoalResponse, timeout=self.goal_timeout)
        if response.goal_id != goal.goal_id:
            return NavGoalResponse(goal_id=goal.goal_id, accepted=False, reason=f"navigator answered for {response.goal_id}")
        known = self._status.get(goal.goal_id)
        if response.accepted and (known is None or known.state not in TERMINAL):
            self._open.add(goal.goal_id)
        return response

    async def cancel(self, goal_id: str | None, stamp: float | None = None) -> NavCancelResponse:
        """Ask the navigator to cancel `goal_id` (None: whatever is active), sent at sim time
        `stamp` [s] if given. Raises QueryTimeout / QueryError."""
        request = NavCancel(goal_id=goal_id, stamp=stamp)
        return await self.bus.query(keys.nav_cancel(self.robot), request, NavCancelResponse, timeout=self.goal_timeout)

    async def wait_result(self, goal_id: str, timeout: float | None = None) -> NavStatus:
        """Wait for the final status of `goal_id` (wall `timeout` [s]); raises TimeoutError.

        Statuses consumed here are still returned by the next `poll`. Not for a client with an
        inbox: its statuses arrive only when the owner drains it.
        """
        if self._inbox is not None:
            raise RuntimeError("wait_result needs a NavClient without an inbox")

        async def _wait() -> NavStatus:
            later, self._later = self._later, []
            for msg in later:
                self._ingest(msg)
            while True:
                while (env := self._status_sub.get_nowait()) is not None:
                    self._ingest(env.msg)
                status = self._status.get(goal_id)
                if status is not None and status.state in TERMINAL:
                    return status
                self._ingest((await self._status_sub.recv()).msg)

        return await asyncio.wait_for(_wait(), timeout)

    def close(self) -> None:
        self._status_sub.close()
        self._feedback_sub.close()
        self._navigator.close()
