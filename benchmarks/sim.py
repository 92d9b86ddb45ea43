"""Simulator cost: wall seconds per simulated second for 1-3 robots in each camera mode, the
render camera's cost per frame with and without windows (and how often it renders nothing), the
real-time factor the `python -m simulator` process reaches alone (no paced participants), and
whether --speed max and --speed 1 end in the same state for a deterministic paced driver.

Run: `.venv/bin/python -m benchmarks.sim [--quick]`. Prints figures; asserts nothing.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from bus_schema import keys
from bus_schema.bus import Bus
from bus_schema.clock import Clock
from bus_schema.codec import encode
from bus_schema.messages import SimTruth, Twist
from bus_schema.zconfig import ZenohSettings
from simulator.detection import detect_items
from simulator.engine import SimConfig, Simulation
from simulator.service import Publisher, Settings

ROOT = Path(__file__).resolve().parent.parent


class EncodingBus:
    """Stands in for the Bus: encodes every message like the real one, sends nothing."""

    def __init__(self) -> None:
        self.bytes = 0

    def publish(self, rel: str, message: BaseModel) -> None:
        self.bytes += len(encode(message))

    def publish_kept(self, rel: str, message: BaseModel, history: int) -> None:
        self.publish(rel, message)


def engine_cost(robots: int, camera: str, sim_seconds: float, full_frame_render: bool = False) -> float:
    """Wall seconds per sim second of stepping plus every sensor and message at its rate."""
    settings = Settings(
        robots=robots, seed=1, duration=sim_seconds, speed=None, camera=camera, camera_rate=10.0, odom_noise=0.0,
        obstacles=True, lag=0.05, stall_timeout=2.0, publish_frames=False, await_participants=0, await_timeout=1.0,
        full_frame_render=full_frame_render,
    )  # fmt: skip
    sim = Simulation(SimConfig(robots=robots, seed=1, camera=camera))
    out = Publisher(EncodingBus(), sim, settings)  # type: ignore[arg-type]
    steps = round(sim_seconds / sim.config.dt)
    start = time.perf_counter()
    for k in range(steps):
        if k % 10 == 0:  # a driver wandering about at 10 Hz
            for i, rid in enumerate(sim.robot_ids):
                sim.command(rid, 0.22, 0.9 * math.sin(0.05 * k + i))
        sim.step()
        out.clock()
        if sim.rules_checked:
            out.item_state()
            out.truth()
        if k % 2 == 0:
            out.odometry()
        if k % 20 == 0:
            out.scans()
        if k % 10 == 0:
            out.detections()
    wall = time.perf_counter() - start
    sim.close()
    return wall / sim_seconds


def render_frame_cost(robots: int, sim_seconds: float, seed: int) -> None:
    """Per camera frame (CPU ms, this process only): the full-frame render pipeline against the
    windowed one on the same frames, under the wandering 10 Hz driver; what the windowed camera
    did with the frames; and whether both reported the same items."""
    sim = Simulation(SimConfig(robots=robots, seed=seed, camera="render"))
    full = windowed = 0.0
    frames = differ = 0
    for k in range(round(sim_seconds / sim.config.dt)):
        if k % 10 == 0:
            for i, rid in enumerate(sim.robot_ids):
                sim.command(rid, 0.22, 0.9 * math.sin(0.05 * k + i))
        sim.step()
        if k % 10 == 0:
            for rid in sim.robot_ids:
                t0 = time.process_time()
                reference = detect_items(sim.render(rid))
                t1 = time.process_time()
                found = sim.detect_windowed(rid)
                t2 = time.process_time()
                full, windowed, frames = full + t1 - t0, windowed + t2 - t1, frames + 1
                differ += found != reference
    s = sim.render_stats
    sim.close()
    print(
        f"{robots:>6} {seed:>4} {frames:>6} {1e3 * full / frames:9.1f} {1e3 * windowed / frames:9.2f} {full / windowed:6.1f}x "
        f"{100 * s.skipped / frames:7.1f}% {100 * s.windowed / frames:7.1f}% "
        f"{100 * (s.full + s.fallback) / frames:5.1f}% {100 * s.pixel_share:7.1f}% {differ:>7}"
    )


def start_router(port: int) -> subprocess.Popen[bytes]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "deploy.router", "--port", str(port)],
        cwd=ROOT, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    time.sleep(1.0)
    return proc


def stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, 15)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, 9)
            proc.wait()


def env_for(port: int, namespace: str) -> dict[str, str]:
    return {**os.environ, "AURO_ZENOH_CONNECT": f"tcp/127.0.0.1:{port}", "AURO_NAMESPACE": namespace}


def process_rtf(port: int, robots: int, camera: str, sim_seconds: float, *extra: str) -> float:
    """Real-time factor `python -m simulator --speed max` reports for its run."""
    proc = subprocess.run(
        [sys.executable, "-m", "simulator", "--robots", str(robots), "--camera", camera, "--speed", "max",
         "--duration", str(sim_seconds), *extra],
        cwd=ROOT, env=env_for(port, f"bench{robots}{camera}"), capture_output=True, text=True, timeout=600, check=False,
    )  # fmt: skip
    match = re.search(r"mission over at sim [\d.]+ s after ([\d.]+) s wall \(x([\d.]+)\)", proc.stderr)
    if proc.returncode != 0 or match is None:
        raise RuntimeError(f"simulator failed ({proc.returncode}): {proc.stderr[-500:]}")
    return float(match.group(2))


async def paced_run(port: int, speed: str, lag: float, sim_seconds: float, tag: str) -> tuple[float, float, float, float]:
    """Final robot1 pose under a deterministic paced 10 Hz driver, and the wall time taken."""
    namespace = f"det{tag}"
    settings = ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",), namespace=namespace)
    async with Bus.open(settings) as bus:
        truth = bus.latest(keys.SIM_TRUTH, SimTruth)
        clock = Clock(bus, participant="bench-driver")
        await asyncio.sleep(0.3)
        proc = subprocess.Popen(  # noqa: ASYNC220 - a benchmark harness; the start is instant
            [sys.executable, "-m", "simulator", "--speed", speed, "--lag", str(lag), "--duration", str(sim_seconds)],
            cwd=ROOT, env=env_for(port, namespace), start_new_session=True, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        try:
            await clock.wait_started(30)
            start = time.monotonic()
            while clock.now < sim_seconds - 1e-9:
                tick = round(math.floor(clock.now * 10 + 1e-6) / 10, 9)  # command by tick: lag cannot leak in
                cmd = Twist(stamp=clock.now, linear_x=0.2, angular_z=1.5 * math.sin(0.7 * tick))
                bus.publish(keys.cmd_vel("robot1"), cmd)
                await clock.sleep_until(min(sim_seconds, round(tick + 0.1, 9)))
            wall = time.monotonic() - start
            await asyncio.to_thread(proc.wait, 60)
        finally:
            stop(proc)
        final = truth.value
        assert final is not None
        r = final.robots[0]
        return r.x, r.y, r.yaw, wall


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.sim", description=__doc__)
    parser.add_argument("--quick", action="store_true", help="shorter runs")
    args = parser.parse_args(argv)
    fast_s, render_s = (5.0, 1.0) if args.quick else (20.0, 4.0)

    print("== engine + message encoding, no bus (wall s per sim s; camera 10 Hz) ==")
    print(f"{'robots':>6} {'fast':>9} {'render':>9} {'full-frame':>10}")
    for robots in (1, 2, 3):
        fast, render = engine_cost(robots, "fast", fast_s), engine_cost(robots, "render", render_s * 2)
        full = engine_cost(robots, "render", render_s, full_frame_render=True)
        print(f"{robots:>6} {fast:9.4f} {render:9.4f} {full:10.4f}")

    print("\n== render camera per frame: full frame vs windows (CPU ms per frame; frames by outcome) ==")
    print(
        f"{'robots':>6} {'seed':>4} {'frames':>6} {'full ms':>9} {'windows':>9} {'gain':>7} {'skipped':>8} "
        f"{'windowed':>8} {'full':>6} {'pixels':>8} {'differ':>7}"
    )
    for robots, seed in ((1, 1), (3, 1), (3, 2)):
        render_frame_cost(robots, render_s * 2, seed)

    port = 17000 + os.getpid() % 1000
    router = start_router(port)
    try:
        print("\n== python -m simulator --speed max alone on a router (real-time factor) ==")
        print(f"{'robots':>6} {'fast':>9} {'render':>9} {'full-frame':>10}")
        for robots in (1, 2, 3):
            fast = process_rtf(port, robots, "fast", fast_s * 2)
            render = process_rtf(port, robots, "render", render_s * 4)
            full = process_rtf(port, robots, "render", render_s * 2, "--full-frame-render")
            print(f"{robots:>6} {fast:8.1f}x {render:8.1f}x {full:9.1f}x")

        print("\n== deterministic paced driver: --speed max vs --speed 1 (robot1 final pose) ==")
        seconds = 5.0 if args.quick else 10.0
        for lag in (0.0, 0.05):
            results: dict[str, Any] = {}
            for speed in ("max", "1"):
                results[speed] = asyncio.run(paced_run(port, speed, lag, seconds, f"{speed}{int(lag * 100)}"))
            (x1, y1, a1, w1), (x2, y2, a2, w2) = results["max"], results["1"]
            print(
                f"lag {lag:.2f}: max ({x1:.6f}, {y1:.6f}, {a1:.6f}) in {w1:.1f} s wall; "
                f"speed 1 ({x2:.6f}, {y2:.6f}, {a2:.6f}) in {w2:.1f} s wall; "
                f"position difference {math.hypot(x1 - x2, y1 - y2):.2e} m"
            )
    finally:
        stop(router)
    return 0


if __name__ == "__main__":
    sys.exit(main())
