"""Bad input on a running mission: malformed payloads on every key of `bus_schema.keys` and
malformed queries to every queryable crash nothing, are logged (rate-limited), and leave the
score within noise of a clean run with the same seed.

Tolerance: one item of the highest value (15 points). With lock-step pacing a one-robot mission
repeats up to wall-clock effects (query timeouts, the simulator's 2 s stall skip under load); in
a 40 s mission those can shift at most the last delivery across the end, i.e. one item.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from conftest import free_port

from bus_schema.bus import Bus
from deploy.chaos import Chaos, ChaosOptions, run_chaos
from deploy.fuzz import Fuzzer, FuzzStats, summarise

pytestmark = [pytest.mark.slow, pytest.mark.faults, pytest.mark.timeout(900)]

DURATION = 40.0
SEED = 6
TOLERANCE = 15  # points: one blue item
LOGGED = ("dropped message on", "refused query on")
# Processes that subscribe to or serve fuzzed keys, so must log what they refused.
LISTENERS = ("simulator", "controller-robot1", "pose-robot1", "nav_planner-robot1", "logger", "recorder",
             "item_assessment", "random_goal")  # fmt: skip


def options(out: Path) -> ChaosOptions:
    return ChaosOptions(out=out, duration=DURATION, kills=0, seed=SEED, port=free_port(), namespace="fuzz")


class TestFuzzedMission:
    async def test_malformed_input_everywhere_changes_nothing(self, tmp_path: Path) -> None:
        """No restart, every query refused with BAD_REQUEST, rejections logged and rate-limited, score within one item."""
        clean = await run_chaos(options(tmp_path / "clean"))
        assert clean.result.exit_code == 0

        fuzzer = Fuzzer(robots=1, per_key=20, seed=SEED, rounds=8)
        stats: list[FuzzStats] = []

        async def fuzz(bus: Bus, chaos: Chaos) -> None:
            stats.append(await fuzzer.run(bus, lambda: chaos.monitor.sim_time, start=3.0, end=DURATION - 8.0))

        fuzzed = await run_chaos(options(tmp_path / "fuzzed"), extra=fuzz)
        assert stats, "the fuzzer did not finish before the mission ended"
        done = stats[0]
        print(f"fuzzed: {summarise(done)}; score clean {clean.score}, fuzzed {fuzzed.score}")

        assert fuzzed.result.exit_code == 0
        assert not any(fuzzed.restarts.values()), fuzzed.restarts
        assert done.total >= 400
        assert not done.bad_replies, done.bad_replies[:3]
        assert {code.rsplit(": ", 1)[1] for code in done.replies} == {"BAD_REQUEST"}, done.replies
        assert fuzzed.log.monotone and fuzzed.log.rows_lost == 0
        assert fuzzed.log.final["total_value"] == fuzzed.score == fuzzed.truth_score
        assert abs(fuzzed.score - clean.score) <= TOLERANCE

        logs = tmp_path / "fuzzed" / "logs"
        for name in LISTENERS:
            lines = [line for line in (logs / f"{name}.log").read_text().splitlines() if any(s in line for s in LOGGED)]
            assert lines, f"{name} logged no rejection"
            assert len(lines) < done.total / 4, f"{name} logged {len(lines)} rejections: not rate-limited"
            assert "Traceback" not in (logs / f"{name}.log").read_text(), name
