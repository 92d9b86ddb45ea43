"""The fleet strategy's vocabulary: its FSM states and kinds as enums, its tuning numbers as one
parameters dataclass (each field documented with its unit), and the records of the item being
approached and of the goal in flight. Pure data: no bus, no behaviour."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from bus_schema.messages import ITEM_VALUES, Colour, NavGoal
from services.controller.fleet_plan import PlanParams
from services.mapping.history import FRAME_WAIT


class State(StrEnum):
    WAIT = "WAIT"
    DECIDE = "DECIDE"
    CLAIM = "CLAIM"
    APPROACH = "APPROACH"
    SEARCH = "SEARCH"
    HOME = "HOME"
    EXPLORE = "EXPLORE"
    PARKED = "PARKED"


class GoalKind(StrEnum):
    """What a navigation goal is for; also its `behaviour` and its goal id's tag."""

    ITEM = "ITEM"
    HOME = "HOME"
    EXPLORE = "EXPLORE"
    SEARCH = "SEARCH"


class Purpose(StrEnum):
    """Why an item is approached: to pick it up, or to swap the held item for it."""

    PICKUP = "pickup"
    SWAP = "swap"


class Task(StrEnum):
    """FleetState.task: what this robot tells its peers it is doing (the FSM state's name when none of these)."""

    PICKUP = "PICKUP"
    SWAP = "SWAP"
    APPROACH = "APPROACH"
    CLAIM = "CLAIM"
    SEARCH = "SEARCH"
    HOME = "HOME"
    EXPLORE = "EXPLORE"
    PROSPECT = "PROSPECT"


TOP = max(ITEM_VALUES, key=lambda c: ITEM_VALUES[c])  # the dearest colour
STATE_LIST_MAX = 4  # FleetState carries at most this many wanted / claimed ids (the schema's limit)


