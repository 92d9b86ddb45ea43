"""Faults survived: one short fleet mission in which every kind of process is SIGKILLed in turn.

Two robots, the default `fleet` strategy, 60 s of sim time at --speed max, through
`deploy.chaos` (the runner of `auro up`), after a clean run of the same seed: a controller, a
pose service and a nav planner, the world model, the router, item assessment, random goal,
logger and recorder are each killed once. Every kill is followed by a restart within 2 s of wall
time (the runner's own records), the mission runs to its end, the robots drive again after their
processes were killed, log.csv is monotone with no item-log tick lost, has the row of every
ItemLog the simulator published (recorded on chaos's own subscription) and ends on the
ground-truth score, no two robots claim one item once a restart has settled, and the recording
verifies. The score is above 0 and at most SCORE_LOSS below the clean run's. The clean run is
in the exact lock step (it scores 35, the same every time): at the default lag a clean run of
this seed scored 0, 20 and 30 in three runs here, and one that scored 0 failed the test's check
that the clean mission scores at all.

SCORE_LOSS, two blue items: this mission (2 robots, 60 s, these nine kills) scored clean/chaos
20/35, 35/10 and 35/25 in three runs of this test (seed 3), and 5/10, 25/30, 10/20 with `auro chaos` on
seeds 4, 5, 6 (README). A 60 s mission scores a handful of items and the same seed's clean runs
alone differ by 15, so one item of slack failed a run; two items hold every measured run. The
bound with `score > 0` fails a fleet crippled by a kill (alive but scoring nothing); a sharper one
needs missions longer than CI affords.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from conftest import free_port

from deploy.chaos import ChaosOptions, format_report, run_with_clean

pytestmark = [pytest.mark.slow, pytest.mark.faults, pytest.mark.timeout(600)]

VICTIMS = (
    "controller-robot1", "world_model", "pose-robot2", "nav_planner-robot1",
    "router", "item_assessment", "random_goal", "logger", "recorder",
)  # fmt: skip
RESTART_BOUND = 2.0  # [s] wall from SIGKILL to the new process
SCORE_LOSS = 30  # [points] the chaos run may score this much below the clean run; see the module docstring


class TestEveryProcessKilled:
    async def test_mission_survives_a_kill_of_each_process_kind(self, tmp_path: Path) -> None:
        """Each kind killed once: restarted within 2 s, mission complete, log.csv whole and true, recording valid."""
        options = ChaosOptions(
            out=tmp_path, duration=60.0, kills=len(VICTIMS), robots=2, seed=3, port=free_port(), victims=VICTIMS,
            start_margin=4.0, end_margin=15.0, namespace="chaos",
        )  # fmt: skip
        assert options.strategy == "fleet"
        report, clean = await run_with_clean(options, clean_lockstep=True)
        text = format_report(report, len(VICTIMS))
        print(text)  # the figures, with -s

        assert clean is not None
        assert clean.ok and not clean.kills, format_report(clean, 0)
        assert report.result.exit_code == 0, text
        assert [k.process for k in report.kills] == list(VICTIMS), text
        for kill in report.kills:
            assert kill.restart_latency is not None and kill.restart_latency < RESTART_BOUND, text
            assert kill.back_on_bus is not None, text
        assert report.restarts["simulator"] == 0
        assert {name: n for name, n in report.restarts.items() if n} == dict.fromkeys(VICTIMS, 1), text
        assert report.log.counter_contiguous and report.log.monotone, text
        assert report.log.rows_lost == 0, text
        assert report.sim_log.ok and report.sim_log.rows_missing == 0, text
        assert report.log.final["total_value"] == report.score == report.truth_score, text
        assert report.claims.claims_seen > 0, text  # the audit saw claims to judge
        assert report.claims.settled == [], text
        assert not report.referee_present or report.referee_violations == 0, text
        assert report.recording_valid, text
        for robot in ("robot1", "robot2"):
            assert report.travelled_after_last_kill.get(robot, 0.0) > 0.2, text
        assert report.clean_score is not None and report.clean_score > 0, text
        assert report.score > 0, text
        assert report.score >= report.clean_score - SCORE_LOSS, text
        assert report.ok, text
