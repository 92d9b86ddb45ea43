"""Pacing rules of the sim clock (DESIGN section 3), pure and wall-clock agnostic.

`PaceGate` decides whether sim time may advance to a target stamp given the live paced
participants and the sim time each one last said it awaits: never past `min(awaiting) + lag`,
except that a participant that blocks the clock for more than `stall_timeout` wall seconds is
skipped until it acknowledges again. `WallPacer` holds sim time to a target real-time factor.
Both take the wall time as an argument so tests can drive them without sleeping.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Container, Iterable, Mapping
from dataclasses import dataclass, field

_EPS = 1e-9


@dataclass(frozen=True)
class GateDecision:
    """The answer for one target stamp."""

    allowed: bool
    blockers: tuple[str, ...] = ()  # participants holding the clock back
    skipped: tuple[str, ...] = ()  # participants newly skipped for stalling
    resumed: tuple[str, ...] = ()  # skipped participants that acknowledged again
    limit: float = math.inf  # the largest stamp the non-skipped participants allow [s]


@dataclass
class PaceGate:
    """Bounded-lag lock step against every live paced participant.

    lag: how far sim time may run past a participant's `awaiting` [sim s]
    stall_timeout: how long one participant may hold the clock before it is skipped [wall s]
    """

    lag: float = 0.05
    stall_timeout: float = 2.0
    # The lag of each participant by name, when they differ (None: `lag` for all): the lock step
    # lets the world step on while the loops whose outputs it does not read finish their tick
    # (`follower_lags`), and holds the clock for them instead (`ClockSchedule.lagging`).
    lag_of: Callable[[str], float] | None = None
    _last_ack: dict[str, float | None] = field(default_factory=dict)
    _blocked_since: dict[str, float] = field(default_factory=dict)
    _skipped: dict[str, float | None] = field(default_factory=dict)  # name -> the ack it stalled on

    @property
    def skipped(self) -> frozenset[str]:
        return frozenset(self._skipped)

    def decide(
        self, target: float, live: Iterable[str], acks: Mapping[str, float], wall: float, published: float = math.inf
    ) -> GateDecision:
        """May the clock advance to `target` [sim s]? `acks` maps participant -> awaiting [sim s].
        `published` [sim s] is the newest clock stamp sent: a participant awaiting a later one
        waits for the clock, not the other way round, so it is never skipped for stalling."""
        live_set = set(live)
        for gone in [n for n in self._last_ack if n not in live_set]:
            self._last_ack.pop(gone, None)
            self._blocked_since.pop(gone, None)
            self._skipped.pop(gone, None)
        blockers: list[str] = []
        skipped: list[str] = []
        resumed: list[str] = []
        limit = math.inf
        for name in sorted(live_set):
            ack = acks.get(name)
            if name not in self._last_ack or self._last_ack[name] != ack:
                # Any new acknowledgement is progress: restart its stall timer.
                self._last_ack[name] = ack
                self._blocked_since.pop(name, None)
            if name in self._skipped:
                if self._skipped[name] == ack:
                    continue
                del self._skipped[name]
                resumed.append(name)
            awaiting = ack if ack is not None else 0.0
            lag = self.lag if self.lag_of is None else self.lag_of(name)
            limit = min(limit, awaiting + lag)
            if target <= awaiting + lag + _EPS:
                self._blocked_since.pop(name, None)
                continue
            if awaiting > published + _EPS:  # it waits for a clock stamp not sent yet: not stalled
                self._blocked_since.pop(name, None)
                blockers.append(name)
                continue
            since = self._blocked_since.setdefault(name, wall)
            if wall - since > self.stall_timeout:
                self._skipped[name] = ack
                self._blocked_since.pop(name, None)
                skipped.append(name)
                continue
            blockers.append(name)
        return GateDecision(not blockers, tuple(blockers), tuple(skipped), tuple(resumed), limit)

    def next_deadline(self, wall: float) -> float | None:
        """The wall time at which the earliest current blocker would be skipped, if any."""
        if not self._blocked_since:
            return None
        return min(self._blocked_since.values()) + self.stall_timeout


@dataclass
class WallPacer:
    """Holds sim time to `speed` x wall time; `speed=None` runs as fast as possible.

    When the simulation falls more than `max_behind` wall seconds behind its schedule (a slow
    participant held it), the schedule is re-anchored instead of bursting to catch up.
    """

    speed: float | None
    max_behind: float = 0.25
    _anchor: tuple[float, float] | None = None  # (sim time [s], wall time [s])

    def delay(self, sim_time: float, wall: float) -> float:
        """Wall seconds to wait before publishing `sim_time`."""
        if self.speed is None:
            return 0.0
        if self._anchor is None:
            self._anchor = (sim_time, wall)
            return 0.0
        sim0, wall0 = self._anchor
        due = wall0 + (sim_time - sim0) / self.speed
        if wall - due > self.max_behind:
            self._anchor = (sim_time, wall)
            return 0.0
        return max(0.0, due - wall)


def participant_name(key: str) -> str:
    """`pace/controller-robot1` or `alive/pace/controller-robot1` -> `controller-robot1`."""
    return key.rsplit("/", 1)[-1]


@dataclass
class ClockSchedule:
    """When the simulator publishes `auro/clock`: only when someone needs it, and only once the
    input-driven participants have handled every input up to it.

    Every paced loop says which sim time it sleeps until (its ack's `awaiting`), so the clock is
    published on the first step at or after any stamp a live loop awaits, when a participant has
    joined without acking yet (it waits for its first sample), and otherwise at least every
    `heartbeat` sim seconds for observers that only watch it (progress displays). Between those
    stamps nobody is waiting for the clock, and a sample would only cost every subscriber a
    wake-up. An input-driven participant (the pose service, driven by odometry) acks past the
    newest input it has handled; a stamp is published only once each has handled the newest
    input published up to it (`inputs_through`), so a loop woken at t reads their outputs of
    every input up to t. One that holds the clock for more than `stall_timeout` wall seconds is
    passed over until it acks again.

    heartbeat: the longest gap between two published stamps [sim s]
    stall_timeout: how long an input-driven participant may hold the clock [wall s]
    """

    heartbeat: float = 0.1
    stall_timeout: float = 2.0
    last: float = -math.inf  # the newest published stamp [s]
    _announce: bool = True  # publish on the next chance regardless (a newcomer waits for a sample)
    _held_since: float | None = None  # wall time [s] since an input participant holds a stamp
    _passed_over: dict[str, float | None] = field(default_factory=dict)  # name -> the ack it stalled on

    def joined(self) -> None:
        """A participant joined: it waits for a clock sample before it can ack."""
        self._announce = True

    def wanted(self, now: float, ticking: Iterable[str], acks: Mapping[str, float]) -> bool:
        """Does anyone need the clock at sim time `now` [s]?"""
        if now <= self.last + _EPS:
            return False
        if self._announce or now - self.last >= self.heartbeat - _EPS:
            return True
        for name in ticking:
            awaiting = acks.get(name)
            if awaiting is None or self.last + _EPS < awaiting <= now + _EPS:
                return True
        return False

    def holders(self, inputs_through: float, inputs: Iterable[str], acks: Mapping[str, float]) -> list[str]:
        """The input-driven participants that have not yet handled the inputs stamped `inputs_through` [s]."""
        held = []
        for name in inputs:
            ack = acks.get(name)
            if name in self._passed_over:
                if self._passed_over[name] == ack:
                    continue
                del self._passed_over[name]
            if ack is None or ack <= inputs_through + _EPS:
                held.append(name)
        return held

    def due(
        self,
        now: float,
        ticking: Iterable[str],
        acks: Mapping[str, float],
        inputs: Iterable[str] = (),
        *,
        wall: float = 0.0,
        inputs_through: float | None = None,
    ) -> tuple[bool, list[str]]:
        """Must the clock be published at sim time `now` [s]? `inputs_through` [s] is the stamp of
        the newest input the input-driven participants were sent (default `now`). Also returns
        the input-driven participants newly passed over for stalling (to be logged)."""
        if not self.wanted(now, ticking, acks):
            return False, []
        held = self.holders(now if inputs_through is None else inputs_through, inputs, acks)
        if not held:
            self._held_since = None
            return True, []
        if self._held_since is None:
            self._held_since = wall
        if wall - self._held_since <= self.stall_timeout:
            return False, []
        for name in held:
            self._passed_over[name] = acks.get(name)
        self._held_since = None
        return True, held

    def lagging(self, now: float, ticking: Iterable[str], acks: Mapping[str, float], skipped: Iterable[str] = ()) -> list[str]:
        """The paced loops that have not yet acked their ticks before `now` [s] (awaiting an
        earlier stamp), leaving out `skipped` ones and newcomers without an ack: in the lock
        step the clock waits for them (`follower_lags` let the world step on meanwhile)."""
        left_out = set(skipped)
        return [n for n in ticking if n not in left_out and (a := acks.get(n)) is not None and a < now - _EPS]

    def published(self, now: float) -> None:
        self.last = now
        self._announce = False


def follower_lags(followers: Container[str], period: float) -> Callable[[str], float]:
    """The lock step's lag per participant: `period` [sim s] (one tick of the clock grid) for
    the `followers` (the loops whose acks say `follows`: the simulator reads none of their
    outputs, and they read their inputs by stamp), 0 for every other loop (the nav planners,
    whose cmd_vel drives the world, and any loop that does not say). The world then steps to
    the next stamp as soon as the others have acked it, while the followers finish their tick;
    what it publishes meanwhile is stamped after that tick, so they read it only at a later
    one, and the clock of the next stamp still waits for every loop (`ClockSchedule.lagging`):
    each tick sees exactly what it saw when the world waited for everyone."""

    def lag(name: str) -> float:
        return period if name in followers else 0.0

    return lag
