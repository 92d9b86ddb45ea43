"""Double claims seen from the bus: two robots holding claims on one item at one sim time.

Pure (no zenoh): `deploy.chaos` feeds it every `{robot}/fleet/state`, `world/items` and
`sim/truth`. At each world-model stamp t, a robot's claims are the `claimed` ids of its newest
FleetState stamped at or before t (and not older than `state_stale`, the world model's own
`claim_stale`). Two kinds of double claim are counted:

- `id`: two robots list the same track id;
- `item`: two robots' claimed tracks (located through the world model's map at t) are nearest
  the same ground-truth item of their colour, within `resolve_radius` (two tracks of one item).

Evaluation waits `lag` sim seconds behind the newest stamp seen, so that a state published
just before a map but delivered after it is not judged out of order. Track ids belong to one
world-model run, so right after a world_model restart a robot may list an id that now names
another item; the caller decides which stamps count as settled.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass, field

from bus_schema.messages import FleetState, SimTruth, WorldItems

RESOLVE_RADIUS = 0.25  # [m] a track further than this from every true item of its colour stays unresolved
STATE_STALE = 10.0  # [sim s] the world model's claim_stale: an older state holds no claim
LAG = 0.5  # [sim s]
TRUTH_KEPT = 200  # truth messages kept (10 Hz: 20 s)


@dataclass(frozen=True)
class DoubleClaim:
    stamp: float  # world-model stamp [sim s]
    kind: str  # "id" or "item"
    robots: tuple[str, ...]
    track_ids: tuple[int, ...]
    item_id: int | None = None  # the ground-truth item, for kind "item"


@dataclass
class ClaimAudit:
    resolve_radius: float = RESOLVE_RADIUS
    state_stale: float = STATE_STALE
    lag: float = LAG
    checks: int = 0  # world-model stamps evaluated
    claims_seen: int = 0  # (stamp, robot, id) claims evaluated
    found: list[DoubleClaim] = field(default_factory=list)
    _states: dict[str, list[FleetState]] = field(default_factory=dict)
    _worlds: list[WorldItems] = field(default_factory=list)
    _truth: deque[SimTruth] = field(default_factory=lambda: deque(maxlen=TRUTH_KEPT))
    _newest: float = -math.inf

    def on_fleet_state(self, msg: FleetState) -> None:
        states = self._states.setdefault(msg.robot_id, [])
        bisect.insort(states, msg, key=lambda s: s.stamp)
        self._newest = max(self._newest, msg.stamp)

    def on_world(self, msg: WorldItems) -> None:
        self._worlds.append(msg)
        self._newest = max(self._newest, msg.stamp)

    def on_truth(self, msg: SimTruth) -> None:
        if not self._truth or msg.stamp >= self._truth[-1].stamp:
            self._truth.append(msg)
        self._newest = max(self._newest, msg.stamp)

    def advance(self, final: bool = False) -> list[DoubleClaim]:
        """Evaluate the maps stamped `lag` or more behind the newest stamp (all when `final`);
        returns the double claims found now."""
        ready = [w for w in self._worlds if final or w.stamp <= self._newest - self.lag]
        self._worlds = [w for w in self._worlds if w not in ready]
        new: list[DoubleClaim] = []
        for world in sorted(ready, key=lambda w: w.stamp):
            new += self._check(world)
        self.found += new
        return new

    def claims_at(self, stamp: float) -> dict[str, tuple[int, ...]]:
        """Each robot's claimed ids at `stamp`."""
        out: dict[str, tuple[int, ...]] = {}
        for robot, states in self._states.items():
            i = bisect.bisect_right(states, stamp, key=lambda s: s.stamp)
            if i and stamp - states[i - 1].stamp <= self.state_stale and states[i - 1].claimed:
                out[robot] = tuple(states[i - 1].claimed)
        return out

    def _truth_at(self, stamp: float) -> SimTruth | None:
        best = None
        for truth in self._truth:
            if truth.stamp <= stamp + 1e-6:
                best = truth
        return best

    def _check(self, world: WorldItems) -> list[DoubleClaim]:
        self.checks += 1
        claims = self.claims_at(world.stamp)
        self.claims_seen += sum(len(ids) for ids in claims.values())
        found: list[DoubleClaim] = []
        by_id: dict[int, list[str]] = {}
        for robot, ids in claims.items():
            for tid in set(ids):
                by_id.setdefault(tid, []).append(robot)
        for tid, robots in sorted(by_id.items()):
            if len(robots) > 1:
                found.append(DoubleClaim(world.stamp, "id", tuple(sorted(robots)), (tid,)))
        truth = self._truth_at(world.stamp)
        if truth is None:
            return found
        tracks = {t.item_id: t for t in world.items}
        by_item: dict[int, list[tuple[str, int]]] = {}
        for robot, ids in claims.items():
            for tid in set(ids):
                track = tracks.get(tid)
                if track is None or track.predicted:
                    continue  # gone from the map, or a respawn guess that names no body yet
                near = [(math.hypot(i.x - track.x, i.y - track.y), i.item_id) for i in truth.items if i.colour == track.colour]
                if near and min(near)[0] <= self.resolve_radius:
                    by_item.setdefault(min(near)[1], []).append((robot, tid))
        for item, holders in sorted(by_item.items()):
            holding = {r for r, _ in holders}
            if len(holding) > 1:
                found.append(DoubleClaim(world.stamp, "item", tuple(sorted(holding)), tuple(sorted(t for _, t in holders)), item))
        return found
