"""The `oracle` strategy: the fleet's planner with perfect perception. IT READS GROUND TRUTH.

!!! BENCHMARKS ONLY !!! This strategy subscribes to `sim/truth` (every item's true position and
cluster, every robot's true pose and held item), which DESIGN section 4 forbids to robot logic.
It exists so that `auro bench mission --strategy seed,fleet,oracle` can express a strategy's
score as a fraction of what robots with perfect knowledge achieve on the same seeds; it is never a
product strategy, and the controller logs a WARNING when it is loaded.

What it is: `FleetStrategy` (options by value per round-trip time, upgrades through the swap rule
with their cluster bonus, keep-outs around cheaper items while holding, per-robot home lanes),
the same state machine with no override, on a `TruthBelief` instead of the shared-map belief
(services.controller.belief): ground truth in place of the shared world model and its own camera:

- the item map is the truth: every free item, exact position, exact respawn cluster centre, never
  a predicted respawn, never a missed or ghost item, nothing to explore for;
- the held item's cluster is known exactly, so every upgrade's bonus is computed on the truth;
- claims need no world model: each oracle robot resolves them from the robots' own FleetState
  messages by one deterministic rule (`resolve_claims`), so two robots never chase one item for
  longer than a claim round trip;
- the belief is complete (nothing is hidden), so the strategy never explores nor prospects: an
  idle oracle robot waits near home for a respawn or a better rate.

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
from bus_schema.messages import FleetState, MissionInfo, SimTruth
from services.controller.belief import COMMON_INPUTS, Belief, Claims, Frame, Inputs
from services.controller.fleet import FleetStrategy
from services.controller.fleet_plan import Explorer, ItemView
from services.controller.fleet_types import FleetParams
from services.controller.strategy import Snapshot, StrategyContext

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


# --- the belief and the strategy -------------------------------------------------------------------


class TruthBelief(Belief):
    """The simulator's ground truth as a fleet robot's belief (benchmarks only; see the module
    docstring): the truth's free items with exact clusters, grants by `resolve_claims`, no camera."""

    inputs: ClassVar[Inputs] = {
        **COMMON_INPUTS,
        "truth": (keys.SIM_TRUTH, SimTruth),
        "mission": (keys.SIM_MISSION, MissionInfo),
    }
    complete: ClassVar[bool] = True
    warning: ClassVar[str | None] = GROUND_TRUTH_WARNING

    def __init__(self, robot: str, params: FleetParams, *, focal_length: float, oracle: OracleParams | None = None) -> None:
        super().__init__(robot, params, focal_length=focal_length)
        self.oracle = oracle or OracleParams()
        self.truth: SimTruth | None = None
        log.warning(GROUND_TRUTH_WARNING)

    def ready(self, snap: Snapshot) -> bool:
        # Nothing is known without the truth: wait for it.
        return self.truth is not None or any(isinstance(m, SimTruth) for m in snap.extras.get("truth", {}).values())

    def _ingest_map(self, snap: Snapshot) -> None:
        for msg in snap.extras.get("truth", {}).values():
            if isinstance(msg, SimTruth) and (self.truth is None or msg.stamp >= self.truth.stamp):
                self.truth = msg
        truth = self.truth
        if truth is not None and truth.stamp > self.map_stamp:
            self.map_stamp = truth.stamp
            self.items = truth_items(truth)

    def _ingest_claims(self, snap: Snapshot, claims: Claims) -> None:
        if self.truth is None:
            return
        since = claims.claiming_since
        settled = since is not None and snap.now - since >= self.oracle.claim_settle
        self.granted = resolve_claims(
            self.robot, claims.want, claims.claimed, self.peers, now=snap.now, settled=settled, params=self.oracle
        )

    def fresh(self, now: float) -> bool:
        # The truth is the map; before it arrives nothing is fresh.
        return self.truth is not None and super().fresh(now)

    def own_frame(self, snap: Snapshot) -> Frame:
        return []  # the truth replaces this robot's own camera

    def exact_held_cluster(self) -> tuple[float, float] | None:
        return held_cluster(self.truth, self.robot) if self.truth is not None else None


class OracleStrategy(FleetStrategy):
    """The fleet strategy on the truth belief (benchmarks only; see the module docstring)."""

    name = "oracle"
    belief_type: ClassVar[type[Belief]] = TruthBelief
    extra_inputs: ClassVar[dict[str, tuple[str, type[BaseModel]]]] = dict(TruthBelief.inputs)

    def __init__(
        self, ctx: StrategyContext, params: FleetParams | None = None, *, oracle: OracleParams | None = None,
        explorer: Explorer | None = None,
    ) -> None:  # fmt: skip
        p = params or ctx.tuned(FleetParams)  # the fleet strategy's, from the same `controller.fleet` group
        belief = TruthBelief(ctx.robot, p, focal_length=ctx.focal_length, oracle=oracle or ctx.tuned(OracleParams))
        super().__init__(ctx, p, explorer=explorer, belief=belief)


STRATEGY = OracleStrategy
