"""The oracle strategy without a bus: claim resolution between oracle robots, the truth as the
planner's item map (exact clusters), and its state machine on hand-made ground truth: it waits
for the truth, claims before chasing, chases an exact item, plans upgrades through the swap rule,
yields contested items by rank and parks at the return time."""

from __future__ import annotations

from collections.abc import Sequence

import pytest
from pydantic import BaseModel

from bus_schema import world
from bus_schema.messages import (
    ClusterTruth,
    Colour,
    FleetState,
    ItemHolder,
    ItemHolders,
    ItemTruth,
    MissionInfo,
    RobotPose,
    RobotTruth,
    SimTruth,
)
from services.controller.fleet import FleetStrategy
from services.controller.fleet_plan import Explorer, OptionKind
from services.controller.oracle import OracleParams, OracleStrategy, TruthBelief, held_cluster, resolve_claims, truth_items
from services.controller.strategy import Action, Event, Log, Publish, SendGoal, Snapshot, StrategyContext, load_strategy
from services.mapping.fusion import Coverage

VALUE = {Colour.RED: 5, Colour.GREEN: 10, Colour.BLUE: 15}
PARAMS = OracleParams()
CLUSTERS = [
    ClusterTruth(index=0, colour=Colour.RED, x=-2.0, y=0.0),
    ClusterTruth(index=1, colour=Colour.GREEN, x=0.0, y=-2.0),
    ClusterTruth(index=2, colour=Colour.BLUE, x=2.0, y=0.0),
]


@pytest.fixture(scope="module")
def explorer() -> Explorer:
    return Explorer(*Coverage().centres())


def fleet_state(robot: str, stamp: float, want: Sequence[int] = (), claimed: Sequence[int] = ()) -> FleetState:
    return FleetState(stamp=stamp, robot_id=robot, want=list(want), claimed=list(claimed), task="CLAIM")


def item(i: int, colour: Colour, x: float, y: float, cluster: int = 0, held_by: str | None = None) -> ItemTruth:
    return ItemTruth(item_id=i, colour=colour, value=VALUE[colour], x=x, y=y, cluster=cluster, held_by=held_by)


def robot(n: int, x: float, y: float, holding: int | None = None) -> RobotTruth:
    return RobotTruth(robot_id=f"robot{n}", x=x, y=y, yaw=0.0, holding=holding)


class TestClaims:
    def test_an_uncontested_want_is_granted_once_settled(self) -> None:
        """Nobody else wants item 3: it becomes this robot's after the settle time, not before."""
        assert resolve_claims("robot1", [3], [], {}, now=1.0, settled=False, params=PARAMS) == {}
        assert resolve_claims("robot1", [3], [], {}, now=1.0, settled=True, params=PARAMS) == {3: "robot1"}

    def test_a_claim_beats_a_want_and_ids_break_ties(self) -> None:
        """robot2's claim beats robot1's want; between two wants the lower id wins."""
        peers = {"robot2": fleet_state("robot2", 1.0, want=[3], claimed=[3])}
        assert resolve_claims("robot1", [3], [], peers, now=1.0, settled=True, params=PARAMS) == {3: "robot2"}
        peers = {"robot2": fleet_state("robot2", 1.0, want=[3])}
        assert resolve_claims("robot1", [3], [], peers, now=1.0, settled=True, params=PARAMS) == {3: "robot1"}
        assert resolve_claims("robot3", [3], [], peers, now=1.0, settled=True, params=PARAMS) == {3: "robot2"}

    def test_two_claims_of_one_item_go_to_the_lower_id(self) -> None:
        """Claims made in the same instant: both robots compute robot1 as the owner."""
        one = resolve_claims(
            "robot1", [4], [4], {"robot2": fleet_state("robot2", 2.0, [4], [4])}, now=2.0, settled=True, params=PARAMS
        )
        two = resolve_claims(
            "robot2", [4], [4], {"robot1": fleet_state("robot1", 2.0, [4], [4])}, now=2.0, settled=True, params=PARAMS
        )
        assert one == two == {4: "robot1"}

    def test_stale_peers_hold_nothing(self) -> None:
        """A robot silent for longer than peer_stale (crashed, restarting) keeps no claims."""
        peers = {"robot2": fleet_state("robot2", 1.0, [5], [5])}
        assert resolve_claims("robot1", [5], [], peers, now=1.0 + PARAMS.peer_stale + 0.1, settled=True, params=PARAMS) == {
            5: "robot1"
        }


