"""The live view (`auro up --view`): the recorder serves its stream and rerun's web viewer on loopback,
still writes its file, and headless Chromium draws the arena and the robots from the stream.

The browser is the system's `chromium` (Debian's package; `.ci/run` installs it when it is missing),
driven over the DevTools protocol on a pipe (`--remote-debugging-pipe`): no port, no extra package.
"""

from __future__ import annotations

import asyncio
import base64
import fcntl
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import psutil
import pytest
from conftest import ROOT, free_port, stop_group, wait_matching, wait_port

from bus_schema import keys
from bus_schema.bus import Bus
from bus_schema.messages import Colour, ItemTruth, RobotPose, RobotTruth, SimTruth
from services.recorder import view

CHROMIUM = "chromium"
CHROMIUM_FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
    "--remote-debugging-pipe",
)  # fmt: skip
WINDOW = (1024, 576)
DRAW_TIMEOUT = 180.0  # [wall s] for the viewer to load its wasm under swiftshader and draw the stream
SCREENSHOT_ENV = "AURO_VIEW_SCREENSHOT"  # also write the test's final screenshot there (the README's picture)

# Where the test puts the two robots (ground truth; robot1's estimate sits on its truth).
ROBOTS = {"robot1": (-3.4, -1.5, 0.0), "robot2": (0.5, 1.5, 1.2)}

Image = npt.NDArray[np.uint8]


class Chromium:
    """A headless Chromium showing one page, driven over the DevTools protocol on fds 3 and 4."""

    def __init__(self, url: str, log: Path) -> None:
        self.profile = tempfile.mkdtemp(prefix="auro-chromium-")
        to_browser, from_browser = _high_pipe(), _high_pipe()  # (read, write) each, above fd 9
        argv = [CHROMIUM, *CHROMIUM_FLAGS, f"--user-data-dir={self.profile}", f"--window-size={WINDOW[0]},{WINDOW[1]}", url]
        # Chromium reads commands on fd 3 and writes replies on fd 4; bash puts our pipe ends there.
        redirect = f'exec "$0" "$@" 3<&{to_browser[0]} 4>&{from_browser[1]} {to_browser[0]}<&- {from_browser[1]}>&-'
        with log.open("wb") as err:
            self.proc = subprocess.Popen(
                ["bash", "-c", redirect, *argv], pass_fds=(to_browser[0], from_browser[1]),
                stdin=subprocess.DEVNULL, stdout=err, stderr=err, start_new_session=True,
            )  # fmt: skip
        os.close(to_browser[0])
        os.close(from_browser[1])
        self._out = os.fdopen(to_browser[1], "wb", buffering=0)
        self._in = os.fdopen(from_browser[0], "rb", buffering=0)
        self._buffer = b""
        self._id = 0
        page = next(t for t in self.send("Target.getTargets")["targetInfos"] if t["type"] == "page")
        self.session = self.send("Target.attachToTarget", {"targetId": page["targetId"], "flatten": True})["sessionId"]
        self.send("Emulation.setDeviceMetricsOverride", {"width": WINDOW[0], "height": WINDOW[1], "deviceScaleFactor": 1,
                                                         "mobile": False}, self.session)  # fmt: skip

    def send(self, method: str, params: dict[str, Any] | None = None, session: str | None = None) -> dict[str, Any]:
        """One DevTools command and its result (events in between are read and dropped)."""
        self._id += 1
        message: dict[str, Any] = {"id": self._id, "method": method, "params": params or {}}
        if session is not None:
            message["sessionId"] = session
        self._out.write(json.dumps(message).encode() + b"\0")
        while True:
            while b"\0" not in self._buffer:
                chunk = self._in.read(1 << 16)
                if not chunk:
                    raise RuntimeError(f"chromium closed its DevTools pipe (exit {self.proc.poll()})")
                self._buffer += chunk
            raw, self._buffer = self._buffer.split(b"\0", 1)
            reply = json.loads(raw)
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return dict(reply["result"])

    def screenshot(self) -> bytes:
        return base64.b64decode(self.send("Page.captureScreenshot", {"format": "png"}, self.session)["data"])

    def close(self) -> None:
        for stream in (self._out, self._in):
            stream.close()
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        shutil.rmtree(self.profile, ignore_errors=True)

    def __enter__(self) -> Chromium:
        return self

    def __exit__(self, *exc: type[BaseException] | BaseException | TracebackType | None) -> None:
        self.close()


def _high_pipe() -> tuple[int, int]:
    """A pipe whose two ends are above fd 9, so redirecting them onto fds 3 and 4 clobbers neither."""
    ends = []
    for fd in os.pipe():
        ends.append(fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 10))
        os.close(fd)
    return ends[0], ends[1]


