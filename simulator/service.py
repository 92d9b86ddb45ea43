"""`python -m simulator`: the pybullet world on the bus (Gazebo plus the original item manager
and sensors). It owns sim time: it steps at a fixed dt, publishes the clock at the stamps the
paced participants sleep until, and never runs past what the live paced participants allow
(see simulator.pacing). It exits 0 once sim time reaches --duration, after publishing the
final item log, holders and truth.
"""

from __future__ import annotations

import asyncio
import base64
import bisect
import contextlib
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import zenoh

from bus_schema import keys, world
from bus_schema.bus import Bus, Envelope
from bus_schema.codec import DecodeError, decode
from bus_schema.messages import (
    CameraFrame,
    Clock,
    ClusterTruth,
    EStop,
    EStopState,
    Item,
    ItemHolder,
    ItemHolders,
    ItemList,
    ItemLog,
    ItemLogHistory,
    ItemLogHistoryRequest,
    ItemTruth,
    LaserScan,
    MissionInfo,
    Odometry,
    PaceAck,
    RobotTruth,
    SimTruth,
    Teleport,
    TeleportResponse,
    Twist,
)
from simulator.detection import detect_items
from simulator.engine import TOUCH, SimConfig, Simulation
from simulator.items import COLOUR_ORDER
from simulator.pacing import ClockSchedule, PaceGate, WallPacer, follower_lags, participant_name
from simulator.referee import Referee, TruthLog, write_json_atomic

PROCESS = "simulator"
log = logging.getLogger("auro.simulator")

ODOM_RATE = world.ODOM_RATE  # [Hz]
ODOM_LIMIT = 9.99  # [m] odom-frame coordinates are clipped to what the message accepts
TRUTH_RATE = world.TRUTH_RATE  # [Hz]
MISSION_PERIOD = 1.0  # [sim s]
WAIT_POLL = 0.02  # [wall s] re-check period while the pace gate holds the clock
STARTUP_SYNC_TIMEOUT = 5.0  # [wall s] to learn which paced participants are already up
WATCH_PERIOD = 0.02  # [wall s] between checks that the router is still there
REJOIN_TIMEOUT = 5.0  # [wall s] to wait for paced participants to rejoin a restarted router
CLOCK_HEARTBEAT = 0.1  # [sim s] the longest gap between clock samples when nobody awaits one
ITEM_LOG_HISTORY_MAX = 100_000  # item logs kept for late / reconnecting loggers (10 Hz: ~2.8 h)
REFEREE_PERIOD = 5.0  # [sim s] between rewrites of OUT/referee.json


@dataclass(frozen=True)
class Settings:
    robots: int
    seed: int
    duration: float  # [sim s]
    speed: float | None  # target real-time factor; None = as fast as possible
    camera: str
    camera_rate: float  # [Hz]
    odom_noise: float
    obstacles: bool
    lag: float  # [sim s]
    stall_timeout: float  # [wall s]
    publish_frames: bool
    await_participants: int
    await_timeout: float  # [wall s]
    dt: float = 0.01  # [sim s]
    full_frame_render: bool = False  # render mode: render whole frames, not just windows around items
    wait_all: bool = False  # lock step: the world waits for every paced loop (not only the nav planners) to step
    wheel_accel: float = world.DEFAULT_WHEEL_ACCELERATION  # [m/s²] at the wheel rim; 0 = unlimited
    lidar_noise: float = world.DEFAULT_LIDAR_NOISE  # lidar range noise standard deviation [m]; 0 = noiseless
    out: Path | None = None  # where the referee writes referee.json and truth.jsonl; None: nowhere


