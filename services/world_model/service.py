"""`world_model`: the fleet's shared item map on `world/items` (10 Hz) and camera coverage on
`world/coverage` (1 Hz), fused from every robot's detections and poses, kept exact by
item_holders events, and the arbiter of the robots' claims (`*/fleet/state`).

One process rather than a replica in every controller: the map is fused once (the machine has
two cores), every robot and the recorder see the same map, and claims need a single arbiter to
be exclusive. It is a paced participant at the camera rate so the map never lags sim time at
`--speed max`. Controllers fall back on their own detections while the map is stale, so a
restart of this service (by the runner) costs coordination for a moment, never the mission.
Under any strategy other than `fleet` it only holds its liveliness token.
"""

from __future__ import annotations

import asyncio
import logging
import math
from dataclasses import dataclass, field
from typing import TypeVar

from pydantic import BaseModel

from bus_schema import keys, world
from bus_schema.bus import Bus, Envelope, Inbox
from bus_schema.clock import Clock
from bus_schema.messages import (
    Colour,
    FleetState,
    ItemHolders,
    ItemList,
    RobotPose,
    WorldCoverage,
    WorldItem,
    WorldItems,
)
from bus_schema.params import ParamServer
from services.mapping.fusion import WorldModel
from services.mapping.history import frame_pose
from services.nav.pose_history import PoseHistory
from services.world_model import params as wm_params

log = logging.getLogger("auro.world_model")

PERIOD = 1.0 / world.CAMERA_RATE  # [sim s]: a tick per camera frame


@dataclass(frozen=True)
class WorldModelSettings:
    """robots: fleet size; strategy: the controllers' (anything but fleet idles); with_obstacles:
    occlusion by the four obstacles; params: the `world_model` section, served and live."""

    robots: int
    strategy: str = world.DEFAULT_STRATEGY
    with_obstacles: bool = True
    params: ParamServer = field(default_factory=lambda: ParamServer(wm_params.SECTION, wm_params.Section()))


class WorldModelService:
    def __init__(self, bus: Bus, settings: WorldModelSettings) -> None:
        self.bus = bus
        self.settings = settings
        self.robots = world.robot_ids(settings.robots)
        section = settings.params.current
        self.model = WorldModel(wm_params.fusion_params(section), with_obstacles=settings.with_obstacles)
        self.timing = wm_params.service_params(section)
        settings.params.watch(self._retune)
        self.poses = {r: PoseHistory() for r in self.robots}
        self.pending: dict[str, list[ItemList]] = {r: [] for r in self.robots}
        self.holding: dict[str, tuple[bool, str | None]] = {}
        self.frames = 0
        self.events = 0

    def _retune(self, section: BaseModel) -> None:
        """A live parameter changed (param/set): each is read at its next use."""
        self.model.params = wm_params.fusion_params(section)
        self.timing = wm_params.service_params(section)

    def on_pose(self, robot: str, env: Envelope[RobotPose]) -> None:
        m = env.msg
        if m.localised:
            self.poses[robot].add(m.stamp, (m.x, m.y, m.yaw))

    def _others(self, robot: str, stamp: float) -> list[tuple[float, float]]:
        out = []
        for r in self.robots:
            if r == robot:
                continue
            p = self.poses[r].at(stamp, slack=0.5) or self.poses[r].latest()
            if p is not None:
                # The body is centred behind the origin.
                out.append((p[0] + world.BODY_OFFSET_X * math.cos(p[2]), p[1] + world.BODY_OFFSET_X * math.sin(p[2])))
        return out

    def on_detections(self, robot: str, msg: ItemList, now: float) -> None:
        self.pending[robot].append(msg)
        keep: list[ItemList] = []
        for frame in sorted(self.pending[robot], key=lambda m: m.stamp):
            pose, waits = frame_pose(self.poses[robot], frame.stamp, now, wait=self.timing.pose_wait)
            if waits:
                keep.append(frame)
                continue
            if pose is None:
                continue
            self.model.observe(robot, frame.stamp, pose, frame.items, other_robots=self._others(robot, frame.stamp))
            self.frames += 1
        self.pending[robot] = keep

    def on_holders(self, msg: ItemHolders) -> None:
        for h in msg.data:
            if h.robot_id not in self.poses:
                continue
            now = (h.holding_item, h.item_colour.value if h.item_colour else None)
            before = self.holding.get(h.robot_id)
            self.holding[h.robot_id] = now
            if before is None or before == now:
                continue
            pose = self.poses[h.robot_id].at(msg.stamp, slack=0.5) or self.poses[h.robot_id].latest()
            if pose is None:
                continue
            x, y = pose[0], pose[1]
            self.events += 1
            if not before[0] and h.holding_item and h.item_colour is not None:
                tid = self.model.on_pickup(h.robot_id, msg.stamp, x, y, h.item_colour)
                log.info("%s picked up %s at (%.2f, %.2f): track %s", h.robot_id, h.item_colour.value, x, y, tid)
            elif before[0] and h.holding_item and h.item_colour is not None and before[1] is not None:
                tid = self.model.on_swap(h.robot_id, msg.stamp, x, y, dropped=Colour(before[1]), picked=h.item_colour)
                log.info("%s swapped %s for %s at (%.2f, %.2f): dropped track %s", h.robot_id, before[1],
                         h.item_colour.value, x, y, tid)  # fmt: skip
            elif before[0] and not h.holding_item and before[1] is not None:
                tid = self.model.on_delivery(h.robot_id, msg.stamp, Colour(before[1]))
                ghost = self.model.tracks.get(tid) if tid is not None else None
                where = f" in the cluster at ({ghost.cluster[0]:.0f}, {ghost.cluster[1]:.0f})" if ghost is not None else ""
                log.info("%s delivered %s: respawn predicted as track %s%s", h.robot_id, before[1], tid, where)

    def on_fleet_state(self, msg: FleetState) -> None:
        self.model.update_claims(msg.robot_id, msg.stamp, msg.want, msg.claimed)

    def items_message(self, now: float) -> WorldItems:
        grants = self.model.arbitrate(now)
        items = [
            WorldItem(
                item_id=t.track_id, colour=t.colour, value=t.value,
                x=min(max(t.x, -9.9), 9.9), y=min(max(t.y, -9.9), 9.9),
                sigma=min(max(t.sigma, self.model.params.sigma_floor), 9.9), observations=t.observations,
                last_seen=max(t.last_seen, 0.0), cluster_x=t.cluster[0], cluster_y=t.cluster[1],
                predicted=t.predicted, claimed_by=grants.get(t.track_id),
            )
            for t in self.model.snapshot()[:512]
        ]  # fmt: skip
        return WorldItems(stamp=now, items=items)

    def coverage_message(self, now: float) -> WorldCoverage | None:
        cov = self.model.coverage
        if cov is None:
            return None
        return WorldCoverage(
            stamp=now, origin_x=cov.origin[0], origin_y=cov.origin[1], resolution=cov.resolution,
            width=cov.width, height=cov.height, age=cov.ages(now),
        )  # fmt: skip


