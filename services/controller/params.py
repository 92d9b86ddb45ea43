"""The controller's section of the parameters file: the mission timing of every strategy, and each
strategy's own tuning numbers (`fleet` and `fleet_plan`: `FleetParams`, `PlanParams`, read by the
fleet and the oracle strategies; `oracle`: `OracleParams`; `seed`: `SeedParams`). Everything is
read once at start, when the strategy is built (none is live). `FleetParams.fallback_viewpoint`,
a point of the arena rather than a number, stays in the code."""

from __future__ import annotations

import dataclasses

from pydantic import BaseModel

from bus_schema.params import apply, group, group_model, section_model, spec
from services.controller.fleet_plan import PlanParams
from services.controller.fleet_types import FleetParams
from services.controller.oracle import OracleParams
from services.controller.seed import SeedParams
from services.controller.service import ControllerSettings

SECTION = "controller"

Mission = group_model("ControllerMissionGroup", ControllerSettings, {
    "return_time": spec("s", 0.0, 1e6, "sim time after which robots go home for good (the report's 300 s)"),
    "nav_timeout": spec("s", 0.1, 1e4, "cancel a navigation goal after this long (the report's 30 s)"),
    "query_timeout": spec("s", 0.05, 60.0, "wall time to wait for a service's answer"),
    "goal_timeout": spec("s", 0.05, 60.0, "wall time to wait for the navigator's answer to a goal"),
    "state_period": spec("s", 0.05, 60.0, "FsmState heartbeat"),
})  # fmt: skip

