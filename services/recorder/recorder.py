"""The recorder: bus messages into a rerun recording on the `sim_time` timeline.

Logged: the arena once as static data (walls, obstacles, home zone); each robot's estimated pose
and ground-truth pose with trails; navigation plans; lidar scans as map-frame points; item
detections (drawn on the camera image space) and camera frames in render mode; FSM transitions
as text logs; the score and the items per colour as time series; items from ground truth.
High-rate streams are throttled on sim time so that recording stays cheap at `--speed max`.

Crash safety: rerun's file sink writes chunks as they are flushed (every `flush_tick`), so a
killed recorder leaves a readable file without footer. A restarted recorder moves that file
aside as `recording.part-K.rrd` and starts anew under the same recording id; on a clean stop
(SIGTERM) it closes its file and merges the parts back into `recording.rrd` with
`rerun rrd merge`, which also writes the footer `rerun rrd verify` checks.

Live view (`grpc_port`, `web_port`): the same stream also goes to a rerun gRPC server on
127.0.0.1:grpc_port (it buffers the mission for viewers that connect late), and a child rerun CLI
serves the web viewer's page on 127.0.0.1:web_port; the file is written as without them.
"""

from __future__ import annotations

import base64
import binascii
import contextlib
import logging
import subprocess
import sys
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any, TypeVar

import rerun as rr
import rerun.blueprint as rrb
from pydantic import BaseModel

from bus_schema import registry, world
from bus_schema.bus import Bus, Envelope, Inbox, RateLimitedLog
from bus_schema.messages import (
    CameraFrame,
    Colour,
    FsmState,
    ItemList,
    ItemLog,
    LaserScan,
    NavPlan,
    RobotPose,
    SimTruth,
)
from services.recorder import view
from services.recorder.scene import BODY_HALF_SIZE, Throttle, Trail, body_centre, robot_of, scan_points, yaw_quaternion

log = logging.getLogger("auro.recorder")
M = TypeVar("M", bound=BaseModel)

TIMELINE = "sim_time"
APPLICATION = "auro"
RECORDING = "recording.rrd"
READER = "recorder"  # the recorder's name among the registry's readers

RGB = {Colour.RED: (230, 40, 40), Colour.GREEN: (40, 200, 60), Colour.BLUE: (50, 90, 240)}
ROBOT_COLOURS = [(255, 0, 255), (255, 140, 0), (0, 200, 200)]  # per robot, estimated pose
MAGENTA = (255, 0, 255)


@dataclass(frozen=True)
class RecorderSettings:
    """out: output directory; robots: fleet size; *_period: minimum sim time [s] between two
    logged messages of that stream per robot; trail_points: trail length."""

    out: Path
    robots: int = 1
    pose_period: float = 0.2
    truth_period: float = 0.2
    scan_period: float = 0.5
    detection_period: float = 0.5
    camera_period: float = 0.5
    plan_period: float = 0.5
    score_period: float = 1.0
    trail_period: float = 1.0
    trail_points: int = 300
    flush_tick: float = 0.5  # wall [s] between rerun batcher flushes
    grpc_port: int | None = None  # serve the stream on 127.0.0.1:grpc_port too (live view)
    web_port: int | None = None  # and the web viewer's page on 127.0.0.1:web_port (needs grpc_port)


def subscriptions(robots: Sequence[str]) -> list[tuple[str, type[BaseModel]]]:
    """The keys the recorder subscribes to, each with its message type: the topics the registry
    lists it as reading (`*/scan`; per robot where a pattern would match another key too)."""
    found: list[tuple[str, type[BaseModel]]] = []
    for entry in registry.read_by(READER):
        assert entry.message is not None  # a topic
        found += [(rel, entry.message) for rel in registry.subscription(entry, robots)]
    return found


def _rgba(rgb: tuple[int, int, int], alpha: int = 255) -> tuple[int, int, int, int]:
    return (*rgb, alpha)


def rerun_command(*args: str) -> list[str]:
    """The rerun CLI of this interpreter's environment."""
    return [sys.executable, "-m", "rerun", *args]


