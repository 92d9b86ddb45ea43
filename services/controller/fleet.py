"""The `fleet` strategy: robots that share one world model, claim what they chase, plan by value
per round-trip time (swaps included), approach on fresh detections and explore systematically.

`FleetStrategy` holds only the decisions; what the robot knows (items, grants, peers, freshness,
the refinement of the target's estimate) is its `Belief` (services.controller.belief): the shared
world model's map for `fleet`, the simulator's ground truth for `oracle` (services.controller.
oracle), the same state machine on both. Its kinds and tuning numbers are in fleet_types.

States: DECIDE picks the best option (fleet_plan) and asks for its items; CLAIM waits until the
belief grants them to this robot (claims are exclusive); APPROACH drives to the item to pick up
or swap for, its estimate refined by the belief (own detections, camera offset included) and the
goal re-sent when the estimate moves, or looks at a predicted respawn's whole cluster; SEARCH
sweeps the spot and looks again after a missed pickup; HOME drives to this robot's own drop lane;
EXPLORE drives to the viewpoint with the most stale item-bearing floor in view (while no blue is
known, one robot does so carrying a cheap item to swap), or, when the belief hides nothing, waits
near home. Any holding change (pickup, swap, delivery) re-plans once the map shows it. While
holding, every goal carries keep-out discs around the cheaper items the arena would swap in.
While the map is stale the robot plans on the belief's local model and claims nothing.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import ClassVar

import numpy as np
from pydantic import BaseModel

from bus_schema.messages import ITEM_VALUES, Colour, NavState
from services.controller import fleet_plan as fp
from services.controller.belief import Belief, Claims, Frame, SharedMapBelief
from services.controller.fleet_drive import Driver
from services.controller.fleet_plan import HOME_GOAL_X, Explorer, Option, OptionKind
from services.controller.fleet_rules import first_prospector, further_look, look_again, stale_share, sweep_points
from services.controller.fleet_types import TOP, FleetParams, Goal, GoalKind, Purpose, State, Target, Task
from services.controller.strategy import Action, Log, Snapshot, Strategy, StrategyContext, Transition
from services.mapping.fusion import Coverage, membership_centre


class FleetStrategy(Strategy):
    """The fleet's decisions on a belief (the shared map unless another is given)."""

    name = "fleet"
    belief_type: ClassVar[type[Belief]] = SharedMapBelief
    extra_inputs: ClassVar[dict[str, tuple[str, type[BaseModel]]]] = dict(SharedMapBelief.inputs)

    def __init__(
        self, ctx: StrategyContext, params: FleetParams | None = None, *, explorer: Explorer | None = None,
        belief: Belief | None = None,
    ) -> None:  # fmt: skip
        super().__init__(ctx)
        self.params = params or ctx.tuned(FleetParams)
        self.belief = belief or self.belief_type(ctx.robot, self.params, focal_length=ctx.focal_length)
        self._state = State.WAIT
        cells = Coverage().centres()
        self.cells_n = len(cells[0])
        # Where the dearest colour's clusters can lie, as a 0/1 weight per coverage cell.
        self.top_zone = fp.colour_focus(cells[0], TOP, outside=0.0) * (np.abs(cells[1]) <= fp.ITEM_ZONE)
        self.cells_x = cells[0]
        self.explorer = explorer or Explorer(*cells)
        self.drive = Driver(ctx, self.params, self.belief)
        self.option: Option | None = None
        self.leg = 0
        self.target: Target | None = None
        self.want: list[int] = []
        self.claimed: list[int] = []
        self.holding: Colour | None = None
        self.held_cluster: tuple[float, float] | None = None
        self.rate = self.params.initial_rate  # going rate [points/s], the best cycle rate of the last free decision
        self.excluded: dict[int, float] = {}  # item id -> until [s]
        self.claim_since = 0.0
        self.event_at: float | None = None  # newest holding change, until the map shows it [s]
        self.prospect_since: float | None = None  # prospecting for the dearest colour since [s]
        self.last_replan = -math.inf
        self.lane_y: float | None = None
        self.warned = False
        self.decisions = 0
        self._handlers: dict[State, Callable[[Snapshot, Frame, list[Action]], None]] = {
            State.DECIDE: lambda snap, _, actions: self._decide(snap, actions),
            State.CLAIM: lambda snap, _, actions: self._claim(snap, actions),
            State.APPROACH: self._approach,
            State.SEARCH: self._search,
            State.HOME: lambda snap, _, actions: self._home(snap, actions),
            State.EXPLORE: lambda snap, _, actions: self._explore(snap, actions),
        }  # PARKED and WAIT do nothing

    @property
    def state(self) -> str:
        return self._state.value

    # --- helpers -------------------------------------------------------------------------------

    def _go(self, new: State, reason: str, actions: list[Action]) -> None:
        if new is not self._state:
            actions.append(Transition(self._state.value, new.value, reason[:256]))
        self._state = new

    @property
    def goal(self) -> Goal | None:
        return self.drive.goal

    def _skip(self) -> int:
        return self.target.item_id if self.target is not None else -1

    def _send(
        self, snap: Snapshot, kind: GoalKind, x: float, y: float, actions: list[Action], *, yaw: float | None = None,
        tolerance: float | None = None, expected: float | None = None,
    ) -> None:  # fmt: skip
        self.drive.send(snap.now, kind, x, y, actions, holding=self.holding, skip=self._skip(), yaw=yaw, tolerance=tolerance,
                        expected=expected)  # fmt: skip

    def _remaining(self, now: float) -> float:
        return self.ctx.return_time - now

    # --- the step ------------------------------------------------------------------------------

    def step(self, snap: Snapshot) -> list[Action]:
        actions: list[Action] = []
        b = self.belief
        if b.warning is not None and not self.warned:
            self.warned = True
            actions.append(Log(b.warning, logging.WARNING))
        if not b.ready(snap):
            return actions
        b.ingest(snap, Claims(self.want, self.claimed, self.claim_since if self._state is State.CLAIM else None))
        frame = b.own_frame(snap)
        if snap.pose is None:
            if self._state is State.WAIT:
                return actions
        elif self._state is State.WAIT:
            self._go(State.DECIDE, "pose known", actions)
        self._holding_events(snap, actions)
        self._goal_events(snap, actions)
        if snap.pose is not None:
            handler = self._handlers.get(self._state)
            if handler is not None:
                handler(snap, frame, actions)
            self.drive.check_keep_out(snap.now, self.holding, self._skip(), actions)
        self._publish_state(snap, actions)
        return actions

    # --- events --------------------------------------------------------------------------------

    def _holding_events(self, snap: Snapshot, actions: list[Action]) -> None:
        self._holding_change(snap, actions)
        if self.holding is not None:
            exact = self.belief.exact_held_cluster()
            if exact is not None:
                self.held_cluster = exact

    def _holding_change(self, snap: Snapshot, actions: list[Action]) -> None:
        colour = self.belief.holder_colour(snap)
        if snap.holding is False:
            colour = None
        if colour == self.holding:
            return
        before, self.holding = self.holding, colour
        self.event_at = snap.now
        pose = snap.pose
        x, y = (pose.x, pose.y) if pose else (0.0, 0.0)
        self.belief.on_holding(snap.now, x, y, before, colour)
        if before is None and colour is not None:
            t = self.target
            if t is not None and t.colour == colour:
                item = self.belief.find(t.item_id)
                self.held_cluster = item.cluster if item is not None else None
            else:
                self.held_cluster = membership_centre(colour, x, y)
            planned = t is not None and t.purpose is Purpose.PICKUP and t.colour == colour
            actions.append(Log(f"picked up {colour.value} at ({x:.2f}, {y:.2f}){'' if planned else ' (unplanned)'}"))
            if planned and self.option is not None and self.option.kind == OptionKind.UPGRADE:
                self._next_leg(snap, actions, "picked up the upgrade's cheap item")
            else:
                self._replan(snap, actions, f"holding {colour.value}")
        elif before is not None and colour is not None:
            t = self.target
            planned = t is not None and t.purpose is Purpose.SWAP and t.colour == colour
            actions.append(
                Log(f"swapped {before.value} for {colour.value} at ({x:.2f}, {y:.2f}){'' if planned else ' (unplanned)'}")
            )
            self._replan(snap, actions, f"swapped for {colour.value}")
        elif before is not None and colour is None:
            actions.append(Log(f"delivered {before.value}"))
            self.held_cluster = None
            self.prospect_since = None
            self._replan(snap, actions, f"delivered {before.value}")

    def _goal_events(self, snap: Snapshot, actions: list[Action]) -> None:
        ended = self.drive.ended(snap.now, snap.events, actions)
        if ended is not None:
            self._on_goal_end(snap, *ended, actions)

    def _on_goal_end(self, snap: Snapshot, g: Goal, state: NavState, actions: list[Action]) -> None:
        ok = state is NavState.SUCCEEDED
        if self._state is State.APPROACH and g.kind is GoalKind.ITEM:
            if ok:
                if self.target is not None:
                    self.target.arrived_at = snap.now
            else:
                self._fail_target(snap, actions, f"item goal {state.value}")
        elif self._state is State.SEARCH and self.target is not None:
            self.target.arrived_at = snap.now
        elif self._state is State.HOME:
            if self.holding is not None:
                # Not delivered yet (still outside the zone?): drive deeper in.
                self._send_home(snap, self.params.home_deeper_again, actions)
        elif self._state is State.EXPLORE:
            self._go(State.DECIDE, f"explore goal {state.value.lower()}", actions)

    # --- deciding ------------------------------------------------------------------------------

    def _replan(self, snap: Snapshot, actions: list[Action], why: str) -> None:
        self.option = None
        self.target = None
        self.want, self.claimed = [], []
        self._go(State.DECIDE, why, actions)

    def _best(self, snap: Snapshot) -> Option | None:
        pose = snap.pose
        assert pose is not None
        items = self.belief.plannable(snap.now, self.excluded)
        remaining = self._remaining(snap.now)
        p = self.params.plan
        if self.holding is None:
            opts = fp.options_free((pose.x, pose.y), items, remaining, p, upgrades=True)
            if opts:
                self.rate = max(self.params.min_going_rate, opts[0].score)
            return opts[0] if opts and opts[0].score >= p.min_rate else None
        value = ITEM_VALUES[self.holding]
        opts = fp.options_holding(
            (pose.x, pose.y), value, self.holding, self.held_cluster, items, remaining=remaining, rate=self.rate, p=p
        )
        return opts[0] if opts else None

    def _decide(self, snap: Snapshot, actions: list[Action]) -> None:
        pose = snap.pose
        assert pose is not None
        b, p = self.belief, self.params
        if self._remaining(snap.now) <= 0 and self.holding is None:
            self.drive.cancel(actions)
            self._go(State.PARKED, "mission time is up", actions)
            return
        if self.event_at is not None:
            waited = snap.now - self.event_at
            if b.fresh(snap.now) and b.map_stamp < self.event_at + p.event_map_lag and waited < p.event_map_wait:
                return  # the map does not show the pickup / swap / delivery yet
            self.event_at = None
        self.decisions += 1
        self.last_replan = snap.now
        if self.holding is not None and self._prospecting(snap.now):
            self._start_explore(snap, actions, f"holding {self.holding.value}: looking for {TOP.value}")
            return
        if self.holding is None:
            self.prospect_since = None
        best: Option | None = None
        if self.holding is None and self._may_prospect(snap):
            best = self._prospect_pickup(snap)
            if best is not None:
                self.prospect_since = snap.now
        if best is None:
            best = self._best(snap)
        if best is None:
            if self.holding is not None:
                self._start_home(snap, actions, "holding; no better option")
            else:
                self._start_explore(snap, actions, "no item worth fetching known")
            return
        self.option, self.leg = best, 0
        if best.kind == OptionKind.HOME:
            self._start_home(snap, actions, f"holding; home is best ({best.score:.2f})")
            return
        self.want = list(best.ids)
        if b.fresh(snap.now):
            self.claim_since = snap.now
            self._go(State.CLAIM, f"{best.kind} {best.ids} worth {best.reward:.1f} in {best.duration:.0f} s", actions)
            self._claim(snap, actions)
        else:
            self._start_leg(snap, actions, f"{best.kind} {best.ids} (local map)")

    def _claim(self, snap: Snapshot, actions: list[Action]) -> None:
        b = self.belief
        if not b.fresh(snap.now):
            self._start_leg(snap, actions, "shared map lost: going on alone")
            return
        owners = [b.granted.get(i) for i in self.want]
        if any(o is not None and o != self.ctx.robot for o in owners):
            self.want = []
            self._go(State.DECIDE, "claimed by another robot", actions)
            return
        if all(o == self.ctx.robot for o in owners):
            self.claimed = list(self.want)
            self._start_leg(snap, actions, f"granted {self.want}")
            return
        if any(b.find(i) is None for i in self.want) or snap.now - self.claim_since > self.params.claim_timeout:
            self.want = []
            self._go(State.DECIDE, "claim not granted", actions)

    def _start_leg(self, snap: Snapshot, actions: list[Action], why: str) -> None:
        opt, b = self.option, self.belief
        if opt is None:
            self._go(State.DECIDE, "no option", actions)
            return
        ids = opt.ids
        if self.leg >= len(ids):
            self._start_home(snap, actions, why)
            return
        item_id = ids[self.leg]
        item = b.find(item_id) if b.fresh(snap.now) else None
        if item is None:
            item = b.local_item(item_id)
            if item is None:
                self._replan(snap, actions, f"item {item_id} vanished")
                return
        purpose = Purpose.SWAP if self.holding is not None else Purpose.PICKUP
        s = max(item.sigma, self.params.target_sigma_min)
        self.target = Target(item.item_id, item.colour, item.x, item.y, np.eye(2) * s * s, purpose, item.predicted,
                             search_left=self.params.search_tries, looks_left=self.params.respawn_looks - 1)  # fmt: skip
        self._go(State.APPROACH, f"{purpose.value} {item.colour.value} #{item.item_id}: {why}", actions)
        self._send_item_goal(snap, actions)

    def _next_leg(self, snap: Snapshot, actions: list[Action], why: str) -> None:
        self.leg += 1
        if self.option is not None and self.leg < len(self.option.ids):
            self.claimed = [i for i in self.claimed if i in self.option.ids[self.leg :]]
            self.want = list(self.option.ids[self.leg :])
            self._start_leg(snap, actions, why)
        else:
            self._start_home(snap, actions, why)

    def _send_item_goal(self, snap: Snapshot, actions: list[Action]) -> None:
        t = self.target
        pose = snap.pose
        if t is None or pose is None:
            return
        p = self.params
        d = math.hypot(t.x - pose.x, t.y - pose.y)
        expected = p.plan.start_cost + d * p.plan.detour / p.plan.speed
        if t.predicted:
            vx, vy = fp.predicted_viewpoint(t.x, t.y, pose.x, pose.y, p.view_distance)
            self._send(snap, GoalKind.ITEM, vx, vy, actions, yaw=math.atan2(t.y - vy, t.x - vx), tolerance=p.look_tolerance,
                       expected=expected)  # fmt: skip
            return
        self._send(snap, GoalKind.ITEM, t.x, t.y, actions, tolerance=p.item_tolerance, expected=expected)

    # --- approaching ---------------------------------------------------------------------------

    def _approach(self, snap: Snapshot, frame: Frame, actions: list[Action]) -> None:
        t, b, p = self.target, self.belief, self.params
        pose = snap.pose
        assert pose is not None
        if t is None:
            self._go(State.DECIDE, "no target", actions)
            return
        if b.fresh(snap.now) and b.find(t.item_id) is None and snap.now - t.own_seen > p.own_seen_hold:
            heir = b.heir(t)
            if heir is None:
                self._replan(snap, actions, f"target #{t.item_id} is gone from the map")
                return
            # Re-identified (tracks merged, or a respawn confirmed under a new id): follow it.
            actions.append(Log(f"target #{t.item_id} continues as #{heir.item_id}"))
            self.want = [heir.item_id if i == t.item_id else i for i in self.want]
            self.claimed = [i for i in self.claimed if i != t.item_id]
            if self.option is not None:
                ids = tuple(heir.item_id if i == t.item_id else i for i in self.option.ids)
                self.option = Option(self.option.kind, ids, self.option.reward, self.option.duration, self.option.score)
            t.item_id = heir.item_id
            if b.granted.get(heir.item_id) == self.ctx.robot:
                self.claimed.append(heir.item_id)
        if b.fresh(snap.now) and b.granted.get(t.item_id) not in (None, self.ctx.robot):
            self._replan(snap, actions, f"target #{t.item_id} granted to another robot")
            return
        was_predicted = t.predicted
        if b.refine(t, frame, snap.now):
            g = self.goal
            far = g is None or math.hypot(g.goal.x - t.x, g.goal.y - t.y) > p.resend_distance
            if (was_predicted and not t.predicted) or (far and (g is None or snap.now - g.sent_at >= p.resend_period)):
                self._send_item_goal(snap, actions)
                t.arrived_at = None
        grace = p.arrive_grace * (p.predicted_grace_factor if t.predicted else 1.0)
        if t.arrived_at is not None and snap.now - t.arrived_at >= grace:
            t.arrived_at = None
            if t.predicted:
                if t.looks_left > 0:
                    # Two items of one colour in line merge into one blob the detector may drop:
                    # look again from further round the cluster.
                    t.looks_left -= 1
                    vx, vy, yaw = further_look(t.x, t.y, pose.x, pose.y, left=t.looks_left, p=p)
                    actions.append(Log(f"predicted respawn #{t.item_id} not in view: looking from ({vx:.2f}, {vy:.2f})"))
                    self._send(snap, GoalKind.ITEM, vx, vy, actions, yaw=yaw, tolerance=p.look_tolerance,
                               expected=p.look_expected)  # fmt: skip
                    return
                self._fail_target(snap, actions, "predicted respawn not found")
                return
            self._start_search(snap, actions)
            return
        if snap.now - self.last_replan >= p.replan_period * 2 and self.holding is None and self.option:
            self.last_replan = snap.now
            best = self._best(snap)
            if best is not None and best.ids != self.option.ids and best.score > self.option.score * p.switch_gain:
                self.drive.cancel(actions)
                self._replan(snap, actions, f"better option {best.kind} {best.ids} ({best.score:.2f} > {self.option.score:.2f})")

    def _fail_target(self, snap: Snapshot, actions: list[Action], why: str) -> None:
        if self.target is not None:
            self.excluded[self.target.item_id] = snap.now + self.params.exclude_time
        self._replan(snap, actions, why)

    def _start_search(self, snap: Snapshot, actions: list[Action]) -> None:
        """A missed pickup: first sweep the spot, then back off and look at it again; after
        `search_tries` looks, give the item up for a while (fleet_rules)."""
        t, pose, p = self.target, snap.pose, self.params
        assert t is not None and pose is not None
        if t.sweep is None:
            t.sweep = sweep_points(t.x, t.y, pose.yaw, p.sweep_step)
        t.arrived_at = None
        if t.sweep:
            sx, sy = t.sweep.pop(0)
            why = f"missed #{t.item_id} at ({t.x:.2f}, {t.y:.2f}) from ({pose.x:.2f}, {pose.y:.2f}): sweeping"
            self._go(State.SEARCH, why, actions)
            self._send(snap, GoalKind.SEARCH, sx, sy, actions, tolerance=p.sweep_tolerance, expected=p.sweep_expected)
            return
        if t.search_left <= 0:
            self._fail_target(snap, actions, f"item #{t.item_id} not found after searching")
            return
        t.search_left -= 1
        bx, by, yaw = look_again(t.x, t.y, pose.yaw, t.search_left, p)
        self._go(State.SEARCH, f"missed #{t.item_id}: looking again", actions)
        self._send(snap, GoalKind.SEARCH, bx, by, actions, yaw=yaw, tolerance=p.search_tolerance, expected=p.search_expected)

    def _search(self, snap: Snapshot, frame: Frame, actions: list[Action]) -> None:
        t = self.target
        if t is None:
            self._go(State.DECIDE, "no target", actions)
            return
        before = t.own_seen
        self.belief.refine(t, frame, snap.now)
        if t.own_seen > before and not t.sweep:
            self._go(State.APPROACH, f"found #{t.item_id} again", actions)
            self._send_item_goal(snap, actions)
            return
        if t.arrived_at is not None and snap.now - t.arrived_at >= self.params.search_wait:
            self._start_search(snap, actions)

    # --- home ---------------------------------------------------------------------------------

    def _start_home(self, snap: Snapshot, actions: list[Action], why: str) -> None:
        pose, p = snap.pose, self.params
        assert pose is not None
        self.target = None
        self.want, self.claimed = [], []
        others = [s.goal_y for s in self.belief.fresh_peers(snap.now) if s.task == Task.HOME and s.goal_y is not None]
        self.lane_y = fp.home_lane(fp.drop_y(pose.x, pose.y, self.held_cluster), others)
        self._go(State.HOME, why, actions)
        expected = p.plan.start_cost + max(0.0, pose.x - HOME_GOAL_X) / p.plan.speed
        self._send(snap, GoalKind.HOME, HOME_GOAL_X, self.lane_y, actions, tolerance=p.home_tolerance, expected=expected)

    def _send_home(self, snap: Snapshot, deeper: float, actions: list[Action]) -> None:
        p = self.params
        self._send(snap, GoalKind.HOME, HOME_GOAL_X - deeper, self.lane_y or 0.0, actions, tolerance=p.home_tolerance,
                   expected=p.home_expected)  # fmt: skip

    def _home(self, snap: Snapshot, actions: list[Action]) -> None:
        if self.holding is None:
            self._go(State.DECIDE, "nothing to deliver", actions)
            return
        if self.goal is None:
            self._send_home(snap, self.params.home_deeper, actions)

    # --- exploring -----------------------------------------------------------------------------

    def _start_explore(self, snap: Snapshot, actions: list[Action], why: str) -> None:
        pose, p = snap.pose, self.params
        assert pose is not None
        self.option = None
        if self.belief.complete:
            # Nothing is hidden: instead of exploring, wait near home for a respawn or a better
            # rate (re-decided every replan period).
            self._go(State.EXPLORE, f"{why}: waiting", actions)
            if self.goal is None and pose.x > p.wait_x:
                y = max(-p.wait_y_limit, min(p.wait_y_limit, pose.y))
                self._send(snap, GoalKind.EXPLORE, p.wait_x, y, actions, tolerance=p.wait_tolerance, expected=p.wait_expected)
            return
        ages = self.belief.coverage_ages(self.cells_n)
        if ages is None:
            ages = np.full(self.cells_n, p.unseen_age)
        others = [
            (s.goal_x, s.goal_y) for s in self.belief.fresh_peers(snap.now)
            if s.task == Task.EXPLORE and s.goal_x is not None and s.goal_y is not None
        ]  # fmt: skip
        focus = fp.colour_focus(self.cells_x, TOP) if self.holding is not None else None
        vp = self.explorer.choose((pose.x, pose.y, pose.yaw), ages, others, p.plan, focus=focus)
        vp_x, vp_y, yaw = p.fallback_viewpoint if vp is None else (vp.x, vp.y, vp.yaw)
        self._go(State.EXPLORE, f"{why}: viewpoint ({vp_x:.1f}, {vp_y:.1f}) yaw {yaw:.2f}", actions)
        d = math.hypot(vp_x - pose.x, vp_y - pose.y)
        self._send(snap, GoalKind.EXPLORE, vp_x, vp_y, actions, yaw=yaw, tolerance=p.explore_tolerance,
                   expected=p.plan.start_cost + d / p.plan.speed)  # fmt: skip

    def _explore(self, snap: Snapshot, actions: list[Action]) -> None:
        if snap.now - self.last_replan < self.params.replan_period:
            return
        self.last_replan = snap.now
        if self.holding is not None:
            if not self._prospecting(snap.now):
                self.drive.cancel(actions)
                self._go(State.DECIDE, f"done looking for {TOP.value}", actions)
                self._decide(snap, actions)
            return
        best = self._best(snap)
        if best is not None:
            self.drive.cancel(actions)
            self._go(State.DECIDE, "an item worth fetching is known", actions)
            self._decide(snap, actions)

    # --- prospecting for the dearest colour ----------------------------------------------------

    def _may_prospect(self, snap: Snapshot) -> bool:
        """Something may be hidden, nothing of the dearest colour known, time enough left, and
        this robot is the one to go (fleet_rules.first_prospector)."""
        b = self.belief
        if b.complete or b.top_known() or self._remaining(snap.now) < self.params.prospect_min_remaining:
            return False
        return first_prospector(self.ctx.robot, b.fresh_peers(snap.now))

    def _prospect_pickup(self, snap: Snapshot) -> Option | None:
        """The best-rate pickup of a cheaper item, to carry while looking for the dearest colour."""
        pose = snap.pose
        assert pose is not None
        items = [i for i in self.belief.plannable(snap.now, self.excluded) if i.colour is not TOP and not i.predicted]
        opts = fp.options_free((pose.x, pose.y), items, self._remaining(snap.now), self.params.plan, upgrades=False)
        if not opts:
            return None
        o = opts[0]
        return Option(OptionKind.PROSPECT, o.ids, o.reward, o.duration, o.score)

    def _prospecting(self, now: float) -> bool:
        """Still carrying a cheap item around to swap for the dearest colour once one is seen."""
        since, p = self.prospect_since, self.params
        if since is None or self.holding is None or self.holding is TOP or self.belief.top_known():
            return False
        if now - since > p.prospect_limit or self._remaining(now) < p.prospect_min_remaining / 2:
            return False
        ages = self.belief.coverage_ages(self.cells_n)
        seen = ages is not None and stale_share(self.top_zone, ages, p.prospect_stale_age) < p.prospect_done
        return not (seen and now - since > p.prospect_min_time)

    # --- publishing ----------------------------------------------------------------------------

    def _task(self, now: float) -> str:
        if self.prospect_since is not None and (self.holding is None or self._prospecting(now)):
            return Task.PROSPECT.value
        match self._state:
            case State.APPROACH:
                return self.target.purpose.upper() if self.target else Task.APPROACH.value
            case State.HOME | State.EXPLORE | State.SEARCH | State.CLAIM:
                return Task(self._state.value).value
        return self._state.value

    def _publish_state(self, snap: Snapshot, actions: list[Action]) -> None:
        # Only ids the belief granted to this robot are published as claimed.
        b = self.belief
        claimed = [i for i in self.claimed if b.granted.get(i) == self.ctx.robot] if b.fresh(snap.now) else []
        lane = self.lane_y if self._state is State.HOME else None
        self.drive.publish(snap.now, actions, want=self.want, claimed=claimed, task=self._task(snap.now), holding=self.holding,
                           lane_y=lane)  # fmt: skip


STRATEGY = FleetStrategy