# --- what a screenshot shows ---------------------------------------------------------------------


@dataclass(frozen=True)
class Drawing:
    """Pixel counts of the scene's known colours in a screenshot: the grey floor (120, 120, 120), the
    yellow walls (255, 255, 0), and the robots' magenta bodies (255, 0, 255) as separate blobs."""

    floor: int
    walls: int
    robots: int  # magenta blobs of at least ROBOT_MIN_AREA pixels

    def arena_and_robots(self, robots: int) -> bool:
        return self.floor >= FLOOR_MIN_AREA and self.walls >= WALL_MIN_AREA and self.robots == robots


FLOOR_MIN_AREA = 30_000  # [px] of 1024 x 576: the floor fills a good part of the 3D view
WALL_MIN_AREA = 2_000
ROBOT_MIN_AREA = 100  # [px] a robot body is ~250 px here; the glyphs of its magenta label are < 30 px each


def drawing(png: bytes) -> Drawing:
    bgr = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert bgr is not None, "not a PNG"
    b, g, r = (bgr[..., i].astype(np.int16) for i in range(3))
    grey = (abs(r - g) < 14) & (abs(g - b) < 14) & (r > 70) & (r < 175)
    yellow = (r > 150) & (g > 150) & (b < 100) & (abs(r - g) < 60)
    magenta = (r > 120) & (b > 120) & (g < 0.55 * np.minimum(r, b)) & (abs(r - b) < 70)
    count, _, stats, _ = cv2.connectedComponentsWithStats(magenta.astype(np.uint8), connectivity=8)
    blobs = sum(1 for i in range(1, count) if stats[i, cv2.CC_STAT_AREA] >= ROBOT_MIN_AREA)
    return Drawing(floor=int(_largest(grey)), walls=int(yellow.sum()), robots=blobs)


def _largest(mask: npt.NDArray[np.bool_]) -> int:
    """Area of the largest connected region of `mask` (the floor is one region; UI text is many small ones)."""
    count, _, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=4)
    return int(stats[1:, cv2.CC_STAT_AREA].max()) if count > 1 else 0


# --- the recorder with its live view ---------------------------------------------------------------


def start_recorder(out: Path, env: dict[str, str], grpc_port: int, web_port: int) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "services.recorder", "--out", str(out), "--robots", "2",
         "--grpc-port", str(grpc_port), "--web-port", str(web_port)],
        cwd=ROOT, env=env, start_new_session=True, stderr=subprocess.PIPE,
    )  # fmt: skip


def publish_robots(bus: Bus, stamp: float) -> None:
    """Ground truth for both robots and an item, and robot1's estimate on its truth."""
    truth = [RobotTruth(robot_id=r, x=x, y=y, yaw=yaw) for r, (x, y, yaw) in ROBOTS.items()]
    item = ItemTruth(item_id=0, colour=Colour.BLUE, value=15, x=1.5, y=-1.0, cluster=0)
    bus.publish(keys.SIM_TRUTH, SimTruth(stamp=stamp, robots=truth, items=[item], score=0))
    x, y, yaw = ROBOTS["robot1"]
    bus.publish(keys.pose_10hz("robot1"), RobotPose(stamp=stamp, x=x, y=y, yaw=yaw))


def listening_addresses(pid: int) -> set[str]:
    """The IPs that `pid` and its children listen on (TCP)."""
    procs = [psutil.Process(pid), *psutil.Process(pid).children(recursive=True)]
    return {c.laddr.ip for p in procs for c in p.net_connections("tcp") if c.status == psutil.CONN_LISTEN}


def http_get(url: str) -> str:
    with urllib.request.urlopen(url, timeout=10) as reply:
        assert reply.status == 200
        return str(reply.read().decode())


def rerun(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "rerun", *args], capture_output=True, text=True, timeout=60, check=False)


async def _recorder_up(bus: Bus, proc: subprocess.Popen[bytes], web_port: int) -> None:
    alive = bus.alive(keys.alive("recorder"))
    await alive.wait_for(lambda t: keys.alive("recorder") in t, timeout=30)
    wait_port(web_port, timeout=30)
    for rel in (keys.SIM_TRUTH, keys.pose_10hz("robot1")):  # what publish_robots sends
        await wait_matching(bus, rel)
    assert proc.poll() is None