# The descriptions are FleetParams' own comments (services/controller/fleet_types.py).
Fleet = group_model("ControllerFleetGroup", FleetParams, {
    # the shared map and claims
    "map_stale": spec("s", 0.1, 60.0, "the shared map (or the truth) counts as lost after this long without an update"),
    "claim_timeout": spec("s", 0.05, 60.0, "give up waiting for a grant after this long"),
    "event_map_lag": spec("s", 0.0, 5.0, "after a holding change, wait for a map stamped at least this much later"),
    "event_map_wait": spec("s", 0.0, 10.0, "... but for at most this long"),
    "peer_fresh": spec("s", 0.1, 60.0, "a peer's FleetState older than this is ignored (lanes, viewpoints, prospecting)"),
    # goals
    "arena_margin": spec("m", 0.0, 1.0, "goals are clamped this far inside the arena interior"),
    "goal_tolerance": spec("m", 0.01, 1.0, "default xy tolerance of a goal"),
    "yaw_tolerance": spec("rad", 0.01, 3.14, "yaw tolerance of every goal"),
    "goal_expected": spec("s", 0.1, 600.0, "default expected duration of a goal"),
    "leg_timeout_factor": spec("", 1.0, 20.0, "a leg is abandoned after its expected time times this ..."),
    "leg_timeout_slack": spec("s", 0.0, 600.0, "... plus this"),
    # deciding
    "initial_rate": spec("points/s", 0.0, 10.0, "going rate before the first free decision"),
    "min_going_rate": spec("points/s", 0.0, 10.0, "the going rate never drops below this"),
    "replan_period": spec("s", 0.01, 60.0, "re-evaluate options while exploring (twice this while approaching)"),
    "switch_gain": spec("", 1.0, 10.0, "a new option must beat the current one's score by this factor"),
    "exclude_time": spec("s", 0.0, 600.0, "a failed item is left alone this long"),
    # approaching an item
    "item_tolerance": spec("m", 0.01, 0.15, "item goal xy tolerance (a pickup needs the origin within 0.15 m)"),
    "resend_distance": spec("m", 0.0, 1.0, "re-send an item goal when its estimate moved this far ..."),
    "resend_period": spec("s", 0.01, 10.0, "... at most this often"),
    "arrive_grace": spec("s", 0.0, 10.0, "wait this long for item_holders after arriving"),
    "predicted_grace_factor": spec("", 1.0, 10.0, "... times this at a predicted respawn (a few frames of the whole cluster)"),
    "gate": spec("m", 0.01, 2.0, "own-detection match radius around the target estimate, at least"),
    "gate_sigmas": spec("", 0.0, 10.0, "... or this many standard deviations of the estimate"),
    "predicted_gate": spec("m", 0.01, 2.0, "own-detection match radius around a predicted respawn's cluster centre"),
    "own_seen_hold": spec("s", 0.0, 10.0, "the map may move the target only this long after an own detection"),
    "map_move_min": spec("m", 0.0, 1.0, "... and only when it differs by more than this"),
    "map_sigma_min": spec("m", 0.001, 1.0, "floor of the standard deviation taken from the map on such a move"),
    "target_sigma_min": spec("m", 0.001, 1.0, "floor of a new target's standard deviation"),
    "heir_radius": spec("m", 0.0, 2.0, "a map item of the target's colour this near continues a vanished target"),
    "heir_radius_predicted": spec("m", 0.0, 2.0, "... around a predicted respawn"),
    # predicted respawns
    "view_distance": spec("m", 0.3, 3.0, "a predicted respawn is looked for from this far from its cluster centre"),
    "respawn_looks": spec("", 1, 8, "from up to this many viewpoints round the cluster"),
    "look_turn": spec("rad", 0.0, 3.14, "each further viewpoint is this far round the cluster from the last"),
    "look_tolerance": spec("m", 0.01, 1.0, "xy tolerance of a viewpoint goal"),
    "look_expected": spec("s", 0.1, 600.0, "expected duration of a further viewpoint's goal"),
    # searching after a missed pickup
    "search_tries": spec("", 0, 8, "looks from further back after the sweep"),
    "sweep_step": spec("m", 0.0, 1.0, "how far from a missed item's estimate the sweep goes"),
    "sweep_tolerance": spec("m", 0.01, 1.0, "xy tolerance of a sweep goal"),
    "sweep_expected": spec("s", 0.1, 600.0, "expected duration of a sweep goal"),
    "search_back_odd": spec("m", 0.0, 3.0, "back-off distance of the odd-numbered looks"),
    "search_back_even": spec("m", 0.0, 3.0, "back-off distance of the even-numbered looks"),
    "search_turn": spec("rad", 0.0, 3.14, "the even-numbered looks are turned by this"),
    "search_tolerance": spec("m", 0.01, 1.0, "xy tolerance of a look-again goal"),
    "search_expected": spec("s", 0.1, 600.0, "expected duration of a look-again goal"),
    "search_wait": spec("s", 0.0, 10.0, "after arriving at a search goal, wait this long for a detection"),
    # home
    "home_tolerance": spec("m", 0.01, 1.0, "xy tolerance of home goals"),
    "home_deeper": spec("m", 0.0, 1.0, "a home goal re-sent without a goal in flight is this much deeper in"),
    "home_deeper_again": spec("m", 0.0, 1.0, "... and after arriving undelivered, this much"),
    "home_expected": spec("s", 0.1, 600.0, "expected duration of such a re-sent home goal"),
    # exploring (and, with a complete belief, waiting)
    "explore_tolerance": spec("m", 0.01, 1.0, "xy tolerance of a viewpoint goal"),
    "unseen_age": spec("s", 0.0, 1e4, "the age of every cell without coverage from the shared map"),
    "wait_x": spec("m", -3.9, 3.9, "with nothing hidden, idle robots wait at x <= this ..."),
    "wait_y_limit": spec("m", 0.0, 3.9, "... within |y| <= this"),
    "wait_tolerance": spec("m", 0.01, 1.0, "xy tolerance of that goal"),
    "wait_expected": spec("s", 0.1, 600.0, "expected duration of that goal"),
    # prospecting for the dearest colour
    "prospect_min_remaining": spec("s", 0.0, 1e6, "prospect (carry a cheap item while exploring the dearest colour's zone) "
                                   "only when at least this much mission time is left"),
    "prospect_limit": spec("s", 0.0, 1e4, "prospect for at most this long"),
    "prospect_done": spec("", 0.0, 1.0, "prospect until less than this share of the zone is stale ..."),
    "prospect_min_time": spec("s", 0.0, 1e4, "... after at least this long (merged blobs may hide a cluster in a seen zone)"),
    "prospect_stale_age": spec("s", 0.0, 1e4, "a zone cell not seen for this long is stale"),
    # own camera
    "frame_wait": spec("s", 0.0, 5.0, "a camera frame may wait this long for the pose at its stamp"),
    "pending_frames": spec("", 1, 100, "at most this many frames wait for their pose"),
    # keep-outs while holding
    "keep_out_radius": spec("m", 0.01, 1.0, "around each cheaper item a holding robot must not drive over "
                            "(pickup radius + path error)"),
    "keep_out_period": spec("s", 0.01, 60.0, "how often the keep-outs of a running goal are checked against the map"),
    "keep_out_max": spec("count", 0, 64, "at most this many keep-outs per goal, the nearest (NavGoal's limit is 64)"),
    "keep_out_known": spec("m", 0.0, 1.0, "a hazard this near a goal's keep-out is already covered"),
    "keep_out_margin": spec("m", 0.0, 1.0, "a hazard this much beyond the radius from the plan needs a keep-out"),
    # heartbeat
    "state_period": spec("s", 0.05, 60.0, "FleetState heartbeat"),
})  # fmt: skip

