"""Faults survived: one short mission in which every kind of process is SIGKILLed in turn.

One robot, 60 s of sim time at --speed max, through `deploy.chaos` (the runner of `auro up`):
the robot's controller, pose and nav planner, then the router, item assessment, random goal,
logger and recorder are each killed once. Every kill is followed by a restart within 2 s of
wall time (the runner's own records), the mission runs to its end, the robot drives again after
its processes were killed, log.csv is monotone with no item-log tick lost and ends on the
ground-truth score, and the recording verifies.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from conftest import free_port

from deploy.chaos import ChaosOptions, format_report, run_chaos

pytestmark = [pytest.mark.slow, pytest.mark.faults, pytest.mark.timeout(600)]

VICTIMS = (
    "controller-robot1", "pose-robot1", "nav_planner-robot1",
    "router", "item_assessment", "random_goal", "logger", "recorder",
)  # fmt: skip
RESTART_BOUND = 2.0  # [s] wall from SIGKILL to the new process


class TestEveryProcessKilled:
    async def test_mission_survives_a_kill_of_each_process_kind(self, tmp_path: Path) -> None:
        """Each kind killed once: restarted within 2 s, mission complete, log.csv whole and true, recording valid."""
        options = ChaosOptions(
            out=tmp_path, duration=60.0, kills=len(VICTIMS), seed=3, port=free_port(), victims=VICTIMS,
            start_margin=4.0, end_margin=15.0, namespace="chaos",
        )  # fmt: skip
        report = await run_chaos(options)
        text = format_report(report, len(VICTIMS))
        print(text)  # the figures, with -s

        assert report.result.exit_code == 0, text
        assert [k.process for k in report.kills] == list(VICTIMS), text
        for kill in report.kills:
            assert kill.restart_latency is not None and kill.restart_latency < RESTART_BOUND, text
            assert kill.back_on_bus is not None, text
        assert report.restarts["simulator"] == 0
        assert {name: n for name, n in report.restarts.items() if n} == dict.fromkeys(VICTIMS, 1), text
        assert report.log.counter_contiguous and report.log.monotone, text
        assert report.log.rows_lost == 0, text
        assert report.log.final["total_value"] == report.score == report.truth_score, text
        assert report.recording_valid, text
        assert report.travelled_after_last_kill.get("robot1", 0.0) > 0.2, text