@dataclass(frozen=True)
class FleetParams:
    """The fleet strategy's tuning numbers, one field each (unit and meaning in its comment)."""

    # --- the shared map and claims
    map_stale: float = 1.5  # the shared map (or the truth) counts as lost after this long without an update [s]
    claim_timeout: float = 1.0  # give up waiting for a grant after [s]
    event_map_lag: float = 0.1  # after a holding change, wait for a map stamped at least this much later [s]
    event_map_wait: float = 0.6  # ... but for at most this long [s]
    peer_fresh: float = 3.0  # a peer's FleetState older than this is ignored (lanes, viewpoints, prospecting) [s]
    # --- goals
    arena_margin: float = 0.1  # goals are clamped this far inside the arena interior [m]
    goal_tolerance: float = 0.15  # default xy tolerance of a goal [m]
    yaw_tolerance: float = 0.3  # yaw tolerance of every goal [rad]
    goal_expected: float = 30.0  # default expected duration of a goal [s]
    leg_timeout_factor: float = 2.5  # a leg is abandoned after its expected time times this ...
    leg_timeout_slack: float = 15.0  # ... plus this [s]
    # --- deciding
    initial_rate: float = 0.2  # going rate before the first free decision [points/s]
    min_going_rate: float = 0.05  # the going rate never drops below this [points/s]
    replan_period: float = 1.0  # re-evaluate options while exploring (twice this while approaching) [s]
    switch_gain: float = 1.3  # a new option must beat the current one's score by this factor
    exclude_time: float = 20.0  # a failed item is left alone this long [s]
    # --- approaching an item
    item_tolerance: float = 0.06  # item goal xy tolerance [m]
    resend_distance: float = 0.04  # re-send an item goal when its estimate moved this far [m] ...
    resend_period: float = 0.4  # ... at most this often [s]
    arrive_grace: float = 0.35  # wait this long for item_holders after arriving [s]
    predicted_grace_factor: float = 2.0  # ... times this at a predicted respawn (a few frames of the whole cluster)
    gate: float = 0.35  # own-detection match radius around the target estimate, at least [m]
    gate_sigmas: float = 3.0  # ... or this many standard deviations of the estimate
    predicted_gate: float = 0.8  # own-detection match radius around a predicted respawn's cluster centre [m]
    own_seen_hold: float = 1.0  # the map may move the target only this long after an own detection [s]
    map_move_min: float = 0.01  # ... and only when it differs by more than this [m]
    map_sigma_min: float = 0.02  # floor of the standard deviation taken from the map on such a move [m]
    target_sigma_min: float = 0.05  # floor of a new target's standard deviation [m]
    heir_radius: float = 0.25  # a map item of the target's colour this near continues a vanished target [m]
    heir_radius_predicted: float = 0.8  # ... around a predicted respawn [m]
    # --- predicted respawns
    view_distance: float = 1.25  # a predicted respawn is looked for from this far from its cluster centre [m]
    respawn_looks: int = 2  # from up to this many viewpoints round the cluster
    look_turn: float = 0.9  # each further viewpoint is this far round the cluster from the last [rad]
    look_tolerance: float = 0.2  # xy tolerance of a viewpoint goal [m]
    look_expected: float = 8.0  # expected duration of a further viewpoint's goal [s]
    # --- searching after a missed pickup
    search_tries: int = 2  # looks from further back after the sweep
    sweep_step: float = 0.14  # how far from a missed item's estimate the sweep goes [m]
    sweep_tolerance: float = 0.05  # xy tolerance of a sweep goal [m]
    sweep_expected: float = 4.0  # expected duration of a sweep goal [s]
    search_back_odd: float = 0.4  # back-off distance of the odd-numbered looks [m]
    search_back_even: float = 0.55  # back-off distance of the even-numbered looks [m]
    search_turn: float = 0.6  # the even-numbered looks are turned by this [rad]
    search_tolerance: float = 0.12  # xy tolerance of a look-again goal [m]
    search_expected: float = 6.0  # expected duration of a look-again goal [s]
    search_wait: float = 0.5  # after arriving at a search goal, wait this long for a detection [s]
    # --- home
    home_tolerance: float = 0.1  # xy tolerance of home goals [m]
    home_deeper: float = 0.1  # a home goal re-sent without a goal in flight is this much deeper in [m]
    home_deeper_again: float = 0.15  # ... and after arriving undelivered, this much [m]
    home_expected: float = 10.0  # expected duration of such a re-sent home goal [s]
    # --- exploring (and, with a complete belief, waiting)
    explore_tolerance: float = 0.25  # xy tolerance of a viewpoint goal [m]
    unseen_age: float = 999.0  # the age of every cell without coverage from the shared map [s]
    fallback_viewpoint: tuple[float, float, float] = (-1.0, 0.0, 0.0)  # x [m], y [m], yaw [rad] when none is chosen
    wait_x: float = -2.8  # with nothing hidden, idle robots wait at x <= this [m] ...
    wait_y_limit: float = 2.0  # ... within |y| <= this [m]
    wait_tolerance: float = 0.3  # xy tolerance of that goal [m]
    wait_expected: float = 20.0  # expected duration of that goal [s]
    # --- prospecting for the dearest colour
    # While no item of the dearest colour is known, one robot picks up a cheap item and explores
    # that colour's zone with it (so that the first dear item found is swapped for at once).
    prospect_min_remaining: float = 120.0  # only when at least this much mission time is left [s]
    prospect_limit: float = 90.0  # for at most this long [s]
    prospect_done: float = 0.1  # until less than this share of the zone is stale ...
    prospect_min_time: float = 30.0  # ... after at least this long (merged blobs may hide a cluster in a seen zone) [s]
    prospect_stale_age: float = 60.0  # a zone cell not seen for this long is stale [s]
    # --- own camera
    frame_wait: float = FRAME_WAIT  # a camera frame may wait this long for the pose at its stamp [s]
    pending_frames: int = 5  # at most this many frames wait for their pose
    # --- keep-outs while holding
    keep_out_radius: float = 0.24  # around each cheaper item a holding robot must not drive over (pickup radius + path error) [m]
    keep_out_period: float = 1.0  # how often the keep-outs of a running goal are checked against the map [s]
    keep_out_max: int = 64  # at most this many keep-outs per goal, the nearest [count]
    keep_out_known: float = 0.08  # a hazard this near a goal's keep-out is already covered [m]
    keep_out_margin: float = 0.1  # a hazard this much beyond the radius from the plan needs a keep-out [m]
    # --- heartbeat
    state_period: float = 0.5  # FleetState heartbeat [s]
    plan: PlanParams = field(default_factory=PlanParams)


@dataclass
class Target:
    """The item being approached: id, colour, the estimate [m] with its covariance, and why."""

    item_id: int
    colour: Colour
    x: float
    y: float
    cov: np.ndarray
    purpose: Purpose
    predicted: bool = False
    own_seen: float = -math.inf  # stamp of the newest own detection fused [s]
    search_left: int = 0  # looks from further back left after the sweep
    looks_left: int = 0  # viewpoints left round a predicted respawn's cluster
    sweep: list[tuple[float, float]] | None = None  # points left to sweep after a miss [m]
    arrived_at: float | None = None  # when its goal was reached [s]


@dataclass
class Goal:
    """The navigation goal in flight."""

    goal: NavGoal
    kind: GoalKind
    sent_at: float
    accepted: bool = False
    expected: float = 30.0  # [s]