class Publisher:
    """Turns simulation state into bus messages."""

    def __init__(self, bus: Bus, sim: Simulation, settings: Settings) -> None:
        self.bus = bus
        self.sim = sim
        self.settings = settings
        self._odom_keys = {r: keys.odom(r) for r in sim.robot_ids}
        self._scan_keys = {r: keys.scan(r) for r in sim.robot_ids}
        self._item_keys = {r: keys.items(r) for r in sim.robot_ids}
        self._camera_keys = {r: keys.camera(r) for r in sim.robot_ids}
        self._speed = settings.speed or 0.0
        # Every item log of the mission stays in the publisher's cache, so a logger restarted
        # mid-mission (or cut off by a router restart) recovers the rows it missed.
        self._log_history = min(int(settings.duration / world.ITEM_RULE_PERIOD) + 16, ITEM_LOG_HISTORY_MAX)
        # The same item logs, served on `sim/item_log_history` for a logger whose replay from
        # the cache did not come (the cache's history can lose the race with live samples).
        self.item_logs: list[ItemLog] = []
        # The newest odometry's stamp: input-driven participants (the pose services) must have
        # handled it before the clock may be published.
        self.odom_stamp = 0.0

    def clock(self) -> None:
        # Every step: skip validation, the stamp is ours and finite by construction.
        self.bus.publish(keys.CLOCK, Clock.model_construct(stamp=self.sim.time, speed=self._speed))

    def mission(self) -> None:
        s = self.settings
        self.bus.publish(
            keys.SIM_MISSION,
            MissionInfo(
                stamp=self.sim.time, robots=s.robots, seed=s.seed, duration=s.duration, obstacles=s.obstacles, camera=s.camera,
                input_acks=s.lag == 0.0,  # only the exact lock step waits for them (see `barrier`)
            ),
        )

    def odometry(self) -> None:
        stamp = self.odom_stamp = self.sim.time
        for robot in self.sim.robots:
            x, y, yaw = robot.odom_pose
            if abs(x) > ODOM_LIMIT or abs(y) > ODOM_LIMIT:
                # Only a drifting noisy odometry gets here; a message out of range would be refused.
                x, y = max(-ODOM_LIMIT, min(ODOM_LIMIT, x)), max(-ODOM_LIMIT, min(ODOM_LIMIT, y))
            v, w = robot.twist
            self.bus.publish(
                self._odom_keys[robot.robot_id],
                Odometry(stamp=stamp, x=x, y=y, yaw=yaw, linear_x=v, angular_z=w),
            )

    def scans(self) -> None:
        stamp = self.sim.time
        rmin, rmax = world.LIDAR_RANGE
        for rid in self.sim.robot_ids:
            self.bus.publish(
                self._scan_keys[rid],
                LaserScan(
                    stamp=stamp,
                    angle_min=0.0,
                    angle_increment=2.0 * math.pi / world.LIDAR_SAMPLES,
                    range_min=rmin,
                    range_max=rmax,
                    ranges=self.sim.scan(rid),
                ),
            )

    def detections(self) -> None:
        stamp = self.sim.time
        for rid in self.sim.robot_ids:
            if self.settings.camera == "render":
                # Published frames need the whole image; otherwise windows give the same detections.
                image = self.sim.render(rid) if self.settings.publish_frames else None
                found = detect_items(image) if image is not None else self.sim.detect(rid, not self.settings.full_frame_render)
                if image is not None:
                    ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 80])
                    if ok:
                        self.bus.publish(
                            self._camera_keys[rid],
                            CameraFrame(
                                stamp=stamp,
                                width=world.CAMERA_WIDTH,
                                height=world.CAMERA_HEIGHT,
                                jpeg_base64=base64.b64encode(jpeg.tobytes()).decode("ascii"),
                            ),
                        )
            else:
                found = self.sim.detect_fast(rid)
            items = [Item(x=d.x, y=d.y, diameter=d.diameter, colour=d.colour, value=d.value) for d in found]
            self.bus.publish(self._item_keys[rid], ItemList(stamp=stamp, items=items))

    def item_state(self) -> None:
        stamp = self.sim.time
        rules = self.sim.rules
        holders = []
        for rid in self.sim.robot_ids:
            held = rules.held[rid]
            if held is None:
                holders.append(ItemHolder(robot_id=rid, holding_item=False))
            else:
                item = rules.items[held]
                holders.append(ItemHolder(robot_id=rid, holding_item=True, item_colour=item.colour, item_value=item.value))
        self.bus.publish(keys.ITEM_HOLDERS, ItemHolders(stamp=stamp, data=holders))
        t = rules.tally
        r, g, b = COLOUR_ORDER
        item_log = ItemLog(
            stamp=stamp,
            red_count=t.counts[r],
            green_count=t.counts[g],
            blue_count=t.counts[b],
            total_count=t.total_count,
            red_value=t.values[r],
            green_value=t.values[g],
            blue_value=t.values[b],
            total_value=t.total_value,
        )
        self.item_logs.append(item_log)
        if len(self.item_logs) > 2 * self._log_history:
            del self.item_logs[: -self._log_history]
        self.bus.publish_kept(keys.ITEM_LOG, item_log, self._log_history)

    def item_log_history(self, request: ItemLogHistoryRequest) -> ItemLogHistory:
        """The item logs stamped after `request.after`, oldest first, at most `request.limit`."""
        start = bisect.bisect_right(self.item_logs, request.after, key=lambda m: m.stamp)
        chunk = self.item_logs[start : start + request.limit]
        return ItemLogHistory(items=chunk, more=start + len(chunk) < len(self.item_logs))

    def truth(self) -> None:
        sim = self.sim
        robots = []
        for robot in sim.robots:
            clearance = sim.clearance(robot.robot_id)
            x, y, yaw = robot.pose
            robots.append(
                RobotTruth(
                    robot_id=robot.robot_id,
                    x=x,
                    y=y,
                    yaw=yaw,
                    holding=sim.rules.held[robot.robot_id],
                    in_collision=sim.in_collision(robot.robot_id, clearance),
                    min_clearance=clearance,
                )
            )
        items = [
            ItemTruth(item_id=i.item_id, colour=i.colour, value=i.value, x=i.x, y=i.y, cluster=i.cluster, held_by=i.held_by)
            for i in sim.rules.items
        ]
        clusters = [ClusterTruth(index=c.index, colour=c.colour, x=c.x, y=c.y) for c in sim.rules.clusters]
        truth = SimTruth(stamp=sim.time, robots=robots, items=items, score=sim.rules.score, clusters=clusters)
        self.bus.publish(keys.SIM_TRUTH, truth)