S = TypeVar("S", ItemHolders, ItemList)


def _split_due(received: list[S], now: float) -> tuple[list[S], list[S]]:
    """(the messages stamped at or before `now` [s], the later ones), each in arrival order."""
    return [m for m in received if m.stamp <= now + 1e-6], [m for m in received if m.stamp > now + 1e-6]


async def run(bus: Bus, settings: WorldModelSettings, stop: asyncio.Event) -> None:
    if settings.strategy != "fleet":
        log.info("strategy %s does not use the shared world model: idle", settings.strategy)
        await stop.wait()
        return
    service = WorldModelService(bus, settings)
    # Every input is used at the 10 Hz ticks only: it waits in one inbox (no wake-up per sample)
    # that each tick drains first.
    inbox = Inbox()
    # Poses drain first, so a frame finds the pose at its stamp; camera frames come at multiples of
    # 0.1 s, so the 10 Hz poses are all it needs.
    for r in service.robots:
        bus.latest(keys.pose_10hz(r), RobotPose, inbox=inbox).on_update.append(lambda env, r=r: service.on_pose(r, env))  # type: ignore[misc]
    detections = {r: bus.reliable(keys.items(r), ItemList, maxsize=64, inbox=inbox) for r in service.robots}
    holders = bus.reliable(keys.ITEM_HOLDERS, ItemHolders, maxsize=256, inbox=inbox)
    fleet = bus.reliable(keys.ALL_FLEET_STATES, FleetState, maxsize=256, inbox=inbox)
    # It follows (`PaceAck.follows`): the simulator reads none of its outputs, and each tick reads
    # its inputs by stamp (below), so in the lock step the world may step on while it ticks.
    clock = Clock(bus, participant="world_model", follows=True)
    log.info("world model up for %d robot(s); waiting for the clock", settings.robots)
    await clock.wait_started()
    next_coverage = 0.0
    next_stats = service.timing.stats_period
    later_states: list[FleetState] = []  # received, stamped at or after the present tick
    # Holders and frames stamped after the present tick wait for the tick of their time.
    later_holders: list[ItemHolders] = []
    later_frames: dict[str, list[ItemList]] = {r: [] for r in service.robots}
    async for now in clock.every(PERIOD):
        if stop.is_set():
            break
        inbox.drain()
        while (env := holders.get_nowait()) is not None:
            later_holders.append(env.msg)
        due, later_holders = _split_due(later_holders, now)
        for held in due:
            service.on_holders(held)
        for r, sub in detections.items():
            while (frame := sub.get_nowait()) is not None:
                later_frames[r].append(frame.msg)
            frames, later_frames[r] = _split_due(later_frames[r], now)
            got = False
            for item_list in frames:
                service.on_detections(r, item_list, now)
                got = True
            if not got and service.pending[r]:
                service.pending[r], old = [], service.pending[r]
                for m in old:
                    service.on_detections(r, m, now)
        # The controllers tick at the same stamps: their states count from the tick after theirs.
        while (fenv := fleet.get_nowait()) is not None:
            later_states.append(fenv.msg)
        for state in [m for m in later_states if m.stamp < now - 1e-6]:
            later_states.remove(state)
            service.on_fleet_state(state)
        bus.publish(keys.WORLD_ITEMS, service.items_message(now))
        if now >= next_coverage:
            msg = service.coverage_message(now)
            if msg is not None:
                bus.publish(keys.WORLD_COVERAGE, msg)
            next_coverage = now + service.timing.coverage_period
        if now >= next_stats:
            next_stats = now + service.timing.stats_period
            tracks = service.model.snapshot()
            log.info("%d frames, %d events, %d tracks (%d predicted), %d grants", service.frames, service.events,
                     len(tracks), sum(t.predicted for t in tracks), len(service.model.grants))  # fmt: skip
