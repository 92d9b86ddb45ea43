"""The `fleet` strategy: robots that share one world model, claim what they chase, plan by value
per round-trip time (swaps included), approach on fresh detections and explore systematically.

Inputs beyond the seed's: the fused item map and coverage of `services.world_model`, every
robot's FleetState (claims, goals), item_holders (the held colour), poses of the others, and this
robot's own nav plan (to see whether a held item's goal needs keep-outs it lacks).

States: DECIDE picks the best option (fleet_plan) and asks for its items; CLAIM waits until the
world model grants them to this robot (claims are exclusive); APPROACH drives to the item to pick
up or swap for, its estimate refined by this robot's own detections (camera offset included) and
the goal re-sent when the estimate moves, or looks at a predicted respawn's whole cluster; SEARCH
sweeps the spot and looks again after a missed pickup; HOME drives to this robot's own drop lane;
EXPLORE drives to the viewpoint with the most stale item-bearing floor in view (while no blue is
known, one robot does so carrying a cheap item to swap). Any holding change (pickup, swap,
delivery) re-plans once the shared map shows it. While holding, every goal carries keep-out discs
around the cheaper items the arena would swap in. While the shared map is stale the robot runs a
local model of its own detections and claims nothing.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from enum import StrEnum
from typing import ClassVar

import numpy as np
from pydantic import BaseModel

from bus_schema import keys, world
from bus_schema.messages import (
    ITEM_VALUES,
    Colour,
    FleetState,
    ItemHolders,
    ItemList,
    KeepOut,
    NavGoal,
    NavPlan,
    NavState,
    RobotPose,
    WorldCoverage,
    WorldItems,
)
from services.controller.fleet_plan import (
    HOME_GOAL_X,
    ITEM_ZONE,
    Explorer,
    ItemView,
    Option,
    PlanParams,
    colour_focus,
    drop_y,
    home_lane,
    options_free,
    options_holding,
    predicted_viewpoint,
)
from services.controller.strategy import (
    Action,
    CancelGoal,
    GoalResponse,
    Log,
    NavResult,
    Publish,
    SendGoal,
    Snapshot,
    Strategy,
    StrategyContext,
    Transition,
)
from services.world_model import camera
from services.world_model.fusion import Coverage, WorldModel, membership_centre
from services.world_model.history import PoseHistory


class State(StrEnum):
    WAIT = "WAIT"
    DECIDE = "DECIDE"
    CLAIM = "CLAIM"
    APPROACH = "APPROACH"
    SEARCH = "SEARCH"
    HOME = "HOME"
    EXPLORE = "EXPLORE"
    PARKED = "PARKED"


@dataclass(frozen=True)
class FleetParams:
    """map_stale: the shared map counts as lost after [s]; claim_timeout: give up waiting for a
    grant [s]; resend_distance / resend_period: re-send an item goal when its estimate moved this
    far [m], at most this often [s]; frame_wait: how long a camera frame may wait for the pose at
    its stamp [s]; item_tolerance: item goal xy tolerance [m]; arrive_grace: wait
    for item_holders after arriving [s]; search_tries: local search goals after a miss;
    exclude_time: a failed item is left alone this long [s]; replan_period: re-evaluate options
    while approaching or exploring [s]; switch_gain: a new option must beat the current one by
    this factor; state_period: FleetState heartbeat [s]; leg_timeout_*: a leg is abandoned after
    its expected time times the factor plus the slack [s]; gate: own-detection match radius around
    the target estimate [m]; view_distance: a predicted respawn is looked for from this far from
    its cluster centre, where the whole cluster fits in the camera's view [m], from up to
    respawn_looks viewpoints round the cluster; sweep_step: how
    far from a missed item's estimate the sweep goes [m]; keep_out_radius:
    around each item a holding robot must not drive over (the pickup radius plus the
    path-following error) [m]; keep_out_period: how often the
    keep-outs of a running goal are checked against the map [s]; prospect_*: while no item of the
    dearest colour is known, one robot picks up a cheap item and explores that colour's zone with
    it (so that the first dear item found is swapped for at once), when at least
    prospect_min_remaining [s] are left, for at most prospect_limit [s], until less than
    prospect_done of the zone is stale (after prospect_min_time [s]: items of one colour in line
    merge into blobs the detector drops, so a zone seen once may still hide a cluster)."""

    map_stale: float = 1.5
    claim_timeout: float = 1.0
    resend_distance: float = 0.04
    resend_period: float = 0.4
    item_tolerance: float = 0.06
    arrive_grace: float = 0.35
    search_tries: int = 2
    exclude_time: float = 20.0
    replan_period: float = 1.0
    switch_gain: float = 1.3
    state_period: float = 0.5
    leg_timeout_factor: float = 2.5
    leg_timeout_slack: float = 15.0
    view_distance: float = 1.25
    respawn_looks: int = 2
    frame_wait: float = 0.5
    sweep_step: float = 0.14
    keep_out_radius: float = 0.24
    keep_out_period: float = 1.0
    prospect_min_remaining: float = 120.0
    prospect_limit: float = 90.0
    prospect_done: float = 0.1
    prospect_min_time: float = 30.0
    gate: float = 0.35
    plan: PlanParams = field(default_factory=PlanParams)


@dataclass
class _Target:
    """The item being approached: id, colour, the estimate [m] with its covariance, and why."""

    item_id: int
    colour: Colour
    x: float
    y: float
    cov: np.ndarray
    purpose: str  # "pickup" or "swap"
    predicted: bool = False
    own_seen: float = -math.inf  # stamp of the newest own detection fused [s]


@dataclass
class _Goal:
    goal: NavGoal
    kind: str  # ITEM, HOME, EXPLORE, SEARCH
    sent_at: float
    accepted: bool = False
    expected: float = 30.0  # [s]


TOP = max(ITEM_VALUES, key=lambda c: ITEM_VALUES[c])  # the dearest colour


class FleetStrategy(Strategy):
    name = "fleet"
    prospect: ClassVar[bool] = True  # look for the dearest colour while carrying a cheap item
    extra_inputs: ClassVar[dict[str, tuple[str, type[BaseModel]]]] = {
        "world": (keys.WORLD_ITEMS, WorldItems),
        "coverage": (keys.WORLD_COVERAGE, WorldCoverage),
        "fleet": (keys.ALL_FLEET_STATES, FleetState),
        "holders": (keys.ITEM_HOLDERS, ItemHolders),
        "poses": (keys.ALL_POSES_10HZ, RobotPose),  # the others', for occlusions at the 10 Hz frames
        "plans": (keys.ALL_PLANS, NavPlan),
    }

    def __init__(self, ctx: StrategyContext, params: FleetParams | None = None, *, explorer: Explorer | None = None) -> None:
        super().__init__(ctx)
        self.params = params or FleetParams()
        self._state = State.WAIT
        self.history = PoseHistory()
        self.local = WorldModel(coverage=False)
        cov = Coverage()
        self.cells = cov.centres()
        # Where the dearest colour's clusters can lie, as a 0/1 weight per coverage cell.
        self.top_zone = colour_focus(self.cells[0], TOP, outside=0.0) * (np.abs(self.cells[1]) <= ITEM_ZONE)
        self.explorer = explorer or Explorer(*self.cells)
        self.goal: _Goal | None = None
        self.option: Option | None = None
        self.leg = 0
        self.target: _Target | None = None
        self.want: list[int] = []
        self.claimed: list[int] = []
        self.holding: Colour | None = None
        self.held_cluster: tuple[float, float] | None = None
        self.rate = 0.2  # going rate [points/s], the best cycle rate of the last free decision
        self.excluded: dict[int, float] = {}  # item id -> until [s]
        self.claim_since = 0.0
        self.arrived_at: float | None = None
        self.search_left = 0
        self.looks_left = 0
        self.last_keep_out_check = -math.inf
        self.sweep: list[tuple[float, float]] | None = None  # points left to sweep after a miss [m]
        self.event_at: float | None = None  # newest holding change, until the map shows it [s]
        self.prospect_since: float | None = None  # prospecting for the dearest colour since [s]
        self.last_frame = -math.inf
        self.frame_stamp = -math.inf  # stamp of the newest frame measured [s]
        self.pending_frames: list[ItemList] = []
        self.last_replan = -math.inf
        self.last_state_pub = -math.inf
        self.published: tuple[object, ...] = ()
        self.lane_y: float | None = None
        self.map_stamp = -math.inf
        self.world_items: list[ItemView] = []
        self.granted: dict[int, str] = {}
        self.peers: dict[str, FleetState] = {}
        self.peer_poses: dict[str, RobotPose] = {}
        self.plan_msg: NavPlan | None = None
        self.coverage: WorldCoverage | None = None
        self.decisions = 0

    @property
    def state(self) -> str:
        return self._state.value

    # --- helpers -------------------------------------------------------------------------------

    def _go(self, new: State, reason: str, actions: list[Action]) -> None:
        if new is not self._state:
            actions.append(Transition(self._state.value, new.value, reason[:256]))
        self._state = new

    def _send(
        self, snap: Snapshot, kind: str, x: float, y: float, actions: list[Action], *, yaw: float | None = None,
        tolerance: float = 0.15, expected: float = 30.0,
    ) -> None:  # fmt: skip
        (x0, x1), (y0, y1) = world.INTERIOR_X, world.INTERIOR_Y
        x, y = min(max(x, x0 + 0.1), x1 - 0.1), min(max(y, y0 + 0.1), y1 - 0.1)
        goal = NavGoal(
            goal_id=self.ctx.new_goal_id(kind), x=x, y=y, yaw=yaw, xy_tolerance=tolerance, yaw_tolerance=0.3,
            behaviour=kind, keep_out=self._keep_out(),
        )  # fmt: skip
        self.goal = _Goal(goal, kind, snap.now, expected=expected)
        self.last_keep_out_check = snap.now
        actions.append(SendGoal(goal))

    def _cancel(self, actions: list[Action]) -> None:
        if self.goal is not None:
            actions.append(CancelGoal(self.goal.goal.goal_id))
            self.goal = None

    def _map_fresh(self, now: float) -> bool:
        return now - self.map_stamp <= self.params.map_stale

    def _items(self, now: float) -> list[ItemView]:
        """Items this robot may plan with: the shared map (minus others' claims) or its own model."""
        if self._map_fresh(now):
            items = [i for i in self.world_items if self.granted.get(i.item_id) in (None, self.ctx.robot)]
        else:
            items = [
                ItemView(t.track_id, t.colour, t.value, t.x, t.y, t.sigma, t.cluster, t.predicted) for t in self.local.snapshot()
            ]
        return [i for i in items if self.excluded.get(i.item_id, -math.inf) <= now]

    def _find(self, item_id: int) -> ItemView | None:
        return next((i for i in self.world_items if i.item_id == item_id), None)

    def _others_xy(self) -> list[tuple[float, float]]:
        return [(p.x, p.y) for r, p in self.peer_poses.items() if r != self.ctx.robot]

    # --- inputs --------------------------------------------------------------------------------

    def _ingest(self, snap: Snapshot) -> None:
        if snap.pose is not None and snap.pose.localised:
            self.history.add(snap.pose.stamp, snap.pose.x, snap.pose.y, snap.pose.yaw)
        extras = snap.extras
        for msg in extras.get("world", {}).values():
            if isinstance(msg, WorldItems) and msg.stamp > self.map_stamp:
                self.map_stamp = msg.stamp
                self.world_items = [
                    ItemView(i.item_id, i.colour, i.value, i.x, i.y, i.sigma, (i.cluster_x, i.cluster_y), i.predicted)
                    for i in msg.items
                ]
                self.granted = {i.item_id: i.claimed_by for i in msg.items if i.claimed_by is not None}
        for msg in extras.get("coverage", {}).values():
            if isinstance(msg, WorldCoverage):
                self.coverage = msg
        for msg in extras.get("fleet", {}).values():
            if isinstance(msg, FleetState):
                self.peers[msg.robot_id] = msg
        for key, msg in extras.get("poses", {}).items():
            robot = key.split("/")[-2] if "/" in key else ""
            if isinstance(msg, RobotPose) and robot.startswith("robot"):
                self.peer_poses[robot] = msg
        for key, msg in extras.get("plans", {}).items():
            if isinstance(msg, NavPlan) and key.endswith(keys.nav_plan(self.ctx.robot)):
                self.plan_msg = msg

    def _holder_colour(self, snap: Snapshot) -> Colour | None:
        for msg in snap.extras.get("holders", {}).values():
            if isinstance(msg, ItemHolders):
                for h in msg.data:
                    if h.robot_id == self.ctx.robot:
                        return h.item_colour if h.holding_item else None
        return None

    def _own_frame(self, snap: Snapshot) -> list[tuple[camera.Measurement, Colour]]:
        """Measurements of this robot's camera frames (once per frame), also fed to the local
        model. A frame newer than the newest pose waits (up to `frame_wait` [s]) for the pose at
        its stamp: the pose comes through its own service and may trail the camera."""
        items: ItemList | None = snap.items
        if items is not None and items.stamp > self.last_frame:
            self.last_frame = items.stamp
            self.pending_frames.append(items)
        out: list[tuple[camera.Measurement, Colour]] = []
        keep: list[ItemList] = []
        for frame in self.pending_frames:
            pose = self.history.at(frame.stamp, slack=0.0) if frame.stamp <= self.history.newest else None
            if pose is None:
                if frame.stamp > self.history.newest and snap.now - frame.stamp < self.params.frame_wait:
                    keep.append(frame)
                continue
            self.local.observe(
                self.ctx.robot, frame.stamp, pose, frame.items, other_robots=self._others_xy(), f=self.ctx.focal_length
            )
            out = [(camera.measure(pose, item, self.ctx.focal_length), item.colour) for item in frame.items]
            self.frame_stamp = frame.stamp
        self.pending_frames = keep[-5:]
        return out

    # --- the step ------------------------------------------------------------------------------

    def step(self, snap: Snapshot) -> list[Action]:
        actions: list[Action] = []
        self._ingest(snap)
        frame = self._own_frame(snap)
        if snap.pose is None:
            if self._state is State.WAIT:
                return actions
        elif self._state is State.WAIT:
            self._go(State.DECIDE, "pose known", actions)
        self._holding_events(snap, actions)
        self._goal_events(snap, actions)
        if snap.pose is not None:
            match self._state:
                case State.DECIDE:
                    self._decide(snap, actions)
                case State.CLAIM:
                    self._claim(snap, actions)
                case State.APPROACH:
                    self._approach(snap, frame, actions)
                case State.SEARCH:
                    self._search(snap, frame, actions)
                case State.HOME:
                    self._home(snap, actions)
                case State.EXPLORE:
                    self._explore(snap, actions)
                case State.PARKED | State.WAIT:
                    pass
            self._check_keep_out(snap, actions)
        self._publish_state(snap, actions)
        return actions

    # --- events --------------------------------------------------------------------------------

    def _holding_events(self, snap: Snapshot, actions: list[Action]) -> None:
        colour = self._holder_colour(snap)
        if snap.holding is False:
            colour = None
        if colour == self.holding:
            return
        before, self.holding = self.holding, colour
        self.event_at = snap.now
        pose = snap.pose
        x, y = (pose.x, pose.y) if pose else (0.0, 0.0)
        if before is None and colour is not None:
            self.local.on_pickup(self.ctx.robot, snap.now, x, y, colour)
            t = self.target
            self.held_cluster = (
                self._cluster_of(t.item_id) if t is not None and t.colour == colour else membership_centre(colour, x, y)
            )
            planned = t is not None and t.purpose == "pickup" and t.colour == colour
            actions.append(Log(f"picked up {colour.value} at ({x:.2f}, {y:.2f}){'' if planned else ' (unplanned)'}"))
            if planned and self.option is not None and self.option.kind == "UPGRADE":
                self._next_leg(snap, actions, "picked up the upgrade's cheap item")
            else:
                self._replan(snap, actions, f"holding {colour.value}")
        elif before is not None and colour is not None:
            self.local.on_swap(self.ctx.robot, snap.now, x, y, dropped=before, picked=colour)
            t = self.target
            planned = t is not None and t.purpose == "swap" and t.colour == colour
            actions.append(
                Log(f"swapped {before.value} for {colour.value} at ({x:.2f}, {y:.2f}){'' if planned else ' (unplanned)'}")
            )
            self._replan(snap, actions, f"swapped for {colour.value}")
        elif before is not None and colour is None:
            self.local.on_delivery(self.ctx.robot, snap.now, before)
            actions.append(Log(f"delivered {before.value}"))
            self.held_cluster = None
            self.prospect_since = None
            self._replan(snap, actions, f"delivered {before.value}")

    def _cluster_of(self, item_id: int) -> tuple[float, float] | None:
        item = self._find(item_id)
        return item.cluster if item is not None else None

    def _goal_events(self, snap: Snapshot, actions: list[Action]) -> None:
        g = self.goal
        if g is None:
            return
        gid = g.goal.goal_id
        for event in snap.events:
            if isinstance(event, GoalResponse) and event.goal_id == gid:
                if event.accepted:
                    g.accepted = True
                else:
                    actions.append(Log(f"goal {gid} refused: {event.reason}", logging.WARNING))
                    self.goal = None
                    self._on_goal_end(snap, g, NavState.ABORTED, actions)
                    return
            elif isinstance(event, NavResult) and event.goal_id == gid:
                self.goal = None
                if event.state is not NavState.SUCCEEDED:
                    actions.append(Log(f"{g.kind} goal {event.state.value} ({event.reason.value}) {event.detail}"))
                self._on_goal_end(snap, g, event.state, actions)
                return
        limit = g.expected * self.params.leg_timeout_factor + self.params.leg_timeout_slack
        if snap.now - g.sent_at > limit:
            actions.append(Log(f"{g.kind} goal exceeded {limit:.0f} s: cancelling"))
            self._cancel(actions)
            self._on_goal_end(snap, g, NavState.ABORTED, actions)

    def _on_goal_end(self, snap: Snapshot, g: _Goal, state: NavState, actions: list[Action]) -> None:
        ok = state is NavState.SUCCEEDED
        if self._state is State.APPROACH and g.kind == "ITEM":
            if ok:
                self.arrived_at = snap.now
            else:
                self._fail_target(snap, actions, f"item goal {state.value}")
        elif self._state is State.SEARCH:
            self.arrived_at = snap.now
        elif self._state is State.HOME:
            if self.holding is not None:
                # Not delivered yet (still outside the zone?): drive deeper in.
                self._send(snap, "HOME", HOME_GOAL_X - 0.15, self.lane_y or 0.0, actions, tolerance=0.1, expected=10.0)
        elif self._state is State.EXPLORE:
            self._go(State.DECIDE, f"explore goal {state.value.lower()}", actions)

    # --- deciding ------------------------------------------------------------------------------

    def _replan(self, snap: Snapshot, actions: list[Action], why: str) -> None:
        self.option = None
        self.target = None
        self.want, self.claimed = [], []
        self.search_left = 0
        self.sweep = None
        self.arrived_at = None
        self._go(State.DECIDE, why, actions)

    def _remaining(self, now: float) -> float:
        return self.ctx.return_time - now

    def _best(self, snap: Snapshot) -> Option | None:
        pose = snap.pose
        assert pose is not None
        items = self._items(snap.now)
        remaining = self._remaining(snap.now)
        p = self.params.plan
        if self.holding is None:
            opts = options_free((pose.x, pose.y), items, remaining, p, upgrades=True)
            if opts:
                self.rate = max(0.05, opts[0].score)
            return opts[0] if opts and opts[0].score >= p.min_rate else None
        value = ITEM_VALUES[self.holding]
        opts = options_holding(
            (pose.x, pose.y), value, self.holding, self.held_cluster, items, remaining=remaining, rate=self.rate, p=p
        )
        return opts[0] if opts else None

    def _decide(self, snap: Snapshot, actions: list[Action]) -> None:
        pose = snap.pose
        assert pose is not None
        if self._remaining(snap.now) <= 0 and self.holding is None:
            self._cancel(actions)
            self._go(State.PARKED, "mission time is up", actions)
            return
        if self.event_at is not None:
            if self._map_fresh(snap.now) and self.map_stamp < self.event_at + 0.1 and snap.now - self.event_at < 0.6:
                return  # the shared map does not show the pickup / swap / delivery yet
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
        if best.kind == "HOME":
            self._start_home(snap, actions, f"holding; home is best ({best.score:.2f})")
            return
        self.want = list(best.ids)
        if self._map_fresh(snap.now):
            self.claim_since = snap.now
            self._go(State.CLAIM, f"{best.kind} {best.ids} worth {best.reward:.1f} in {best.duration:.0f} s", actions)
            self._claim(snap, actions)
        else:
            self._start_leg(snap, actions, f"{best.kind} {best.ids} (local map)")

    def _claim(self, snap: Snapshot, actions: list[Action]) -> None:
        if not self._map_fresh(snap.now):
            self._start_leg(snap, actions, "shared map lost: going on alone")
            return
        owners = [self.granted.get(i) for i in self.want]
        if any(o is not None and o != self.ctx.robot for o in owners):
            self.want = []
            self._go(State.DECIDE, "claimed by another robot", actions)
            return
        if all(o == self.ctx.robot for o in owners):
            self.claimed = list(self.want)
            self._start_leg(snap, actions, f"granted {self.want}")
            return
        if any(self._find(i) is None for i in self.want) or snap.now - self.claim_since > self.params.claim_timeout:
            self.want = []
            self._go(State.DECIDE, "claim not granted", actions)

    def _start_leg(self, snap: Snapshot, actions: list[Action], why: str) -> None:
        opt = self.option
        if opt is None:
            self._go(State.DECIDE, "no option", actions)
            return
        ids = opt.ids
        if self.leg >= len(ids):
            self._start_home(snap, actions, why)
            return
        item_id = ids[self.leg]
        item = self._find(item_id) if self._map_fresh(snap.now) else None
        if item is None:
            local = self.local.tracks.get(item_id)
            if local is None:
                self._replan(snap, actions, f"item {item_id} vanished")
                return
            item = ItemView(
                local.track_id, local.colour, local.value, local.x, local.y, local.sigma, local.cluster, local.predicted
            )
        purpose = "swap" if self.holding is not None else "pickup"
        s = max(item.sigma, 0.05)
        self.target = _Target(item.item_id, item.colour, item.x, item.y, np.eye(2) * s * s, purpose, item.predicted)
        self.search_left = self.params.search_tries
        self.looks_left = self.params.respawn_looks - 1
        self.sweep = None
        self.arrived_at = None
        self._go(State.APPROACH, f"{purpose} {item.colour.value} #{item.item_id}: {why}", actions)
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
        d = math.hypot(t.x - pose.x, t.y - pose.y)
        expected = self.params.plan.start_cost + d * self.params.plan.detour / self.params.plan.speed
        if t.predicted:
            vx, vy = predicted_viewpoint(t.x, t.y, pose.x, pose.y, self.params.view_distance)
            self._send(snap, "ITEM", vx, vy, actions, yaw=math.atan2(t.y - vy, t.x - vx), tolerance=0.2, expected=expected)
            return
        self._send(snap, "ITEM", t.x, t.y, actions, tolerance=self.params.item_tolerance, expected=expected)

    # --- approaching ---------------------------------------------------------------------------

    def _refine(self, snap: Snapshot, frame: list[tuple[camera.Measurement, Colour]]) -> bool:
        """Fuse own detections of the target's colour near its estimate; True when it moved."""
        t = self.target
        if t is None:
            return False
        moved = False
        gate = max(self.params.gate, 3 * math.sqrt(float(np.max(np.linalg.eigvalsh(t.cov)))))
        if t.predicted:
            gate = 0.8
        best: camera.Measurement | None = None
        for m, colour in frame:
            if colour != t.colour:
                continue
            d = math.hypot(m.x - t.x, m.y - t.y)
            if d <= gate and (best is None or d < math.hypot(best.x - t.x, best.y - t.y)):
                best = m
        if best is not None:
            if t.predicted:
                t.x, t.y, t.cov, t.predicted = best.x, best.y, best.cov.copy(), False
            else:
                info = np.linalg.inv(t.cov)
                info_m = np.linalg.inv(best.cov)
                cov = np.linalg.inv(info + info_m)
                mean = cov @ (info @ np.array([t.x, t.y]) + info_m @ np.array([best.x, best.y]))
                t.x, t.y, t.cov = float(mean[0]), float(mean[1]), cov
            t.own_seen = self.frame_stamp
            moved = True
        elif self._map_fresh(snap.now):
            item = self._find(t.item_id)
            if (
                item is not None
                and not item.predicted
                and snap.now - t.own_seen > 1.0
                and (math.hypot(item.x - t.x, item.y - t.y) > 0.01 or t.predicted)
            ):
                t.x, t.y, t.predicted = item.x, item.y, False
                t.cov = np.eye(2) * max(item.sigma, 0.02) ** 2
                moved = True
        return moved

    def _approach(self, snap: Snapshot, frame: list[tuple[camera.Measurement, Colour]], actions: list[Action]) -> None:
        t = self.target
        pose = snap.pose
        assert pose is not None
        if t is None:
            self._go(State.DECIDE, "no target", actions)
            return
        if self._map_fresh(snap.now) and self._find(t.item_id) is None and snap.now - t.own_seen > 1.0:
            heir = self._heir(t)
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
            if self.granted.get(heir.item_id) == self.ctx.robot:
                self.claimed.append(heir.item_id)
        if self._map_fresh(snap.now) and self.granted.get(t.item_id) not in (None, self.ctx.robot):
            self._replan(snap, actions, f"target #{t.item_id} granted to another robot")
            return
        was_predicted = t.predicted
        if self._refine(snap, frame):
            g = self.goal
            far = g is None or math.hypot(g.goal.x - t.x, g.goal.y - t.y) > self.params.resend_distance
            if (was_predicted and not t.predicted) or (far and (g is None or snap.now - g.sent_at >= self.params.resend_period)):
                self._send_item_goal(snap, actions)
                self.arrived_at = None
        grace = self.params.arrive_grace * (2.0 if t.predicted else 1.0)  # a few frames of the whole cluster
        if self.arrived_at is not None and snap.now - self.arrived_at >= grace:
            self.arrived_at = None
            if t.predicted:
                if self.looks_left > 0:
                    # Two items of one colour in line merge into one blob the detector may drop:
                    # look again from further round the cluster.
                    self.looks_left -= 1
                    a = math.atan2(pose.y - t.y, pose.x - t.x) + (0.9 if self.looks_left % 2 else -0.9)
                    vx, vy = predicted_viewpoint(t.x, t.y, t.x + math.cos(a), t.y + math.sin(a), self.params.view_distance)
                    actions.append(Log(f"predicted respawn #{t.item_id} not in view: looking from ({vx:.2f}, {vy:.2f})"))
                    self._send(snap, "ITEM", vx, vy, actions, yaw=math.atan2(t.y - vy, t.x - vx), tolerance=0.2, expected=8.0)
                    return
                self._fail_target(snap, actions, "predicted respawn not found")
                return
            self._start_search(snap, actions)
            return
        if snap.now - self.last_replan >= self.params.replan_period * 2 and self.holding is None and self.option:
            self.last_replan = snap.now
            best = self._best(snap)
            if best is not None and best.ids != self.option.ids and best.score > self.option.score * self.params.switch_gain:
                self._cancel(actions)
                self._replan(snap, actions, f"better option {best.kind} {best.ids} ({best.score:.2f} > {self.option.score:.2f})")

    def _heir(self, t: _Target) -> ItemView | None:
        """An unclaimed map item of the target's colour where the target was."""
        radius = 0.8 if t.predicted else 0.25
        near = [
            i for i in self.world_items
            if i.colour == t.colour and self.granted.get(i.item_id) in (None, self.ctx.robot)
            and math.hypot(i.x - t.x, i.y - t.y) <= radius
        ]  # fmt: skip
        return min(near, key=lambda i: math.hypot(i.x - t.x, i.y - t.y), default=None)

    def _fail_target(self, snap: Snapshot, actions: list[Action], why: str) -> None:
        if self.target is not None:
            self.excluded[self.target.item_id] = snap.now + self.params.exclude_time
        self._replan(snap, actions, why)

    def _start_search(self, snap: Snapshot, actions: list[Action]) -> None:
        """A missed pickup: first sweep the spot (a step further on, then to either side: an
        estimate from two blobs merged in the image lies short of and between the items), then
        back off and look at it again (the camera cannot see what is under the robot); after
        `search_tries` looks, give the item up for a while."""
        t, pose = self.target, snap.pose
        assert t is not None and pose is not None
        if self.sweep is None:
            a, r = pose.yaw, self.params.sweep_step
            self.sweep = [(t.x + dx * r, t.y + dy * r) for dx, dy in (
                (math.cos(a), math.sin(a)), (-math.sin(a), math.cos(a)), (math.sin(a), -math.cos(a)))]  # fmt: skip
        if self.sweep:
            sx, sy = self.sweep.pop(0)
            self._go(
                State.SEARCH,
                f"missed #{t.item_id} at ({t.x:.2f}, {t.y:.2f}) from ({pose.x:.2f}, {pose.y:.2f}): sweeping",
                actions,
            )
            self.arrived_at = None
            self._send(snap, "SEARCH", sx, sy, actions, tolerance=0.05, expected=4.0)
            return
        if self.search_left <= 0:
            self._fail_target(snap, actions, f"item #{t.item_id} not found after searching")
            return
        self.search_left -= 1
        back = 0.4 if self.search_left % 2 else 0.55
        a = pose.yaw + (0.0 if self.search_left % 2 else 0.6)
        bx, by = t.x - back * math.cos(a), t.y - back * math.sin(a)
        self._go(State.SEARCH, f"missed #{t.item_id}: looking again", actions)
        self.arrived_at = None
        self._send(snap, "SEARCH", bx, by, actions, yaw=math.atan2(t.y - by, t.x - bx), tolerance=0.12, expected=6.0)

    def _search(self, snap: Snapshot, frame: list[tuple[camera.Measurement, Colour]], actions: list[Action]) -> None:
        t = self.target
        if t is None:
            self._go(State.DECIDE, "no target", actions)
            return
        before = t.own_seen
        self._refine(snap, frame)
        if t.own_seen > before and not self.sweep:
            self._go(State.APPROACH, f"found #{t.item_id} again", actions)
            self._send_item_goal(snap, actions)
            return
        if self.arrived_at is not None and snap.now - self.arrived_at >= 0.5:
            self._start_search(snap, actions)

    # --- home ---------------------------------------------------------------------------------

    def _start_home(self, snap: Snapshot, actions: list[Action], why: str) -> None:
        pose = snap.pose
        assert pose is not None
        self.target = None
        self.want, self.claimed = [], []
        others = [
            s.goal_y for r, s in self.peers.items()
            if r != self.ctx.robot and s.task == "HOME" and s.goal_y is not None and snap.now - s.stamp < 3.0
        ]  # fmt: skip
        self.lane_y = home_lane(drop_y(pose.x, pose.y, self.held_cluster), others)
        self._go(State.HOME, why, actions)
        expected = self.params.plan.start_cost + max(0.0, pose.x - HOME_GOAL_X) / self.params.plan.speed
        self._send(snap, "HOME", HOME_GOAL_X, self.lane_y, actions, tolerance=0.1, expected=expected)

    def _home(self, snap: Snapshot, actions: list[Action]) -> None:
        if self.holding is None:
            self._go(State.DECIDE, "nothing to deliver", actions)
            return
        if self.goal is None:
            self._send(snap, "HOME", HOME_GOAL_X - 0.1, self.lane_y or 0.0, actions, tolerance=0.1, expected=10.0)

    # --- exploring -----------------------------------------------------------------------------

    def _coverage_ages(self) -> np.ndarray | None:
        """Seconds since each coverage cell was last seen, from the shared map (None without one)."""
        if self.coverage is not None and self.coverage.width * self.coverage.height == len(self.cells[0]):
            return np.asarray(self.coverage.age, dtype=np.float64)
        return None

    def _start_explore(self, snap: Snapshot, actions: list[Action], why: str) -> None:
        pose = snap.pose
        assert pose is not None
        ages = self._coverage_ages()
        if ages is None:
            ages = np.full(len(self.cells[0]), 999.0)
        others = [
            (s.goal_x, s.goal_y) for r, s in self.peers.items()
            if r != self.ctx.robot and s.task == "EXPLORE" and s.goal_x is not None and s.goal_y is not None
            and snap.now - s.stamp < 3.0
        ]  # fmt: skip
        focus = colour_focus(self.cells[0], TOP) if self.holding is not None else None
        vp = self.explorer.choose((pose.x, pose.y, pose.yaw), ages, others, self.params.plan, focus=focus)
        if vp is None:
            vp_x, vp_y, yaw = -1.0, 0.0, 0.0
        else:
            vp_x, vp_y, yaw = vp.x, vp.y, vp.yaw
        self.option = None
        self._go(State.EXPLORE, f"{why}: viewpoint ({vp_x:.1f}, {vp_y:.1f}) yaw {yaw:.2f}", actions)
        d = math.hypot(vp_x - pose.x, vp_y - pose.y)
        self._send(snap, "EXPLORE", vp_x, vp_y, actions, yaw=yaw, tolerance=0.25,
                   expected=self.params.plan.start_cost + d / self.params.plan.speed)  # fmt: skip

    def _explore(self, snap: Snapshot, actions: list[Action]) -> None:
        if snap.now - self.last_replan < self.params.replan_period:
            return
        self.last_replan = snap.now
        if self.holding is not None:
            if not self._prospecting(snap.now):
                self._cancel(actions)
                self._go(State.DECIDE, f"done looking for {TOP.value}", actions)
                self._decide(snap, actions)
            return
        best = self._best(snap)
        if best is not None:
            self._cancel(actions)
            self._go(State.DECIDE, "an item worth fetching is known", actions)
            self._decide(snap, actions)

    # --- prospecting for the dearest colour ----------------------------------------------------

    def _top_known(self) -> bool:
        return any(i.colour is TOP for i in self.world_items) or any(t.colour is TOP for t in self.local.snapshot())

    def _may_prospect(self, snap: Snapshot) -> bool:
        """Nothing of the dearest colour known, time enough left, and no other robot at it nor a
        free robot with a lower number (one prospector at a time: robot1 at the start)."""
        if not self.prospect or self._top_known() or self._remaining(snap.now) < self.params.prospect_min_remaining:
            return False
        fresh = [s for r, s in self.peers.items() if r != self.ctx.robot and snap.now - s.stamp < 3.0]
        if any(s.task == "PROSPECT" for s in fresh):
            return False
        mine = int(self.ctx.robot.removeprefix("robot"))
        return not any(s.holding is None and int(s.robot_id.removeprefix("robot")) < mine for s in fresh)

    def _prospect_pickup(self, snap: Snapshot) -> Option | None:
        """The best-rate pickup of a cheaper item, to carry while looking for the dearest colour."""
        pose = snap.pose
        assert pose is not None
        items = [i for i in self._items(snap.now) if i.colour is not TOP and not i.predicted]
        opts = options_free((pose.x, pose.y), items, self._remaining(snap.now), self.params.plan, upgrades=False)
        if not opts:
            return None
        o = opts[0]
        return Option("PROSPECT", o.ids, o.reward, o.duration, o.score)

    def _prospecting(self, now: float) -> bool:
        """Still carrying a cheap item around to swap for the dearest colour once one is seen."""
        since = self.prospect_since
        if since is None or self.holding is None or self.holding is TOP or self._top_known():
            return False
        if now - since > self.params.prospect_limit or self._remaining(now) < self.params.prospect_min_remaining / 2:
            return False
        ages = self._coverage_ages()
        if ages is not None:
            zone = self.top_zone
            stale = float(np.sum(zone * (ages > 60.0)) / max(1.0, float(np.sum(zone))))
            if stale < self.params.prospect_done and now - since > self.params.prospect_min_time:
                return False
        return True

    # --- keep-outs around cheaper items while holding ------------------------------------------

    def _hazards(self) -> list[tuple[float, float]]:
        """Items a holding robot must not drive over: any of another colour (the arena would swap)
        that is cheaper than the held one, except the target."""
        if self.holding is None:
            return []
        value = ITEM_VALUES[self.holding]
        skip = self.target.item_id if self.target is not None else -1
        return [(i.x, i.y) for i in self.world_items if i.colour != self.holding and i.value < value
                and i.item_id != skip and not i.predicted]  # fmt: skip

    def _keep_out(self) -> list[KeepOut]:
        r = self.params.keep_out_radius
        hazards = self._hazards()
        if len(hazards) > 64:
            x, y, _ = self.history.latest() or (0.0, 0.0, 0.0)
            hazards = sorted(hazards, key=lambda h: math.hypot(h[0] - x, h[1] - y))[:64]
        return [KeepOut(x=hx, y=hy, radius=r) for hx, hy in hazards]

    def _check_keep_out(self, snap: Snapshot, actions: list[Action]) -> None:
        """Re-send the running goal when the map shows a hazard near its plan that its keep-outs
        miss (an item seen only after the goal was sent)."""
        g, plan = self.goal, self.plan_msg
        if g is None or self.holding is None or snap.now - self.last_keep_out_check < self.params.keep_out_period:
            return
        self.last_keep_out_check = snap.now
        if plan is None or plan.goal_id != g.goal.goal_id or len(plan.points) < 2:
            return
        path = np.asarray(plan.points, dtype=np.float64)
        known = [(k.x, k.y) for k in g.goal.keep_out]
        for hx, hy in self._hazards():
            if any(math.hypot(hx - kx, hy - ky) < 0.08 for kx, ky in known):
                continue
            if float(np.min(np.hypot(path[:, 0] - hx, path[:, 1] - hy))) < self.params.keep_out_radius + 0.1:
                actions.append(Log(f"holding {self.holding.value}: keeping out of a newly seen item at ({hx:.2f}, {hy:.2f})"))
                old = g.goal
                self._send(snap, g.kind, old.x, old.y, actions, yaw=old.yaw, tolerance=old.xy_tolerance, expected=g.expected)
                if self.goal is not None:
                    self.goal.sent_at = g.sent_at
                return

    # --- publishing ----------------------------------------------------------------------------

    def _publish_state(self, snap: Snapshot, actions: list[Action]) -> None:
        # Only ids the world model granted to this robot are published as claimed.
        fresh = self._map_fresh(snap.now)
        claimed = [i for i in self.claimed if self.granted.get(i) == self.ctx.robot] if fresh else []
        task = {
            State.APPROACH: (self.target.purpose.upper() if self.target else "APPROACH"),
            State.HOME: "HOME", State.EXPLORE: "EXPLORE", State.SEARCH: "SEARCH", State.CLAIM: "CLAIM",
        }.get(self._state, self._state.value)  # fmt: skip
        if self.prospect_since is not None and (self.holding is None or self._prospecting(snap.now)):
            task = "PROSPECT"
        g = self.goal.goal if self.goal is not None else None
        gx, gy = (g.x, g.y) if g is not None else (None, None)
        if self._state is State.HOME and self.lane_y is not None:
            gx, gy = HOME_GOAL_X, self.lane_y
        content = (tuple(self.want[:4]), tuple(claimed[:4]), task, gx, gy, self.holding)
        if content == self.published and snap.now - self.last_state_pub < self.params.state_period:
            return
        self.published = content
        self.last_state_pub = snap.now
        actions.append(
            Publish(
                keys.fleet_state(self.ctx.robot),
                FleetState(
                    stamp=snap.now, robot_id=self.ctx.robot, want=self.want[:4], claimed=claimed[:4], task=task,
                    goal_x=gx, goal_y=gy, holding=self.holding,
                ),
            )
        )  # fmt: skip


STRATEGY = FleetStrategy