def teleport(sim: Simulation, request: Teleport) -> TeleportResponse:
    """`sim/teleport`: carry a robot to a map pose (`Simulation.teleport`), or refuse with a reason:
    an unknown robot, or a pose where its body would be outside the arena or touch a wall, an
    obstacle or another robot (the robot stays where it was)."""

    def refuse(reason: str) -> TeleportResponse:
        log.warning("teleport refused at sim %.2f s: %s", sim.time, reason)
        return TeleportResponse(accepted=False, reason=reason, stamp=sim.time)

    if request.robot_id not in sim.robot_ids:
        return refuse(f"no robot {request.robot_id} in this simulation ({', '.join(sim.robot_ids)})")
    (x0, x1), (y0, y1) = world.INTERIOR_X, world.INTERIOR_Y
    if not (x0 < request.x < x1 and y0 < request.y < y1):
        return refuse(f"({request.x:.2f}, {request.y:.2f}) is outside the arena")
    robot = sim.robot(request.robot_id)
    before, start, odom, odom_pose = robot.pose, robot.odom.start, robot.odom.pose, robot.odom_pose
    pose = (request.x, request.y, request.yaw)
    sim.teleport(request.robot_id, pose, reset_odometry=request.reset_odometry)
    if robot.distance <= TOUCH:  # measured by the teleport at the new pose
        sim.teleport(request.robot_id, before, reset_odometry=False)
        robot.odom.start, robot.odom.pose, robot.odom_pose = start, odom, odom_pose  # exactly as they were
        return refuse(f"{request.robot_id}'s body at ({request.x:.2f}, {request.y:.2f}, {request.yaw:.2f}) would touch "
                      "a wall, an obstacle or a robot")  # fmt: skip
    log.warning("sim %.2f s: %s teleported from (%.2f, %.2f, %.2f) to (%.2f, %.2f, %.2f), odometry %s", sim.time,
                request.robot_id, *before, *pose, "reset" if request.reset_odometry else "unbroken")  # fmt: skip
    return TeleportResponse(accepted=True, stamp=sim.time)


class Every:
    """Fires at a fixed sim-time period, on the first step at or after each due time."""

    def __init__(self, period: float) -> None:
        self.period = period
        self.due = 0.0

    def __call__(self, now: float) -> bool:
        if now + 1e-9 < self.due:
            return False
        self.due += self.period
        if self.due <= now:
            self.due = now + self.period
        return True


