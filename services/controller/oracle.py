"""The `oracle` strategy: the fleet's planner with perfect perception. IT READS GROUND TRUTH.

!!! BENCHMARKS ONLY !!! This strategy subscribes to `sim/truth` (every item's true position and
cluster, every robot's true pose and held item), which DESIGN section 4 forbids to robot logic.
It exists so that `auro bench mission --strategy seed,fleet,oracle` can express a strategy's
score as a fraction of what robots with perfect knowledge achieve on the same seeds; it is never a
product strategy, and the controller logs a WARNING when it is loaded.

What it is: `FleetStrategy` (options by value per round-trip time, upgrades through the swap rule
with their cluster bonus, keep-outs around cheaper items while holding, per-robot home lanes) fed
by ground truth instead of the shared world model and its own camera:

- the item map is the truth: every free item, exact position, exact respawn cluster centre, never
  a predicted respawn, never a missed or ghost item, nothing to explore for;
- the held item's cluster is known exactly, so every upgrade's bonus is computed on the truth;
- claims need no world model: each oracle robot resolves them from the robots' own FleetState
  messages by one deterministic rule (`resolve_claims`), so two robots never chase one item for
  longer than a claim round trip.

So the oracle bounds what better perception and coordination could add to the fleet's planning;
it is not a proven optimum of the collection problem (its choices are the same greedy renewal
rates), which the README says where it reports fractions of it.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import ClassVar

from pydantic import BaseModel

from bus_schema import keys
from bus_schema.messages import (
    Colour,
    FleetState,
    MissionInfo,
    SimTruth,
)
from services.controller.fleet import FleetParams, FleetStrategy, State
from services.controller.fleet_plan import Explorer, ItemView
from services.controller.strategy import Action, Log, Snapshot, StrategyContext
from services.world_model import camera

log = logging.getLogger("auro.controller.oracle")

GROUND_TRUTH_WARNING = (
    "strategy 'oracle' READS GROUND TRUTH (sim/truth): it is an upper bound for benchmarks only, never robot logic"
)


@dataclass(frozen=True)
class OracleParams:
    """claim_settle: a robot takes an item nobody else wants only after wanting it this long [s],
    so that a rival's want published in the same instant is seen first; peer_stale: a robot's
    FleetState older than this no longer holds claims [s]."""

    claim_settle: float = 0.15
    peer_stale: float = 2.0


# --- pure claim resolution -------------------------------------------------------------------------


def resolve_claims(
    me: str,
    want: list[int],
    claimed: list[int],
    peers: Mapping[str, FleetState],
    *,
    now: float,
    settled: bool,
    params: OracleParams,
) -> dict[int, str]:
    """The owner, as this robot sees it, of every item it cannot take or has taken (item -> robot).

    Every oracle robot evaluates the same rule on the same messages: a claim beats a want; between
    equals the lower robot id wins. An item is listed for a peer that beats what this robot could
    hold on it (its claim, or else a want); an item only lower-ranked robots want stays open to
    this robot. Its own wants become its own once `settled` (wanted for `claim_settle`), its
    claims at once. Peers whose state is stale hold nothing.
    """
    mine_claimed = set(claimed)
    best: dict[int, tuple[int, str]] = {}  # item -> (0 claim / 1 want, robot) of the strongest peer
    for robot, state in peers.items():
        if robot == me or now - state.stamp > params.peer_stale:
            continue
        for level, ids in ((0, state.claimed), (1, state.want)):
            for i in ids:
                if i not in best or (level, robot) < best[i]:
                    best[i] = (level, robot)
    out: dict[int, str] = {}
    for i, (level, robot) in best.items():
        if (level, robot) < (0 if i in mine_claimed else 1, me):
            out[i] = robot
    for i in want:
        if i not in out and (i in mine_claimed or settled):
            out[i] = me
    return out


def truth_items(truth: SimTruth) -> list[ItemView]:
    """The free items of the truth as the planner's views: exact, with their cluster centres."""
    centres = {c.index: (c.x, c.y) for c in truth.clusters}
    return [
        ItemView(i.item_id, i.colour, i.value, i.x, i.y, 0.0, centres.get(i.cluster, (i.x, i.y)), False)
        for i in truth.items
        if i.held_by is None
    ]


