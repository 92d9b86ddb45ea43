"""Bad input on a running fleet mission: malformed payloads on every key and queryable of the bus
registry, and valid but hostile commands and queries (top speeds, unreachable goals, cancels of
goals that are not active, edge-of-schema service requests), crash and restart nothing, are
refused with a log line or an error code, and leave the fuzzed robot's score close to a clean run
of the same seed.

Bound: the fuzzed score is at least the clean score less one blue item (15 points) and at least
half the clean score, and the clean run must score at least 20, so a robot the fuzzing cripples
(or that scores 0) fails. Valid messages on keys whose content is a fact the receivers must
believe (clock, e-stop, poses, item logs, ...) are left to `auro fuzz`: on an unauthenticated
bus a forged fact changes behaviour by design (the secure deployment's ACLs stop forgers).
"""

from __future__ import annotations

from pathlib import Path

import pytest
from conftest import free_port

from deploy.chaos import ChaosOptions, run_chaos
from deploy.fuzz import Fuzzer, fuzz_mission, summarise

pytestmark = [pytest.mark.slow, pytest.mark.faults, pytest.mark.timeout(900)]

# One fleet robot makes its first delivery near 50 sim s (seeds 3, 5 and 6 at 60 s: 51.1, 51.3,
# 52.0 s), so a 40 s mission scores 0 and no bound can tell a crippled robot; 120 s of seed 3
# scored 45 clean (seed 6: 10, its robot delivered once at 27 s).
DURATION = 120.0
SEED = 3
TOLERANCE = 15  # points: one blue item
# Registry keys whose hostile valid messages must be bounded or refused without disturbing the robot.
BOUNDED = ("{robot}/cmd_vel", "{robot}/nav/goal", "{robot}/nav/cancel", "svc/item_assessment", "svc/random_goal",
           "sim/item_log_history")  # fmt: skip
# Processes that subscribe to or serve fuzzed keys, so must log what they refused.
LISTENERS = ("simulator", "controller-robot1", "pose-robot1", "nav_planner-robot1", "logger", "recorder",
             "item_assessment", "random_goal", "world_model")  # fmt: skip


def options(out: Path) -> ChaosOptions:
    # In the lock step the clean run of the seed is exact, so the fuzzed run is compared with what
    # the same mission does without the fuzzer, not with one draw of a run-to-run spread (at the
    # default lag, seed 3 scored 15 to 75 in 120 s).
    return ChaosOptions(out=out, duration=DURATION, kills=0, seed=SEED, port=free_port(), namespace="fuzz", strategy="fleet",
                        lockstep=True)  # fmt: skip


class TestFuzzedMission:
    async def test_bad_input_everywhere_leaves_the_fleet_robot_scoring(self, tmp_path: Path) -> None:
        """No restart or traceback, malformed queries refused, unreachable goals refused, score near the clean run's."""
        clean = await run_chaos(options(tmp_path / "clean"))
        assert clean.result.exit_code == 0
        assert clean.score >= 20, f"clean run scored {clean.score}: too little for the bound to tell a crippled robot"

        fuzzer = Fuzzer(robots=1, per_key=24, seed=SEED, rounds=8, hostile_keys=BOUNDED)
        run = await fuzz_mission(options(tmp_path / "fuzzed"), fuzzer, start=3.0, end_margin=8.0)
        assert run.stats is not None, "the fuzzer did not finish before the mission ended"
        done, fuzzed = run.stats, run.report
        print(f"fuzzed: {summarise(done)}; score clean {clean.score}, fuzzed {fuzzed.score}")

        assert fuzzed.result.exit_code == 0
        assert not run.restarted, run.restarted
        assert not any(run.tracebacks.values()), run.tracebacks
        assert done.total >= 600
        assert sum(done.hostile_puts.values()) > 0 and sum(done.hostile_queries.values()) > 0
        assert not done.bad_replies, done.bad_replies[:3]
        assert not done.accepted_goals, done.accepted_goals[:3]
        assert {code.rsplit(": ", 1)[1] for code in done.replies} == {"BAD_REQUEST"}, done.replies
        assert "NO_REPLY" not in {code.rsplit(": ", 1)[1] for code in done.hostile_replies}, done.hostile_replies
        assert fuzzed.log.monotone and fuzzed.log.rows_lost == 0
        assert fuzzed.log.final["total_value"] == fuzzed.score == fuzzed.truth_score
        assert fuzzed.score >= clean.score - TOLERANCE and 2 * fuzzed.score >= clean.score, (clean.score, fuzzed.score)

        for name in LISTENERS:
            lines = run.refusal_lines.get(name, 0)
            assert lines, f"{name} logged no rejection"
            assert lines < done.total / 4, f"{name} logged {lines} rejections: not rate-limited"