FleetPlan = group_model("ControllerFleetPlanGroup", PlanParams, {
    "speed": spec("m/s", 0.01, 0.26, "average driving speed, for travel-time estimates"),
    "detour": spec("", 1.0, 5.0, "path length over straight distance"),
    "start_cost": spec("s", 0.0, 60.0, "acceleration, turning and goal settling per leg"),
    "pickup_cost": spec("s", 0.0, 60.0, "final approach per item"),
    "search_cost": spec("s", 0.0, 120.0, "extra time to find a predicted respawn"),
    "sigma_cost": spec("s/m", 0.0, 1000.0, "extra time per metre of position uncertainty"),
    "upgrade_weight": spec("", 0.0, 10.0, "share of an upgrade's future saving counted as its bonus"),
    "saturation": spec("count", 0, 100, "dear items already near home beyond which an upgrade's bonus shrinks"),
    "min_rate": spec("points/s", 0.0, 10.0, "below this rate exploring beats every known option"),
})  # fmt: skip

Oracle = group_model("ControllerOracleGroup", OracleParams, {
    "claim_settle": spec("s", 0.0, 10.0, "a robot takes an item nobody else wants only after wanting it this long"),
    "peer_stale": spec("s", 0.1, 60.0, "a robot's FleetState older than this no longer holds claims"),
})  # fmt: skip

Seed = group_model("ControllerSeedGroup", SeedParams, {
    "item_tolerance": spec("m", 0.01, 0.15, "xy tolerance of item goals (a pickup needs the origin within 0.15 m)"),
    "goal_tolerance": spec("m", 0.01, 1.0, "xy tolerance of home and search goals (Nav2's default)"),
    "detection_max_age": spec("s", 0.01, 60.0, "detections older than this are not used"),
    "query_retries": spec("", 0, 20, "retries of an unanswered query before falling back"),
    "backoff": spec("s", 0.0, 60.0, "first retry delay, doubling up to backoff_max"),
    "backoff_max": spec("s", 0.0, 600.0, "longest retry delay"),
    "result_timeout": spec("s", 0.1, 600.0, "how long a query result may take before it counts as lost"),
    "cancel_grace": spec("s", 0.1, 600.0, "how long to wait for the final status after a cancel"),
    "feedback_log_period": spec("s", 0.1, 3600.0, "between ETA log lines"),
})  # fmt: skip

Section = section_model("ControllerSection", {
    "mission": Mission, "fleet": Fleet, "fleet_plan": FleetPlan, "oracle": Oracle, "seed": Seed,
})  # fmt: skip


def fleet_params(section: BaseModel) -> FleetParams:
    return apply(FleetParams(), group(section, "fleet"), plan=apply(PlanParams(), group(section, "fleet_plan")))


def oracle_params(section: BaseModel) -> OracleParams:
    return apply(OracleParams(), group(section, "oracle"))


def seed_params(section: BaseModel) -> SeedParams:
    return apply(SeedParams(), group(section, "seed"))


def tuning(section: BaseModel) -> tuple[object, ...]:
    """Every strategy's parameters, for `StrategyContext.tuning` (each strategy takes its own types)."""
    return fleet_params(section), oracle_params(section), seed_params(section)


def settings(base: ControllerSettings, section: BaseModel) -> ControllerSettings:
    return dataclasses.replace(base, **dict(group(section, "mission")), tuning=tuning(section))
