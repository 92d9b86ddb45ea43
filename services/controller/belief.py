"""What a fleet robot believes about the arena: the items it may plan with, who was granted which,
its peers' states and poses, how fresh all that is, and the refinement of the target's estimate.

`FleetStrategy` (services.controller.fleet) makes every decision from a `Belief` and never reads
an input message itself. Two beliefs exist: `SharedMapBelief` here (the world model's fused map
and coverage, grants by the world model, this robot's own camera frames for the target and for a
local model while the shared map is stale) and `TruthBelief` (services.controller.oracle: the
simulator's ground truth, for benchmarks only).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from pydantic import BaseModel

from bus_schema import keys
from bus_schema.messages import (
    ITEM_VALUES,
    Colour,
    FleetState,
    ItemHolders,
    ItemList,
    NavPlan,
    RobotPose,
    WorldCoverage,
    WorldItems,
)
from services.controller.fleet_plan import ItemView
from services.controller.fleet_types import TOP, FleetParams, Target
from services.controller.strategy import Snapshot
from services.mapping import camera
from services.mapping.fusion import WorldModel, fuse_estimates
from services.mapping.history import frame_pose
from services.nav.pose_history import PoseHistory

Inputs = Mapping[str, tuple[str, type[BaseModel]]]
Frame = list[tuple[camera.Measurement, Colour]]  # this robot's newest camera frame, measured

# The inputs every belief reads: peers' FleetStates, the holders, the others' poses at 10 Hz and
# this robot's own navigation plan.
COMMON_INPUTS: dict[str, tuple[str, type[BaseModel]]] = {
    "fleet": (keys.ALL_FLEET_STATES, FleetState),
    "holders": (keys.ITEM_HOLDERS, ItemHolders),
    "poses": (keys.ALL_POSES_10HZ, RobotPose),  # the others', for occlusions at the 10 Hz frames
    "plans": (keys.ALL_PLANS, NavPlan),
}


def robot_of_key(key: str) -> str | None:
    """The robot id of a per-robot key such as `robot2/pose_10hz` (None when it names no robot)."""
    robot = key.split("/")[-2] if "/" in key else ""
    return robot if robot.startswith("robot") else None


@dataclass(frozen=True)
class Claims:
    """This robot's side of the claims: the ids it wants, those it was granted, and since when it
    has been waiting for a grant (None when it is not waiting)."""

    want: list[int]
    claimed: list[int]
    claiming_since: float | None


class Belief(ABC):
    """Items, grants, peers, freshness and refinement, as one robot believes them.

    A belief is fed every snapshot (`ingest`) and then asked. `items` / `granted` / `map_stamp`
    are the current map; `fresh` says whether it may be trusted; while it may not, `plannable`
    falls back to the local model of this robot's own detections (`local`).
    """

    inputs: ClassVar[Inputs]  # the strategy inputs this belief reads (see Strategy.extra_inputs)
    complete: ClassVar[bool] = False  # nothing is hidden: no exploring nor prospecting, wait instead
    warning: ClassVar[str | None] = None  # logged once at the first step

    def __init__(self, robot: str, params: FleetParams, *, focal_length: float) -> None:
        self.robot = robot
        self.params = params
        self.focal_length = focal_length
        self.history = PoseHistory()
        self.local = WorldModel(coverage=False)
        self.map_stamp = -math.inf
        self.items: list[ItemView] = []
        self.granted: dict[int, str] = {}
        self.peers: dict[str, FleetState] = {}
        self.peer_poses: dict[str, RobotPose] = {}
        self.plan_msg: NavPlan | None = None
        self.coverage: WorldCoverage | None = None
        self.frame_stamp = -math.inf  # stamp of the newest own frame measured [s]

    # --- feeding --------------------------------------------------------------------------------

    def ready(self, snap: Snapshot) -> bool:
        """Whether the robot may act at all on this snapshot."""
        return True

    def ingest(self, snap: Snapshot, claims: Claims) -> None:
        if snap.pose is not None and snap.pose.localised:
            self.history.add(snap.pose.stamp, (snap.pose.x, snap.pose.y, snap.pose.yaw))
        self._ingest_map(snap)
        extras = snap.extras
        for msg in extras.get("fleet", {}).values():
            if isinstance(msg, FleetState):
                self.peers[msg.robot_id] = msg
        for key, msg in extras.get("poses", {}).items():
            robot = robot_of_key(key)
            if isinstance(msg, RobotPose) and robot is not None:
                self.peer_poses[robot] = msg
        for key, msg in extras.get("plans", {}).items():
            if isinstance(msg, NavPlan) and key.endswith(keys.nav_plan(self.robot)):
                self.plan_msg = msg
        self._ingest_claims(snap, claims)

    @abstractmethod
    def _ingest_map(self, snap: Snapshot) -> None:
        """Take the newest map (items, and grants when the map carries them)."""

    @abstractmethod
    def _ingest_claims(self, snap: Snapshot, claims: Claims) -> None:
        """Settle the grants, when the map does not carry them, from this robot's claims."""

    @abstractmethod
    def own_frame(self, snap: Snapshot) -> Frame:
        """Measurements of this robot's newest camera frame (empty when none is new)."""

    def holder_colour(self, snap: Snapshot) -> Colour | None:
        """The colour item_holders says this robot holds."""
        for msg in snap.extras.get("holders", {}).values():
            if isinstance(msg, ItemHolders):
                for h in msg.data:
                    if h.robot_id == self.robot:
                        return h.item_colour if h.holding_item else None
        return None

    def on_holding(self, now: float, x: float, y: float, before: Colour | None, colour: Colour | None) -> None:
        """This robot at (x, y) [m] went from holding `before` to holding `colour`: a pickup, a
        swap or a delivery, as the local model must know."""
        if before is None and colour is not None:
            self.local.on_pickup(self.robot, now, x, y, colour)
        elif before is not None and colour is not None:
            self.local.on_swap(self.robot, now, x, y, dropped=before, picked=colour)
        elif before is not None and colour is None:
            self.local.on_delivery(self.robot, now, before)

    def exact_held_cluster(self) -> tuple[float, float] | None:
        """The held item's respawn cluster centre when this belief knows it exactly."""
        return None

    # --- asking ---------------------------------------------------------------------------------

    def fresh(self, now: float) -> bool:
        return now - self.map_stamp <= self.params.map_stale

    def plannable(self, now: float, excluded: Mapping[int, float]) -> list[ItemView]:
        """Items this robot may plan with: the map minus others' grants (or, while the map is
        stale, its own local model), minus the excluded ones."""
        if self.fresh(now):
            items = [i for i in self.items if self.granted.get(i.item_id) in (None, self.robot)]
        else:
            items = [
                ItemView(t.track_id, t.colour, t.value, t.x, t.y, t.sigma, t.cluster, t.predicted) for t in self.local.snapshot()
            ]
        return [i for i in items if excluded.get(i.item_id, -math.inf) <= now]

    def find(self, item_id: int) -> ItemView | None:
        return next((i for i in self.items if i.item_id == item_id), None)

    def local_item(self, item_id: int) -> ItemView | None:
        local = self.local.tracks.get(item_id)
        if local is None:
            return None
        return ItemView(local.track_id, local.colour, local.value, local.x, local.y, local.sigma, local.cluster, local.predicted)

    def others_xy(self) -> list[tuple[float, float]]:
        return [(p.x, p.y) for r, p in self.peer_poses.items() if r != self.robot]

    def fresh_peers(self, now: float) -> list[FleetState]:
        """The other robots' states newer than `peer_fresh`."""
        return [s for r, s in self.peers.items() if r != self.robot and now - s.stamp < self.params.peer_fresh]

    def top_known(self) -> bool:
        """Whether any item of the dearest colour is known."""
        return any(i.colour is TOP for i in self.items) or any(t.colour is TOP for t in self.local.snapshot())

    def coverage_ages(self, cells: int) -> np.ndarray | None:
        """Seconds since each coverage cell was last seen, from the shared map (None without one)."""
        if self.coverage is not None and self.coverage.width * self.coverage.height == cells:
            return np.asarray(self.coverage.age, dtype=np.float64)
        return None

    def heir(self, t: Target) -> ItemView | None:
        """An item of the target's colour not granted to another robot, where the target was."""
        radius = self.params.heir_radius_predicted if t.predicted else self.params.heir_radius
        near = [
            i for i in self.items
            if i.colour == t.colour and self.granted.get(i.item_id) in (None, self.robot)
            and math.hypot(i.x - t.x, i.y - t.y) <= radius
        ]  # fmt: skip
        return min(near, key=lambda i: math.hypot(i.x - t.x, i.y - t.y), default=None)

    def hazards(self, holding: Colour | None, skip: int) -> list[tuple[float, float]]:
        """Items a robot holding `holding` must not drive over: any of another colour (the arena
        would swap) that is cheaper than the held one, except item `skip` (the target)."""
        if holding is None:
            return []
        value = ITEM_VALUES[holding]
        return [(i.x, i.y) for i in self.items if i.colour != holding and i.value < value
                and i.item_id != skip and not i.predicted]  # fmt: skip

    def refine(self, t: Target, frame: Frame, now: float) -> bool:
        """Fuse own detections of the target's colour near its estimate into it, or else take a
        moved map estimate once no own detection is recent; True when the estimate moved."""
        p = self.params
        moved = False
        gate = max(p.gate, p.gate_sigmas * math.sqrt(float(np.max(np.linalg.eigvalsh(t.cov)))))
        if t.predicted:
            gate = p.predicted_gate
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
                mean, t.cov = fuse_estimates(np.array([t.x, t.y]), t.cov, np.array([best.x, best.y]), best.cov)
                t.x, t.y = float(mean[0]), float(mean[1])
            t.own_seen = self.frame_stamp
            moved = True
        elif self.fresh(now):
            item = self.find(t.item_id)
            if (
                item is not None
                and not item.predicted
                and now - t.own_seen > p.own_seen_hold
                and (math.hypot(item.x - t.x, item.y - t.y) > p.map_move_min or t.predicted)
            ):
                t.x, t.y, t.predicted = item.x, item.y, False
                t.cov = np.eye(2) * max(item.sigma, p.map_sigma_min) ** 2
                moved = True
        return moved


