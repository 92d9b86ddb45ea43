"""Real two-robot missions. `auro up --strategy fleet`: it scores, the shared world model publishes
its map, and no item is ever claimed by two robots at once (by id, nor two ids that are one
physical item per ground truth). `--strategy oracle`: it scores, and its claims, settled between
the robots without a world model, never overlap either."""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from conftest import ROOT, free_port

from bus_schema import keys
from bus_schema.bus import Bus, Envelope
from bus_schema.messages import FleetState, SimTruth, WorldItems
from bus_schema.zconfig import ZenohSettings

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]  # a 60 s mission on a shared 2-core machine

DURATION = 60.0


@dataclass
class Watch:
    claims: dict[str, tuple[float, tuple[int, ...]]] = field(default_factory=dict)
    claimed_ever: set[int] = field(default_factory=set)
    overlaps: list[str] = field(default_factory=list)
    world: WorldItems | None = None
    truth: SimTruth | None = None
    maps: int = 0

    def on_state(self, env: Envelope[FleetState]) -> None:
        msg = env.msg
        self.claims[msg.robot_id] = (msg.stamp, tuple(msg.claimed))
        self.claimed_ever.update(msg.claimed)
        mine = set(msg.claimed)
        for robot, (_, theirs) in self.claims.items():
            if robot != msg.robot_id and mine & set(theirs):
                self.overlaps.append(f"{msg.robot_id} and {robot} both claim {sorted(mine & set(theirs))} at {msg.stamp:.2f}")
        self._physical(msg.stamp)

    def _physical(self, stamp: float) -> None:
        """Claimed ids of different robots must not be the same true item."""
        if self.world is None or self.truth is None:
            return
        where = {i.item_id: (i.x, i.y) for i in self.world.items}
        free = [(t.x, t.y, t.item_id) for t in self.truth.items if t.held_by is None]
        owner: dict[int, str] = {}
        for robot, (_, ids) in self.claims.items():
            for tid in ids:
                if tid not in where or not free:
                    continue
                x, y = where[tid]
                d, true_id = min((math.hypot(x - tx, y - ty), i) for tx, ty, i in free)
                if d > 0.1:
                    continue
                if owner.setdefault(true_id, robot) != robot:
                    self.overlaps.append(f"true item {true_id} claimed by {owner[true_id]} and {robot} at {stamp:.2f}")


def start_mission(out: Path, port: int, strategy: str = "fleet", duration: float = DURATION) -> subprocess.Popen[bytes]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("AURO_")}
    env["AURO_NAMESPACE"] = "fleet"
    command = [
        sys.executable, "-m", "deploy.cli", "up", "--robots", "2", "--duration", str(duration), "--seed", "3",
        "--speed", "max", "--out", str(out), "--port", str(port), "--strategy", strategy,
    ]  # fmt: skip
    return subprocess.Popen(command, cwd=ROOT, env=env, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


async def run_watched(
    out: Path, strategy: str, duration: float, watch: Watch, subscribe: Callable[[Bus], None] = lambda bus: None
) -> dict[str, Any]:
    """Run a two-robot mission, feeding every FleetState (and whatever `subscribe` declares) to
    `watch`; assert it exits 0 and return its summary."""
    port = free_port()
    proc = start_mission(out, port, strategy, duration)
    try:
        async with Bus.open(ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",), namespace="fleet")) as bus:
            bus.latest(keys.ALL_FLEET_STATES, FleetState).on_update.append(watch.on_state)
            subscribe(bus)
            output, _ = await asyncio.to_thread(proc.communicate, timeout=240 + duration)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(30)
    text = output.decode(errors="replace")
    assert proc.returncode == 0, text[-3000:]
    summary: dict[str, Any] = json.loads((out / "summary.json").read_text())
    return summary


async def test_fleet_mission_scores_and_never_double_claims(tmp_path: Path) -> None:
    """Two fleet robots for 60 s: the score is positive and claims never overlap."""
    watch = Watch()

    def on_world(env: Envelope[WorldItems]) -> None:
        watch.world = env.msg
        watch.maps += 1

    def on_truth(env: Envelope[SimTruth]) -> None:
        watch.truth = env.msg

    def subscribe(bus: Bus) -> None:
        bus.latest(keys.WORLD_ITEMS, WorldItems).on_update.append(on_world)
        bus.latest(keys.SIM_TRUTH, SimTruth).on_update.append(on_truth)

    summary = await run_watched(tmp_path, "fleet", DURATION, watch, subscribe)
    assert summary["strategy"] == "fleet"
    assert summary["score"] > 0
    assert summary["restarts"].get("world_model", 0) == 0
    assert watch.maps > 10, "the world model published no map"
    assert watch.claimed_ever, "no robot ever claimed an item"
    assert set(watch.claims) == {"robot1", "robot2"}
    assert watch.overlaps == []


ORACLE_DURATION = 90.0  # the oracle's first deliveries come after upgrade trips of about a minute


async def test_oracle_mission_scores_and_never_double_claims(tmp_path: Path) -> None:
    """Two oracle robots for 90 s: both warn that they read ground truth, the score is positive,
    and no item id (true ids here) is claimed by both at once."""
    watch = Watch()
    summary = await run_watched(tmp_path, "oracle", ORACLE_DURATION, watch)
    assert summary["strategy"] == "oracle"
    assert summary["score"] > 0
    for robot in ("robot1", "robot2"):
        log = (tmp_path / "logs" / f"controller-{robot}.log").read_text(encoding="utf-8")
        assert "READS GROUND TRUTH" in log, robot
    assert watch.claimed_ever, "no robot ever claimed an item"
    assert set(watch.claims) == {"robot1", "robot2"}
    assert watch.overlaps == []