def held_cluster(truth: SimTruth, robot: str) -> tuple[float, float] | None:
    """The centre of the cluster the item `robot` holds will respawn in, when it holds one."""
    me = next((r for r in truth.robots if r.robot_id == robot), None)
    if me is None or me.holding is None:
        return None
    item = next((i for i in truth.items if i.item_id == me.holding), None)
    cluster = next((c for c in truth.clusters if item is not None and c.index == item.cluster), None)
    return (cluster.x, cluster.y) if cluster is not None else None


# --- the strategy ----------------------------------------------------------------------------------


class OracleStrategy(FleetStrategy):
    """The fleet strategy on ground truth (benchmarks only; see the module docstring)."""

    name = "oracle"
    prospect: ClassVar[bool] = False  # nothing is hidden from it
    # The fleet's inputs, with the truth in place of the world model's map and coverage.
    extra_inputs: ClassVar[dict[str, tuple[str, type[BaseModel]]]] = {
        name: spec for name, spec in FleetStrategy.extra_inputs.items() if name not in ("world", "coverage")
    }
    extra_inputs["truth"] = (keys.SIM_TRUTH, SimTruth)
    extra_inputs["mission"] = (keys.SIM_MISSION, MissionInfo)

    def __init__(
        self,
        ctx: StrategyContext,
        params: FleetParams | None = None,
        *,
        oracle: OracleParams | None = None,
        explorer: Explorer | None = None,
    ) -> None:
        super().__init__(ctx, params, explorer=explorer)
        self.oracle = oracle or OracleParams()
        self.truth: SimTruth | None = None
        self._warned = False
        log.warning(GROUND_TRUTH_WARNING)

    # Ground truth replaces the world model and this robot's own camera.

    def _ingest(self, snap: Snapshot) -> None:
        super()._ingest(snap)
        for msg in snap.extras.get("truth", {}).values():
            if isinstance(msg, SimTruth) and (self.truth is None or msg.stamp >= self.truth.stamp):
                self.truth = msg
        truth = self.truth
        if truth is None:
            return
        if truth.stamp > self.map_stamp:
            self.map_stamp = truth.stamp
            self.world_items = truth_items(truth)
        settled = self._state is State.CLAIM and snap.now - self.claim_since >= self.oracle.claim_settle
        self.granted = resolve_claims(
            self.ctx.robot, self.want, self.claimed, self.peers, now=snap.now, settled=settled, params=self.oracle
        )

    def _map_fresh(self, now: float) -> bool:
        # The truth is the map; before it arrives the robot waits rather than explore blind.
        return self.truth is not None and now - self.map_stamp <= self.params.map_stale

    def _own_frame(self, snap: Snapshot) -> list[tuple[camera.Measurement, Colour]]:
        return []

    def _holding_events(self, snap: Snapshot, actions: list[Action]) -> None:
        super()._holding_events(snap, actions)
        if self.truth is not None and self.holding is not None:
            exact = held_cluster(self.truth, self.ctx.robot)
            if exact is not None:
                self.held_cluster = exact

    def step(self, snap: Snapshot) -> list[Action]:
        actions: list[Action] = []
        if not self._warned:
            self._warned = True
            actions.append(Log(GROUND_TRUTH_WARNING, logging.WARNING))
        if self.truth is None and not any(isinstance(m, SimTruth) for m in snap.extras.get("truth", {}).values()):
            return actions  # nothing is known without the truth: wait for it
        return actions + super().step(snap)

    def _start_explore(self, snap: Snapshot, actions: list[Action], why: str) -> None:
        # Nothing is hidden from the oracle: instead of exploring, wait at home for a respawn or
        # a better rate (re-decided every replan period).
        pose = snap.pose
        assert pose is not None
        self.option = None
        self._go(State.EXPLORE, f"{why}: waiting", actions)
        if self.goal is None and pose.x > -2.8:
            self._send(snap, "EXPLORE", -2.8, max(-2.0, min(2.0, pose.y)), actions, tolerance=0.3, expected=20.0)


STRATEGY = OracleStrategy