class SharedMapBelief(Belief):
    """The fleet's belief: the world model's fused map (grants included) and coverage, refined by
    this robot's own camera, with a local model of its own detections while the map is stale."""

    inputs: ClassVar[Inputs] = {
        "world": (keys.WORLD_ITEMS, WorldItems),
        "coverage": (keys.WORLD_COVERAGE, WorldCoverage),
        **COMMON_INPUTS,
    }

    def __init__(self, robot: str, params: FleetParams, *, focal_length: float) -> None:
        super().__init__(robot, params, focal_length=focal_length)
        self.last_frame = -math.inf
        self.pending_frames: list[ItemList] = []

    def _ingest_map(self, snap: Snapshot) -> None:
        for msg in snap.extras.get("world", {}).values():
            if isinstance(msg, WorldItems) and msg.stamp > self.map_stamp:
                self.map_stamp = msg.stamp
                self.items = [
                    ItemView(i.item_id, i.colour, i.value, i.x, i.y, i.sigma, (i.cluster_x, i.cluster_y), i.predicted)
                    for i in msg.items
                ]
                self.granted = {i.item_id: i.claimed_by for i in msg.items if i.claimed_by is not None}
        for msg in snap.extras.get("coverage", {}).values():
            if isinstance(msg, WorldCoverage):
                self.coverage = msg

    def _ingest_claims(self, snap: Snapshot, claims: Claims) -> None:
        pass  # the world model grants, and the map carries its grants

    def own_frame(self, snap: Snapshot) -> Frame:
        """Measurements of this robot's camera frames (once per frame), also fed to the local
        model. A frame newer than the newest pose waits (up to `frame_wait` [s]) for the pose at
        its stamp: the pose comes through its own service and may trail the camera."""
        items: ItemList | None = snap.items
        if items is not None and items.stamp > self.last_frame:
            self.last_frame = items.stamp
            self.pending_frames.append(items)
        out: Frame = []
        keep: list[ItemList] = []
        for frame in self.pending_frames:
            pose, waits = frame_pose(self.history, frame.stamp, snap.now, wait=self.params.frame_wait)
            if pose is None:
                if waits:
                    keep.append(frame)
                continue
            self.local.observe(self.robot, frame.stamp, pose, frame.items, other_robots=self.others_xy(), f=self.focal_length)
            out = [(camera.measure(pose, item, self.focal_length), item.colour) for item in frame.items]
            self.frame_stamp = frame.stamp
        self.pending_frames = keep[-self.params.pending_frames :]
        return out