class OrderedInbox:
    """cmd_vel and pace acks reach the event loop in their send order.

    A command and the pace ack a driver sends right after it must reach the event loop in that
    order, or the clock would step past the command's stamp before applying it. Both travel one
    link (driver -> router -> simulator) in order, and both subscriptions (`*/cmd_vel`, `pace/*`,
    remote origin only) are handed over on zenoh's receiving thread (`Bus.hand_over`), which runs
    the callbacks of one sample after another, into the one queue the loop drains: the send
    order holds. (One subscription on `*/*` kept it too, but also received every robot's 50 Hz
    pose and the world model's items, 160 samples per sim second with 3 robots, only to drop them.)
    """

    def __init__(self, bus: Bus, sim: Simulation, acks: dict[str, float], wake: asyncio.Event) -> None:
        self.bus, self.sim, self.acks, self.wake = bus, sim, acks, wake
        self.followers: set[str] = set()  # participants whose newest ack says it follows (`PaceAck.follows`)
        self._robots = set(sim.robot_ids)
        # Handed over on zenoh's thread in arrival order, one loop wake-up per burst.
        remote = zenoh.Locality.REMOTE
        self._subs = [
            bus.session.declare_subscriber(bus.key(pattern), bus.hand_over(self._on_payload), allowed_origin=remote)
            for pattern in (keys.ALL_CMD_VEL, keys.ALL_PACE)
        ]

    def close(self) -> None:
        for sub in self._subs:
            with contextlib.suppress(Exception):
                sub.undeclare()  # type: ignore[no-untyped-call]

    def _on_payload(self, key: str, payload: bytes) -> None:
        rel = keys.relative(key, self.bus.namespace)
        head, _, tail = rel.partition("/")
        if tail == "cmd_vel" and head in self._robots:
            try:
                twist = decode(Twist, payload)
            except DecodeError as exc:
                self.bus.rejections.warning(f"sub:{rel}", "dropped message on %s: %s", rel, exc)
                return
            if abs(twist.stamp - self.sim.time) > 0.1:
                log.debug("cmd_vel for %s stamped %.3f applied at sim %.3f", head, twist.stamp, self.sim.time)
            self.sim.command(head, twist.linear_x, twist.angular_z)
        elif head == "pace":
            try:
                ack = decode(PaceAck, payload)
            except DecodeError as exc:
                self.bus.rejections.warning(f"sub:{rel}", "dropped message on %s: %s", rel, exc)
                return
            self.acks[tail] = ack.awaiting
            (self.followers.add if ack.follows else self.followers.discard)(tail)
            self.wake.set()


def _pace_snapshot(bus: Bus, pattern: str = keys.ALL_PACE_ALIVE) -> set[str]:
    """The paced participants' liveliness tokens present now (relative keys), by a blocking
    liveliness query that ends when every router has answered."""
    replies = bus.session.liveliness().get(bus.key(pattern), timeout=STARTUP_SYNC_TIMEOUT)
    found = set()
    for reply in replies:
        if reply.ok is not None:
            found.add(keys.relative(str(reply.ok.key_expr), bus.namespace))
    return found


async def run(bus: Bus, settings: Settings, stop: asyncio.Event) -> None:
    sim = Simulation(
        SimConfig(
            robots=settings.robots,
            seed=settings.seed,
            with_obstacles=settings.obstacles,
            dt=settings.dt,
            odom_noise=settings.odom_noise,
            wheel_accel=settings.wheel_accel,
            lidar_noise=settings.lidar_noise,
            camera=settings.camera,
        )
    )
    truth = TruthLog(settings.out / "truth.jsonl") if settings.out is not None else None
    referee = Referee(sim.arena, sim.robot_ids, [i.colour for i in sim.rules.items], truth=truth, seed=settings.seed,
                      dt=settings.dt)  # fmt: skip
    try:
        await _loop(bus, sim, settings, stop, referee)
    finally:
        # Whatever ended the run, what the referee saw stays: the block, and the truth log closed.
        _write_referee(settings, referee, sim.time, final=True)
        referee.finish(sim.time)
        log.info(
            "referee: %d steps, %d contacts, %d violations, worst clearance %.4f m, %.1f us per step",
            referee.steps, referee.contacts, referee.violations, referee.worst_clearance,
            1e6 * referee.seconds / max(1, referee.steps),
        )  # fmt: skip
        for v in referee.first:
            log.error("referee: t=%.2f s %s: %s", v.stamp, v.rule, v.text)
        sim.close()