class TestTruthMap:
    def test_free_items_with_exact_cluster_centres(self) -> None:
        """Held items are left out; each item's cluster is its respawn cluster's centre, sigma 0."""
        t = SimTruth(
            stamp=1.0, robots=[robot(1, -3.0, 0.0, holding=2)], score=0, clusters=CLUSTERS,
            items=[item(1, Colour.RED, -2.1, 0.2, cluster=0), item(2, Colour.BLUE, -3.0, 0.0, cluster=1, held_by="robot1")],
        )  # fmt: skip
        (view,) = truth_items(t)
        assert (view.item_id, view.x, view.y, view.cluster, view.sigma, view.predicted) == (1, -2.1, 0.2, (-2.0, 0.0), 0.0, False)
        assert held_cluster(t, "robot1") == (0.0, -2.0)
        assert held_cluster(t, "robot2") is None


class Harness:
    """Drives one OracleStrategy 10 ms per step on ground truth the test controls."""

    def __init__(self, explorer: Explorer, robots: int = 1, me: int = 1) -> None:
        self.me = me
        self.strategy = OracleStrategy(StrategyContext(f"robot{me}", robots=robots, nonce="t"), explorer=explorer)
        self.now = 1.0
        self.pose = (-3.4, 0.0)
        self.items: list[ItemTruth] = []
        self.holding: int | None = None
        self.peers: dict[str, FleetState] = {}
        self.truth_on = True
        self.last: list[Action] = []

    def step(self, *events: Event) -> list[Action]:
        self.now = round(self.now + 0.01, 6)
        x, y = self.pose
        held = next((i for i in self.items if i.item_id == self.holding), None)
        truth = SimTruth(
            stamp=self.now, robots=[robot(self.me, x, y, holding=self.holding)], items=self.items, score=0, clusters=CLUSTERS
        )
        holder = ItemHolder(
            robot_id=f"robot{self.me}", holding_item=held is not None, item_colour=held.colour if held else None,
            item_value=held.value if held else 0,
        )  # fmt: skip
        extras: dict[str, dict[str, BaseModel]] = {
            "mission": {"sim/mission": MissionInfo(stamp=0.0, robots=1, seed=0, duration=300.0, obstacles=True, camera="fast")},
            "holders": {"item_holders": ItemHolders(stamp=self.now, data=[holder])},
            "fleet": {f"{r}/fleet/state": s for r, s in self.peers.items()},
        }
        if self.truth_on:
            extras["truth"] = {"sim/truth": truth}
        pose = RobotPose(stamp=self.now, x=x, y=y, yaw=0.0)
        snap = Snapshot(self.now, pose, None, held is not None, None, events, extras)
        self.last = self.strategy.step(snap)
        return self.last

    def run(self, steps: int) -> list[Action]:
        out: list[Action] = []
        for _ in range(steps):
            out += self.step()
        return out


def item_goals(actions: Sequence[Action]) -> list[SendGoal]:
    return [a for a in actions if isinstance(a, SendGoal) and a.goal.behaviour == "ITEM"]