def live_blueprint() -> rrb.Blueprint:
    """The live view's layout: the arena from above and behind home, the score, the FSM transitions."""
    (x0, x1), (y0, y1) = world.INTERIOR_X, world.INTERIOR_Y
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    arena = rrb.Spatial3DView(
        name="arena",
        origin="/world",
        eye_controls=rrb.EyeControls3D(position=(cx - 4.0, cy, 8.5), look_target=(cx + 0.3, cy, 0.0), eye_up=(0.0, 0.0, 1.0)),
    )
    side = rrb.Vertical(rrb.TimeSeriesView(name="score", origin="/score"), rrb.TextLogView(name="FSM", origin="/robots"))
    return rrb.Blueprint(rrb.Horizontal(arena, side, column_shares=[3, 1]), collapse_panels=True)


class Recorder:
    """Owns the rerun stream and the subscriptions that feed it."""

    def __init__(self, bus: Bus, settings: RecorderSettings) -> None:
        self.bus = bus
        # Samples wait here until `drain` (a few times a second of wall time), not one wake-up each.
        self.inbox = Inbox()
        self.settings = settings
        self.path = settings.out / RECORDING
        self.parts: list[Path] = []
        self.robots = set(world.robot_ids(settings.robots))
        self.errors = RateLimitedLog(log)
        self.logged: dict[str, int] = {}
        self._throttle = {
            name: Throttle(getattr(settings, f"{name}_period"))
            for name in ("pose", "truth", "scan", "detection", "camera", "plan", "score", "trail")
        }
        self._poses: dict[str, RobotPose] = {}
        self._est_trails: dict[str, Trail] = {}
        self._truth_trails: dict[str, Trail] = {}
        self._last_score: int | None = None
        self._last_plan: dict[str, str] = {}
        self.viewer: subprocess.Popen[bytes] | None = None
        self.rec = self._open()

    # --- file handling -------------------------------------------------------------------------

    def _recording_id(self) -> str:
        id_file = self.settings.out / ".recording_id"
        if self.path.exists() and id_file.exists():
            return id_file.read_text().strip()
        rid = str(uuid.uuid4())
        id_file.write_text(rid + "\n")
        return rid

    def _open(self) -> rr.RecordingStream:
        self.settings.out.mkdir(parents=True, exist_ok=True)
        recording_id = self._recording_id()
        self.parts = sorted(self.settings.out.glob("recording.part-*.rrd"))
        if self.path.exists() and self.path.stat().st_size > 0:
            part = self.settings.out / f"recording.part-{len(self.parts) + 1:03d}.rrd"
            self.path.rename(part)
            self.parts.append(part)
            log.warning("found %s from an earlier run; kept it as %s to merge at the end", RECORDING, part.name)
        rec = rr.RecordingStream(
            APPLICATION,
            recording_id=recording_id,
            batcher_config=rr.ChunkBatcherConfig(flush_tick=timedelta(seconds=self.settings.flush_tick)),
        )
        if self.settings.grpc_port is None:
            rec.save(self.path)
            return rec
        server = rr.GrpcServerSink(
            bind_ip=view.LOOPBACK, port=self.settings.grpc_port, server_memory_limit=view.SERVER_MEMORY_LIMIT
        )
        rec.set_sinks(rr.FileSink(self.path), server, default_blueprint=live_blueprint())
        log.info("serving the recording on %s", view.grpc_uri(self.settings.grpc_port))
        if self.settings.web_port is not None:
            # The viewer's page only; the page streams from our server. The child stays in our process
            # group, so the runner's signal to the group (a stop or a kill) reaches it too.
            self.viewer = subprocess.Popen(
                rerun_command(*view.web_viewer_args(self.settings.web_port, self.settings.grpc_port)),
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            )  # fmt: skip
            log.info("live view: %s", view.viewer_url(self.settings.web_port, self.settings.grpc_port))
        return rec

    def close(self) -> None:
        """Flush and close the file, then merge the parts of earlier runs into it."""
        with contextlib.suppress(Exception):
            self.rec.flush(timeout_sec=5.0)
        self.rec.disconnect()
        if self.viewer is not None:
            self.viewer.terminate()
            try:
                self.viewer.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                self.viewer.kill()
                self.viewer.wait()
        if self.parts:
            self._merge()

    def _merge(self) -> None:
        merged = self.settings.out / "recording.merged.rrd"
        inputs = [str(p) for p in [*self.parts, self.path]]
        result = subprocess.run(
            rerun_command("rrd", "merge", "--continue-on-error", "-o", str(merged), *inputs),
            capture_output=True,
            timeout=60,
            check=False,
        )
        if result.returncode != 0 or not merged.exists():
            log.error("could not merge %s: %s", inputs, result.stderr.decode(errors="replace")[-500:])
            return
        merged.replace(self.path)
        for part in self.parts:
            part.unlink(missing_ok=True)
        log.info("merged %d earlier part(s) into %s", len(self.parts), self.path)
        self.parts = []

    # --- logging helpers -----------------------------------------------------------------------

    def _log(self, stamp: float | None, entity: str, archetype: Any, static: bool = False) -> None:
        if not static and stamp is not None:
            self.rec.set_time(TIMELINE, duration=stamp)
        self.rec.log(entity, archetype, static=static)
        group = entity.split("/", maxsplit=1)[0]
        self.logged[group] = self.logged.get(group, 0) + 1

    def subscribe(self, rel: str, message_type: type[M], handler: Callable[[str, M], None]) -> None:
        """Feed every message on `rel` to `handler(key, msg)`; a failing handler is logged, not fatal."""
        sub = self.bus.latest(rel, message_type, inbox=self.inbox)

        def callback(env: Envelope[M]) -> None:
            try:
                handler(env.key, env.msg)
            except Exception as exc:
                self.errors.warning(f"handler:{rel}", "could not record %s: %s: %s", env.key, type(exc).__name__, exc)

        sub.on_update.append(callback)

    def start(self) -> None:
        self.log_arena()
        # Each message type the registry has us read, drawn by its handler; a type read without
        # a handler here fails at start (tests/test_mission_recorder.py checks both ways).
        handlers: dict[type[BaseModel], Callable[[str, Any], None]] = {
            RobotPose: self.on_pose,  # `{robot}/pose_10hz`: it draws at 5 Hz
            SimTruth: self.on_truth,
            NavPlan: self.on_plan,
            LaserScan: self.on_scan,
            ItemList: self.on_items,
            CameraFrame: self.on_camera,
            FsmState: self.on_state,
            ItemLog: self.on_item_log,
        }
        # In the handlers' order: one drain of the inbox hands samples over in subscription order,
        # and a scan is drawn in the map frame from its robot's latest pose, so poses come first.
        order = list(handlers)
        for rel, message_type in sorted(subscriptions(world.robot_ids(self.settings.robots)), key=lambda s: order.index(s[1])):
            self.subscribe(rel, message_type, handlers[message_type])

    # --- the arena -----------------------------------------------------------------------------

    def log_arena(self) -> None:
        walls = world.walls()
        self._log(
            None,
            "world/arena/walls",
            rr.Boxes3D(
                centers=[(w.cx, w.cy, w.height / 2) for w in walls],
                half_sizes=[(w.hx, w.hy, w.height / 2) for w in walls],
                colors=[_rgba(tuple(int(255 * c) for c in w.colour), 200) for w in walls],  # type: ignore[arg-type]
                labels=[w.name for w in walls],
                fill_mode="solid",
            ),
            static=True,
        )
        boxes = [o for o in world.obstacles() if isinstance(o, world.Box)]
        cylinders = [o for o in world.obstacles() if isinstance(o, world.Cylinder)]
        self._log(
            None,
            "world/arena/obstacles/boxes",
            rr.Boxes3D(
                centers=[(b.cx, b.cy, b.height / 2) for b in boxes],
                half_sizes=[(b.hx, b.hy, b.height / 2) for b in boxes],
                quaternions=[yaw_quaternion(b.yaw) for b in boxes],
                colors=[(235, 235, 235)] * len(boxes),
                labels=[b.name for b in boxes],
                fill_mode="solid",
            ),
            static=True,
        )
        self._log(
            None,
            "world/arena/obstacles/cylinders",
            rr.Cylinders3D(
                centers=[(c.cx, c.cy, c.height / 2) for c in cylinders],
                radii=[c.radius for c in cylinders],
                lengths=[c.height for c in cylinders],
                colors=[(235, 235, 235)] * len(cylinders),
                labels=[c.name for c in cylinders],
                fill_mode="solid",
            ),
            static=True,
        )
        (x0, x1), (y0, y1) = world.HOME_X, world.HOME_Y
        self._log(
            None,
            "world/arena/home",
            rr.Boxes3D(
                centers=[((x0 + x1) / 2, (y0 + y1) / 2, 0.001)],
                half_sizes=[((x1 - x0) / 2, (y1 - y0) / 2, 0.001)],
                colors=[(0, 255, 255, 90)],
                labels=["home"],
                fill_mode="solid",
            ),
            static=True,
        )
        (ix0, ix1), (iy0, iy1) = world.INTERIOR_X, world.INTERIOR_Y
        self._log(
            None,
            "world/arena/floor",
            rr.Boxes3D(
                centers=[((ix0 + ix1) / 2, (iy0 + iy1) / 2, -0.005)],
                half_sizes=[((ix1 - ix0) / 2, (iy1 - iy0) / 2, 0.004)],
                colors=[(120, 120, 120, 255)],
                fill_mode="solid",
            ),
            static=True,
        )

    # --- handlers ------------------------------------------------------------------------------

    def _robot(self, key: str) -> str | None:
        robot = robot_of(key)
        return robot if robot in self.robots else None

    def _colour(self, robot: str) -> tuple[int, int, int]:
        return ROBOT_COLOURS[(int(robot.removeprefix("robot")) - 1) % len(ROBOT_COLOURS)]

    def on_pose(self, key: str, msg: RobotPose) -> None:
        robot = self._robot(key)
        if robot is None:
            return
        self._poses[robot] = msg
        trail = self._est_trails.setdefault(robot, Trail(self.settings.trail_points))
        trail.add(msg.x, msg.y)
        if self._throttle["pose"](robot, msg.stamp):
            self._log(
                msg.stamp,
                f"world/robots/{robot}/estimate",
                rr.Boxes3D(
                    centers=[body_centre(msg.x, msg.y, msg.yaw)],
                    half_sizes=[BODY_HALF_SIZE],
                    quaternions=[yaw_quaternion(msg.yaw)],
                    colors=[_rgba(self._colour(robot), 120)],
                    labels=[robot],
                ),
            )
        if self._throttle["trail"](f"est/{robot}", msg.stamp) and len(trail.points) > 1:
            strips = rr.LineStrips3D([trail.strip()], colors=[self._colour(robot)], radii=[0.01])
            self._log(msg.stamp, f"world/robots/{robot}/trail", strips)

    def on_truth(self, key: str, msg: SimTruth) -> None:
        del key
        if not self._throttle["truth"]("truth", msg.stamp):
            return
        for robot in msg.robots:
            trail = self._truth_trails.setdefault(robot.robot_id, Trail(self.settings.trail_points))
            trail.add(robot.x, robot.y)
            colour = (255, 40, 40) if robot.in_collision else MAGENTA
            self._log(
                msg.stamp,
                f"world/truth/robots/{robot.robot_id}",
                rr.Boxes3D(
                    centers=[body_centre(robot.x, robot.y, robot.yaw)],
                    half_sizes=[BODY_HALF_SIZE],
                    quaternions=[yaw_quaternion(robot.yaw)],
                    colors=[colour],
                    labels=[f"{robot.robot_id}{' (holding)' if robot.holding is not None else ''}"],
                    fill_mode="solid",
                ),
            )
            if self._throttle["trail"](f"truth/{robot.robot_id}", msg.stamp) and len(trail.points) > 1:
                self._log(
                    msg.stamp,
                    f"world/truth/robots/{robot.robot_id}/trail",
                    rr.LineStrips3D([trail.strip(0.005)], colors=[MAGENTA], radii=[0.008]),
                )
        if msg.items:
            self._log(
                msg.stamp,
                "world/truth/items",
                rr.Points3D(
                    [(i.x, i.y, world.ITEM_Z + (0.15 if i.held_by else 0.0)) for i in msg.items],
                    radii=[world.ITEM_DIAMETER / 2] * len(msg.items),
                    colors=[RGB[i.colour] for i in msg.items],
                    labels=[f"{i.value}" for i in msg.items],
                ),
            )

    def on_plan(self, key: str, msg: NavPlan) -> None:
        robot = self._robot(key)
        if robot is None:
            return
        new_goal = self._last_plan.get(robot) != msg.goal_id
        if not (new_goal or self._throttle["plan"](robot, msg.stamp)):
            return
        self._last_plan[robot] = msg.goal_id
        strip = [(x, y, 0.02) for x, y in msg.points]
        self._log(
            msg.stamp,
            f"world/robots/{robot}/plan",
            rr.LineStrips3D([strip] if len(strip) > 1 else [], colors=[(255, 220, 0)], radii=[0.012], labels=[msg.goal_id]),
        )

    def on_scan(self, key: str, msg: LaserScan) -> None:
        robot = self._robot(key)
        pose = self._poses.get(robot) if robot else None
        if robot is None or pose is None or not self._throttle["scan"](robot, msg.stamp):
            return
        points = scan_points(msg, pose.x, pose.y, pose.yaw)
        self._log(msg.stamp, f"world/robots/{robot}/scan", rr.Points3D(points, radii=[0.015], colors=[(255, 60, 60)]))

    def on_items(self, key: str, msg: ItemList) -> None:
        robot = self._robot(key)
        if robot is None or not self._throttle["detection"](robot, msg.stamp):
            return
        centres = [(world.CAMERA_WIDTH / 2 - i.x, world.CAMERA_HEIGHT / 2 - i.y) for i in msg.items]
        self._log(
            msg.stamp,
            f"robots/{robot}/camera/detections",
            rr.Points2D(
                centres,
                radii=[max(i.diameter / 2, 1.0) for i in msg.items],
                colors=[RGB[i.colour] for i in msg.items],
                labels=[f"{i.colour.value} {i.value}" for i in msg.items],
            ),
        )
        self._log(msg.stamp, f"robots/{robot}/detections", rr.Scalars(float(len(msg.items))))

    def on_camera(self, key: str, msg: CameraFrame) -> None:
        robot = self._robot(key)
        if robot is None or not self._throttle["camera"](robot, msg.stamp):
            return
        try:
            jpeg = base64.b64decode(msg.jpeg_base64, validate=True)
        except binascii.Error:
            self.errors.warning(f"jpeg:{robot}", "camera frame of %s is not base64", robot)
            return
        self._log(msg.stamp, f"robots/{robot}/camera/image", rr.EncodedImage(contents=jpeg, media_type="image/jpeg"))

    def on_state(self, key: str, msg: FsmState) -> None:
        robot = self._robot(key)
        if robot is None or msg.previous is None:
            return  # heartbeats repeat the state; only transitions are logged
        text = f"{msg.previous} -> {msg.state}" + (f": {msg.reason}" if msg.reason else "")
        self._log(msg.stamp, f"robots/{robot}/state", rr.TextLog(text, level="INFO"))

    def on_item_log(self, key: str, msg: ItemLog) -> None:
        del key
        changed = msg.total_value != self._last_score
        if not (changed or self._throttle["score"]("score", msg.stamp)):
            return
        self._last_score = msg.total_value
        self._log(msg.stamp, "score/total_value", rr.Scalars(float(msg.total_value)))
        self._log(msg.stamp, "score/total_count", rr.Scalars(float(msg.total_count)))
        for colour, value in ((Colour.RED, msg.red_value), (Colour.GREEN, msg.green_value), (Colour.BLUE, msg.blue_value)):
            self._log(msg.stamp, f"score/{colour.value.lower()}_value", rr.Scalars(float(value)))
