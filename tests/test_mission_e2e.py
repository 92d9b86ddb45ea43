"""End-to-end missions through `auro up` at --speed max: scoring, outputs that agree with ground
truth, a verifiable recording, and a fleet whose every robot works."""

from __future__ import annotations

import asyncio
import csv
import json
import os
import signal
import subprocess
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from conftest import ROOT, free_port

from bus_schema import keys
from bus_schema.bus import Bus, Envelope
from bus_schema.messages import FsmState, NavState, NavStatus, SimTruth
from bus_schema.zconfig import ZenohSettings

pytestmark = pytest.mark.slow


@dataclass
class Observed:
    """What a test watcher saw on the mission's own bus."""

    truth: SimTruth | None = None
    transitions: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    goals: dict[str, set[str]] = field(default_factory=lambda: defaultdict(set))


def start_mission(out: Path, port: int, robots: int, duration: float, strategy: str = "seed") -> subprocess.Popen[bytes]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("AURO_")}
    env["AURO_NAMESPACE"] = "e2e"
    command = [
        sys.executable, "-m", "deploy.cli", "up", "--robots", str(robots), "--duration", str(duration),
        "--seed", "0", "--speed", "max", "--out", str(out), "--port", str(port), "--strategy", strategy,
    ]  # fmt: skip
    return subprocess.Popen(command, cwd=ROOT, env=env, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


async def run_mission(tmp_path: Path, robots: int, duration: float, strategy: str = "seed") -> tuple[int, str, Observed]:
    """Run `auro up` while watching its bus; returns its exit code, output and observations."""
    port = free_port()
    proc = start_mission(tmp_path, port, robots, duration, strategy)
    seen = Observed()
    settings = ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",), namespace="e2e")
    try:
        async with Bus.open(settings) as bus:

            def on_truth(env: Envelope[SimTruth]) -> None:
                seen.truth = env.msg

            def on_state(env: Envelope[FsmState]) -> None:
                if env.msg.previous is not None:
                    seen.transitions[env.msg.robot_id] += 1

            def on_status(env: Envelope[NavStatus]) -> None:
                if env.msg.state is NavState.ACTIVE:
                    seen.goals[env.key.split("/")[0]].add(env.msg.goal_id)

            bus.latest(keys.SIM_TRUTH, SimTruth).on_update.append(on_truth)
            bus.latest(keys.ALL_STATES, FsmState).on_update.append(on_state)
            bus.latest(keys.ALL_NAV_STATUS, NavStatus).on_update.append(on_status)
            output, _ = await asyncio.to_thread(proc.communicate, timeout=150 + duration)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(30)
    return proc.returncode, output.decode(errors="replace"), seen


def final_row(path: Path) -> dict[str, str]:
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert rows, "log.csv has no rows"
    assert [int(r["counter"]) for r in rows] == list(range(1, len(rows) + 1))
    return rows[-1]


def verify_recording(path: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "rerun", "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120, check=False
    )


class TestMissions:
    async def test_one_robot_scores_and_outputs_agree(self, tmp_path: Path) -> None:
        """A 120 s one-robot mission scores; log.csv, summary.json and ground truth agree; the recording verifies."""
        code, output, seen = await run_mission(tmp_path, robots=1, duration=120)
        assert code == 0, output[-3000:]
        summary = json.loads((tmp_path / "summary.json").read_text())
        row = final_row(tmp_path / "log.csv")
        assert summary["score"] > 0, output[-3000:]
        assert int(row["total_value"]) == summary["score"]
        assert seen.truth is not None and seen.truth.score == summary["score"]
        assert float(row["sim_time"]) == pytest.approx(120.0, abs=0.2)
        for colour in ("RED", "GREEN", "BLUE"):
            assert int(row[f"{colour.lower()}_value"]) == summary["items"][colour]["value"]
            assert int(row[f"{colour.lower()}_count"]) == summary["items"][colour]["count"]
        assert all(n == 0 for n in summary["restarts"].values()), summary["restarts"]
        assert set(summary["git"]) == {"revision", "dirty"}  # provenance: the code that made the run
        verify = verify_recording(tmp_path / "recording.rrd")
        assert verify.returncode == 0, verify.stderr

    async def test_three_robots_all_work(self, tmp_path: Path) -> None:
        """In a 60 s three-robot fleet mission every robot changes state and sends navigation goals,
        the referee counts no violation, and `auro referee` agrees offline."""
        code, output, seen = await run_mission(tmp_path, robots=3, duration=60, strategy="fleet")
        assert code == 0, output[-3000:]
        for robot in ("robot1", "robot2", "robot3"):
            assert seen.transitions[robot] >= 2, (robot, dict(seen.transitions))
            assert len(seen.goals[robot]) >= 1, (robot, dict(seen.goals))
        summary = json.loads((tmp_path / "summary.json").read_text())
        assert int(final_row(tmp_path / "log.csv")["total_value"]) == summary["score"]
        assert seen.truth is not None and seen.truth.score == summary["score"]
        referee = summary["referee"]
        assert referee is not None, output[-3000:]
        assert referee["steps"] == 6000
        assert referee["violations"] == 0, referee["first"]
        offline = await asyncio.to_thread(
            subprocess.run, [sys.executable, "-m", "deploy.cli", "referee", str(tmp_path)], cwd=ROOT, capture_output=True,
            text=True, timeout=120, check=False,
        )  # fmt: skip
        assert offline.returncode == 0, offline.stdout + offline.stderr
        assert "agrees with summary.json" in offline.stdout