class TestOracleStrategy:
    def test_is_registered_reads_truth_and_warns(self, explorer: Explorer, caplog: pytest.LogCaptureFixture) -> None:
        """`oracle` loads from the registry, is the fleet planner, declares ground truth and warns loudly."""
        cls = load_strategy("oracle")
        assert cls is OracleStrategy and issubclass(cls, FleetStrategy)
        assert "truth" in cls.extra_inputs and "world" not in cls.extra_inputs
        with caplog.at_level("WARNING"):
            h = Harness(explorer)
        assert "GROUND TRUTH" in caplog.text
        assert any(isinstance(a, Log) and "GROUND TRUTH" in a.message for a in h.step())

    def test_is_the_fleet_strategy_on_the_truth_belief(self, explorer: Explorer) -> None:
        """No method of the fleet strategy is overridden: only its belief differs."""
        overrides = [n for n, v in vars(OracleStrategy).items() if callable(v) and not isinstance(v, type) and n != "__init__"]
        assert overrides == []
        assert isinstance(Harness(explorer).strategy.belief, TruthBelief)
        assert OracleStrategy.extra_inputs == TruthBelief.inputs

    def test_waits_for_the_truth(self, explorer: Explorer) -> None:
        """Without ground truth it sends nothing at all (no blind exploring)."""
        h = Harness(explorer)
        h.truth_on = False
        assert not [a for a in h.run(50) if isinstance(a, SendGoal)]
        assert h.strategy.state == "WAIT"

    def test_claims_then_drives_to_the_exact_item(self, explorer: Explorer) -> None:
        """It wants the item, takes it after the settle time, and aims at its true position."""
        h = Harness(explorer)
        h.items = [item(1, Colour.GREEN, -2.1, 0.4, cluster=1)]
        first = h.step()
        assert not item_goals(first) and h.strategy.state == "CLAIM"
        published = [a.message for a in first if isinstance(a, Publish) and isinstance(a.message, FleetState)]
        assert published and published[-1].want == [1]
        acts = h.run(int(PARAMS.claim_settle / 0.01) + 2)
        (goal,) = item_goals(acts)
        assert (goal.goal.x, goal.goal.y) == pytest.approx((-2.1, 0.4)) and goal.goal.xy_tolerance <= 0.06
        assert h.strategy.state == "APPROACH"

    def test_plans_an_upgrade_through_a_swap(self, explorer: Explorer) -> None:
        """A cheap red beside the route to a blue: pick the red, swap it for the blue, whose
        respawn cluster becomes the red's near home (the bonus the old greedy oracle never saw)."""
        h = Harness(explorer)
        h.pose = (-3.2, 0.0)
        h.items = [item(1, Colour.RED, -2.0, 0.0, cluster=0), item(2, Colour.BLUE, 2.0, 0.3, cluster=2)]
        h.run(int(PARAMS.claim_settle / 0.01) + 3)
        option = h.strategy.option
        assert option is not None and option.kind is OptionKind.UPGRADE and option.ids == (1, 2)
        # Holding the red (cluster 0): the held cluster comes from the truth.
        h.holding = 1
        h.items = [item(1, Colour.RED, -2.0, 0.0, cluster=0, held_by="robot1"), item(2, Colour.BLUE, 2.0, 0.3, cluster=2)]
        h.pose = (-2.0, 0.0)
        acts = h.run(30)
        assert h.strategy.held_cluster == (-2.0, 0.0)
        assert any(g.goal.x == pytest.approx(2.0) and g.goal.y == pytest.approx(0.3) for g in item_goals(acts))

    def test_yields_an_item_a_peer_claims_and_takes_it_from_a_higher_want(self, explorer: Explorer) -> None:
        """robot2 leaves an item robot1 claims alone, and takes it once robot1 lets go, though robot3 wants it."""
        h = Harness(explorer, robots=3, me=2)
        h.items = [item(1, Colour.GREEN, -2.1, 0.4, cluster=1)]
        h.peers = {"robot1": fleet_state("robot1", h.now, want=[1], claimed=[1])}
        acts = h.run(40)
        assert not item_goals(acts), "chased an item a peer holds a claim on"
        h.peers = {"robot1": fleet_state("robot1", h.now), "robot3": fleet_state("robot3", h.now, want=[1])}
        acts = h.run(150)  # nothing to do meanwhile: it re-decides once a replan period
        assert item_goals(acts) and h.strategy.state == "APPROACH"

    def test_parks_at_the_return_time(self, explorer: Explorer) -> None:
        """Past the return time a robot holding nothing parks."""
        h = Harness(explorer)
        h.strategy.ctx.return_time = 2.0
        h.items = [item(1, Colour.RED, -2.0, 0.0)]
        h.now = 2.5
        h.run(5)
        assert h.strategy.state == "PARKED"
        assert world.in_home_zone(*h.pose)