class TestServing:
    async def test_recorder_serves_stream_and_page_on_loopback_and_still_writes_the_file(
        self, bus: Bus, proc_env: dict[str, str], tmp_path: Path
    ) -> None:
        grpc_port, web_port = free_port(), free_port()
        proc = start_recorder(tmp_path, proc_env, grpc_port, web_port)
        try:
            await _recorder_up(bus, proc, web_port)
            publish_robots(bus, 1.0)
            page = http_get(f"http://127.0.0.1:{web_port}/")
            assert "<title>Rerun Viewer</title>" in page or "Rerun" in page, page[:300]
            with socket.create_connection(("127.0.0.1", grpc_port), timeout=5):
                pass
            assert listening_addresses(proc.pid) == {"127.0.0.1"}
            children = psutil.Process(proc.pid).children(recursive=True)
            assert children, "no web viewer child"
        finally:
            code = stop_group(proc)
        assert code == 0, proc.stderr.read().decode() if proc.stderr else ""
        assert all(not c.is_running() or c.status() == psutil.STATUS_ZOMBIE for c in children)
        path = tmp_path / "recording.rrd"
        verify = rerun("rrd", "verify", str(path))
        assert verify.returncode == 0, verify.stderr
        dump = rerun("rrd", "print", "-vvv", str(path)).stdout
        for entity in ("/world/arena/walls", "/world/truth/robots/robot2", "/world/robots/robot1/estimate"):
            assert entity in dump, entity

    @pytest.mark.parametrize(
        "argv, bad",
        [(["--web-port", "9999"], "--web-port 9999"), (["--grpc-port", "0"], "got 0"), (["--grpc-port", "x"], "'x'"),
         (["--grpc-port", "7000", "--web-port", "7000"], "--web-port 7000")],
    )  # fmt: skip
    def test_bad_ports_are_refused(self, argv: list[str], bad: str, tmp_path: Path) -> None:
        result = subprocess.run(
            [sys.executable, "-m", "services.recorder", "--out", str(tmp_path), *argv],
            cwd=ROOT, capture_output=True, text=True, timeout=60, check=False,
        )  # fmt: skip
        assert result.returncode == 2
        assert bad in result.stderr

    def test_viewer_url_names_both_ports(self) -> None:
        url = view.viewer_url(9090, 9876)
        assert url == "http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9876%2Fproxy"


class TestBrowser:
    @pytest.mark.slow
    @pytest.mark.timeout(300)
    async def test_chromium_draws_the_arena_and_the_robots(self, bus: Bus, proc_env: dict[str, str], tmp_path: Path) -> None:
        assert shutil.which(CHROMIUM), "chromium is not installed: `apt-get install -y chromium` (.ci/run does it)"
        grpc_port, web_port = free_port(), free_port()
        proc = start_recorder(tmp_path, proc_env, grpc_port, web_port)
        try:
            await _recorder_up(bus, proc, web_port)
            publish_robots(bus, 1.0)
            # The control: the same page told to stream from a port where nothing serves draws nothing.
            nothing = view.viewer_url(web_port, free_port())
            with Chromium(nothing, tmp_path / "chromium-control.log") as browser:
                empty = await _settled(browser, seconds=10.0)
            _save(empty, tmp_path / "no_stream.png")
            assert not drawing(empty).arena_and_robots(len(ROBOTS)), drawing(empty)
            with Chromium(view.viewer_url(web_port, grpc_port), tmp_path / "chromium.log") as browser:
                shot, seen = await _until_drawn(browser, bus, DRAW_TIMEOUT)
            extra = os.environ.get(SCREENSHOT_ENV)
            _save(shot, tmp_path / "live_view.png", *([Path(extra)] if extra else []))
            assert seen.arena_and_robots(len(ROBOTS)), f"{seen}; screenshot {tmp_path / 'live_view.png'}"
        finally:
            stop_group(proc)


def _save(png: bytes, *paths: Path) -> None:
    for path in paths:
        path.write_bytes(png)


async def _settled(browser: Chromium, seconds: float) -> bytes:
    """The page's screenshot after `seconds` of wall time (the viewer loads and shows what it has)."""
    await asyncio.sleep(seconds)
    return browser.screenshot()


async def _until_drawn(browser: Chromium, bus: Bus, timeout: float) -> tuple[bytes, Drawing]:
    """Screenshots until one shows the arena and both robots (or `timeout` wall seconds pass)."""
    deadline = time.monotonic() + timeout
    stamp = 2.0
    while True:
        publish_robots(bus, stamp)  # the robots keep streaming, as in a mission
        stamp += 1.0
        shot = browser.screenshot()
        seen = drawing(shot)
        if seen.arena_and_robots(len(ROBOTS)) or time.monotonic() > deadline:
            return shot, seen
        await asyncio.sleep(1.0)