def _write_referee(settings: Settings, referee: Referee, stamp: float, final: bool = False) -> None:
    """OUT/referee.json: the referee block so far, replaced atomically (a crash keeps the last one)."""
    if settings.out is None:
        return
    try:
        write_json_atomic(settings.out / "referee.json", {**referee.block(), "stamp": stamp, "final": final})
    except OSError as exc:
        log.error("cannot write %s: %s", settings.out / "referee.json", exc)


async def _loop(bus: Bus, sim: Simulation, settings: Settings, stop: asyncio.Event, referee: Referee) -> None:
    out = Publisher(bus, sim, settings)
    bus.serve(keys.SIM_ITEM_LOG_HISTORY, ItemLogHistoryRequest, out.item_log_history)
    bus.serve(keys.SIM_TELEPORT, Teleport, lambda request: teleport(sim, request))
    wake = asyncio.Event()

    acks: dict[str, float] = {}
    inbox = OrderedInbox(bus, sim, acks, wake)
    estop = bus.latest(keys.ESTOP, EStop)
    # The applied state is latched on `sim/estop` (the publisher keeps its last sample): a process
    # that joins or restarts later learns it, and `auro estop` waits for it to echo its command.
    applied = EStopState(stamp=sim.time, engaged=sim.estop, source="start", since=sim.time)
    bus.publish_kept(keys.SIM_ESTOP, applied, history=1)

    def on_estop(env: Envelope[EStop]) -> None:
        nonlocal applied
        since = applied.since
        if env.msg.engaged != sim.estop:
            state = "ENGAGED" if env.msg.engaged else "released"
            log.warning("e-stop %s by %r at sim %.3f s (sent at %.3f s)", state, env.msg.source, sim.time, env.msg.stamp)
            since = sim.time
        sim.estop = env.msg.engaged  # the next physics step holds (or frees) every robot
        # Acknowledged every time, a repeat too: the sender waits for its own command_id.
        applied = EStopState(stamp=sim.time, engaged=sim.estop, source=env.msg.source, command_id=env.msg.command_id,
                             since=since)  # fmt: skip
        bus.publish_kept(keys.SIM_ESTOP, applied, history=1)

    estop.on_update.append(on_estop)
    pace_alive = bus.alive(keys.ALL_PACE_ALIVE)
    live: list[str] = []  # live paced participants
    live_dirty = True  # recompute `live` only when a liveliness token came or went

    schedule = ClockSchedule(heartbeat=CLOCK_HEARTBEAT, stall_timeout=settings.stall_timeout)

    def on_token(_key: str, alive: bool) -> None:
        nonlocal live_dirty
        live_dirty = True
        if alive:
            schedule.joined()
        wake.set()

    pace_alive.listeners.append(on_token)
    # Participants that ack the inputs they handled (the pose service), not a sleep.
    input_alive = bus.alive(keys.ALL_PACE_INPUT_ALIVE)
    inputs: set[str] = set()

    def on_input_token(key: str, alive: bool) -> None:
        (inputs.add if alive else inputs.discard)(participant_name(key))
        wake.set()

    input_alive.listeners.append(on_input_token)
    # The exact lock step lets the world step on to the next stamp once the loops whose outputs it
    # reads (the nav planners' cmd_vel) have acked it, and holds that stamp's clock for the loops
    # that follow (their acks say so: the controllers and the world model).
    lockstep_followers = settings.lag == 0.0 and not settings.wait_all
    lag_of = follower_lags(inbox.followers, 1.0 / world.NAV_CONTROL_RATE) if lockstep_followers else None

    def new_gate() -> PaceGate:
        return PaceGate(lag=settings.lag, stall_timeout=settings.stall_timeout, lag_of=lag_of)

    gate = new_gate()
    pacer = WallPacer(settings.speed)

    odom_due, scan_due = Every(1.0 / ODOM_RATE), Every(1.0 / world.LIDAR_RATE)
    truth_due, camera_due, mission_due = Every(1.0 / TRUTH_RATE), Every(1.0 / settings.camera_rate), Every(MISSION_PERIOD)
    referee_due = Every(REFEREE_PERIOD)

    def publish_due() -> None:
        now = sim.time
        if odom_due(now):
            out.odometry()
        if scan_due(now):
            out.scans()
        if camera_due(now):
            out.detections()
        if truth_due(now):
            out.truth()
        if mission_due(now):
            out.mission()

    log.info(
        "simulator up: %d robot(s), seed %d, %s s, speed %s, camera %s, obstacles %s",
        settings.robots, settings.seed, settings.duration, settings.speed or "max", settings.camera, settings.obstacles,
    )  # fmt: skip
    await asyncio.sleep(0.3)  # let subscribers' declarations reach us before the first samples
    # The liveliness subscriber's history arrives asynchronously (slowly on a loaded machine):
    # before the first step, make sure it holds every paced participant already up, so none of
    # them sees the clock start without it.
    for watch, pattern in ((input_alive, keys.ALL_PACE_INPUT_ALIVE), (pace_alive, keys.ALL_PACE_ALIVE)):
        present = await asyncio.to_thread(_pace_snapshot, bus, pattern)
        try:
            await watch.wait_for(lambda tokens, present=present: present <= tokens, STARTUP_SYNC_TIMEOUT)  # type: ignore[misc]
        except TimeoutError:
            log.warning("liveliness of %s not seen after %.0f s", ", ".join(sorted(present - watch.tokens)),
                        STARTUP_SYNC_TIMEOUT)  # fmt: skip
    if settings.await_participants:
        try:
            await pace_alive.wait_for(lambda t: len(t) >= settings.await_participants, settings.await_timeout)
        except TimeoutError:
            log.warning(
                "only %d of %d paced participants after %.0f s; starting anyway",
                len(pace_alive.tokens), settings.await_participants, settings.await_timeout,
            )  # fmt: skip
    out.item_state()
    publish_due()

    # The clock waits for the input-driven participants only in the exact lock step. With a lag
    # the world runs on while it waits, so the stamp it then publishes is late and every loop
    # wakes late: there the clock goes out on time, as the lag allows anyway.
    barrier = settings.lag == 0.0

    def clock_if_due() -> bool:
        ticking = [n for n in live if n not in inputs]
        waited_for = [n for n in live if n in inputs] if barrier else []
        if barrier and schedule.lagging(sim.time, ticking, acks, gate.skipped):
            return False  # a loop still on its tick before this stamp (the world stepped on meanwhile)
        due, passed_over = schedule.due(
            sim.time, ticking, acks, waited_for, wall=time.monotonic(), inputs_through=out.odom_stamp
        )
        for name in passed_over:
            log.warning("input-driven participant %s held the clock for %.1f s at sim %.2f s; passing it over until it acks",
                        name, settings.stall_timeout, sim.time)  # fmt: skip
        if due:
            out.clock()
            schedule.published(sim.time)
        return due

    # The first stamp too waits for the input-driven participants' outputs of the first samples.
    live = [participant_name(k) for k in pace_alive.tokens]
    live_dirty = False
    while not clock_if_due() and not stop.is_set():
        wake.clear()
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(wake.wait(), WAIT_POLL)
        live = [participant_name(k) for k in pace_alive.tokens]

    end_step = round(settings.duration / settings.dt)
    overlapped = 0  # lock step: steps taken while a loop that the world does not wait for finished its tick
    wall_start = time.monotonic()
    blocked_logged = 0.0
    # A client that loses its router keeps stepping in a void: nothing it publishes arrives and
    # the paced participants' tokens vanish, so the world would run ahead unpaced with robots
    # stopped. Instead the clock holds until the router is back and the participants rejoin.
    watch_router = bool(bus.session.info.routers_zid())
    router_lost_at: float | None = None
    recent_live: list[tuple[float, int]] = []  # (wall [s], live paced participants), last 3 s
    next_watch = 0.0  # wall time of the next router / participant bookkeeping
    while sim.steps < end_step and not stop.is_set():
        now_wall = time.monotonic()
        # Asking zenoh for the routers costs more than a physics step: do it every WATCH_PERIOD.
        router_up = True
        if now_wall >= next_watch or router_lost_at is not None:
            next_watch = now_wall + WATCH_PERIOD
            router_up = not watch_router or bool(bus.session.info.routers_zid())
            if router_up and router_lost_at is None:
                recent_live.append((now_wall, len(pace_alive.tokens)))
                if now_wall - recent_live[0][0] > 3.0:
                    del recent_live[: len(recent_live) // 2]
        if not router_up:
            if router_lost_at is None:
                router_lost_at = time.monotonic()
                log.warning("lost the router at sim %.2f s; holding sim time until it is back", sim.time)
            await asyncio.sleep(WAIT_POLL)
            continue
        if router_lost_at is not None:
            expected = max((n for _, n in recent_live), default=0)

            def rejoined(tokens: set[str], n: int = expected) -> bool:
                return len(tokens) >= n

            try:
                await pace_alive.wait_for(rejoined, REJOIN_TIMEOUT)
            except TimeoutError:
                log.warning("only %d of %d paced participants rejoined after %.0f s", len(pace_alive.tokens), expected,
                            REJOIN_TIMEOUT)  # fmt: skip
            log.warning("router back after %.2f s wall; resuming at sim %.2f s", time.monotonic() - router_lost_at, sim.time)
            router_lost_at = None
            recent_live.clear()
            # Stall timers ran on through the outage; a fresh gate does not skip anyone for it.
            gate = new_gate()
        target = round((sim.steps + 1) * settings.dt, 9)
        if live_dirty:
            live_dirty = False
            live = [participant_name(k) for k in pace_alive.tokens]
        # An ack for a stamp already reached (the lag let the world run ahead), or a newcomer
        # waiting for its first sample: publish the present time before holding for them.
        clock_if_due()
        # Input-driven participants react to what stepping produces: they never hold it.
        ticking = [n for n in live if n not in inputs]
        decision = gate.decide(target, ticking, acks, now_wall, published=schedule.last)
        for name in decision.skipped:
            log.warning("paced participant %s stalled for %.1f s at sim %.2f s; skipping it until it acks", name,
                        settings.stall_timeout, sim.time)  # fmt: skip
        for name in decision.resumed:
            log.info("paced participant %s acknowledged again; pacing on it", name)
        if not decision.allowed:
            if now_wall - blocked_logged > 5.0:
                blocked_logged = now_wall
                log.debug("clock held at %.2f s by %s", sim.time, ", ".join(decision.blockers))
            wake.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(wake.wait(), WAIT_POLL)
            continue
        if lag_of is not None and schedule.lagging(target, ticking, acks, gate.skipped):
            overlapped += 1  # a step taken while a loop still finishes its tick (see `follower_lags`)
        delay = pacer.delay(target, now_wall)
        if delay > 0:
            await asyncio.sleep(delay)
        for ev in sim.step():
            item = sim.rules.items[ev.item_id]
            drop = sim.rules.items[ev.other_item] if ev.other_item is not None else None
            more = f", dropped {drop.colour.value} #{drop.item_id} there" if drop is not None else ""
            more += ": respawned there" if ev.kind == "delivery" else ""
            log.info("sim %.1f s: %s %s %s #%d (cluster %d) at (%.2f, %.2f)%s", ev.stamp, ev.robot, ev.kind,
                     item.colour.value, ev.item_id, item.cluster, drop.x if drop else item.x, drop.y if drop else item.y,
                     more)  # fmt: skip
        referee.check(sim)
        if referee_due(sim.time):
            _write_referee(settings, referee, sim.time)
        # Sensors first, then the clock: a participant woken by stamp t finds data of t sent.
        if sim.rules_checked:
            out.item_state()
        publish_due()
        clock_if_due()
        await asyncio.sleep(0)  # hand the loop to incoming commands and acks
    inbox.close()
    wall = time.monotonic() - wall_start
    if stop.is_set():
        log.info("stopped at sim %.2f s", sim.time)
        return
    out.item_state()
    out.truth()
    out.mission()
    if schedule.last < sim.time:
        out.clock()
    log.info(
        "mission over at sim %.2f s after %.1f s wall (x%.1f), score %d",
        sim.time, wall, sim.time / wall if wall > 0 else math.inf, sim.rules.score,
    )  # fmt: skip
    if settings.lag == 0.0:
        log.info("lock step: %d of %d steps taken while a loop finished its tick", overlapped, sim.steps)
    await asyncio.sleep(0.3)  # let the final samples leave before the session closes
