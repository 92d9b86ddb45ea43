"""Composition (`deploy.compose`, `auro up --compose`): several services in one process, with the
same flags, keys and messages as when each runs alone."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from conftest import ROOT, free_port, stop_group

from bus_schema import keys
from bus_schema.bus import Bus
from bus_schema.messages import ItemAssessmentReply, ItemAssessmentRequest, RandomGoalReply, RandomGoalRequest
from bus_schema.world import robot_ids
from deploy import compose, procfile
from deploy.compose import ComposeError


class TestCommandLine:
    def test_splits_name_and_commands(self) -> None:
        """NAME -- MODULE ARGS... -- MODULE ARGS...: one command per `--`, flags kept in order."""
        name, commands = compose.split_commands(["g", "--", "services.pose", "--robot", "robot1", "--", "services.logger"])
        assert name == "g" and commands == [["services.pose", "--robot", "robot1"], ["services.logger"]]

    @pytest.mark.parametrize(
        "argv",
        [[], ["--", "services.pose"], ["g"], ["g", "services.pose"], ["g", "--"], ["g", "--", "services.pose", "--"],
         ["g", "--", "--", "services.pose"]],
    )  # fmt: skip
    def test_refuses_a_malformed_line(self, argv: list[str]) -> None:
        """No name, no `--`, or an empty command is refused with a message."""
        with pytest.raises(ComposeError):
            compose.split_commands(argv)

    def test_collects_each_service_through_its_own_main(self) -> None:
        """Each module's main(argv) checks its own flags and hands over one named service."""
        parts = compose.collect([["services.item_assessment"], ["services.random_goal", "--seed", "3"]])
        assert [p.process for p in parts] == ["item_assessment", "random_goal"]

    def test_a_service_refusing_its_flags_refuses_the_composition(self, capsys: pytest.CaptureFixture[str]) -> None:
        """A bad flag of one service is its own argparse error, and nothing runs."""
        with pytest.raises(ComposeError, match=r"services\.pose: bad arguments"):
            compose.collect([["services.item_assessment"], ["services.pose", "--robot", "robot9"]])
        assert "--robot must be one of" in capsys.readouterr().err
        with pytest.raises(ComposeError, match="cannot import"):
            compose.collect([["services.nothing_here"]])
        assert compose.main(["g", "--", "services.pose", "--robots", "x"]) == 2

    def test_auro_up_groups_each_robot_and_the_light_services(self) -> None:
        """--compose: controller, pose and nav planner per robot; item assessment, random goal
        and logger together; the simulator, world model and recorder alone; flags unchanged."""
        params = {"robots": "2", "seed": "7", "duration": "60", "speed": "max", "camera": "fast", "strategy": "fleet",
                  "out": "/o", "obstacles_flag": "", "sim_extra": ""}  # fmt: skip
        specs = procfile.expand(procfile.load(procfile.DEFAULT_PROCFILE), params, robot_ids(2))
        grouped = {s.name: s for s in compose.groups(specs, robot_ids(2))}
        assert set(grouped) == {"robot1", "robot2", "services", "world_model", "recorder", "simulator"}
        alone = {s.name: s for s in specs}
        for name in ("world_model", "recorder", "simulator"):
            assert grouped[name] == alone[name]
        argv = list(grouped["robot2"].argv)
        assert argv[:4] == [sys.executable, "-m", "deploy.compose", "robot2"]
        commands = compose.split_commands(argv[3:])[1]
        assert commands == [list(alone[f"{k}-robot2"].argv[2:]) for k in ("controller", "pose", "nav_planner")]
        assert [c[0] for c in compose.split_commands(list(grouped["services"].argv[3:]))[1]] == [
            "services.item_assessment", "services.random_goal", "services.logger"]  # fmt: skip


@pytest.fixture
def composed(proc_env: dict[str, str], tmp_path: Path) -> Iterator[subprocess.Popen[bytes]]:
    with (tmp_path / "compose.log").open("wb") as log:  # the child has its own copy of the descriptor
        proc = subprocess.Popen(
            [sys.executable, "-m", "deploy.compose", "grp", "--", "services.item_assessment",
             "--", "services.random_goal", "--seed", "1"],
            cwd=ROOT, env=proc_env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
        )  # fmt: skip
    yield proc
    stop_group(proc)
    log.close()


class TestComposedProcess:
    async def test_serves_every_part_and_holds_every_token(self, bus: Bus, composed: subprocess.Popen[bytes]) -> None:
        """One process holds each service's token and the group's, and answers both services'
        queries over the bus as the separate processes do; SIGTERM stops it cleanly."""
        alive = bus.alive(keys.ALL_ALIVE)
        expected = {keys.alive(n) for n in ("item_assessment", "random_goal", "grp")}
        await asyncio.wait_for(alive.wait_for(lambda tokens: expected <= tokens), 30)
        request = RandomGoalRequest(robot_id="robot1", x=-3.0, y=0.0)
        goal = await bus.query(keys.SVC_RANDOM_GOAL, request, RandomGoalReply, timeout=5)
        assert abs(goal.x) < 5 and abs(goal.y) < 5
        reply = await bus.query(keys.SVC_ITEM_ASSESSMENT, ItemAssessmentRequest(items=[]), ItemAssessmentReply, timeout=5)
        assert reply.found is False
        assert stop_group(composed) == 0

    async def test_a_killed_composition_drops_every_token(self, bus: Bus, composed: subprocess.Popen[bytes]) -> None:
        """SIGKILL of the one process takes all its services' tokens down together."""
        alive = bus.alive(keys.ALL_ALIVE)
        names = {keys.alive(n) for n in ("item_assessment", "random_goal", "grp")}
        await asyncio.wait_for(alive.wait_for(lambda tokens: names <= tokens), 30)
        composed.kill()
        composed.wait(10)
        await asyncio.wait_for(alive.wait_for(lambda tokens: not (names & tokens)), 30)


@pytest.mark.slow
class TestComposedMission:
    def test_lock_step_writes_the_same_log_composed_or_not(self, tmp_path: Path) -> None:
        """In the lock step a mission is a function of its seed: composed, the same services must
        write the very log.csv of separate processes (2 robots, 20 sim s, fleet strategy)."""
        logs = []
        for flags in ([], ["--compose"]):
            out = tmp_path / ("composed" if flags else "separate")
            argv = [sys.executable, "-m", "deploy.cli", "up", "--robots", "2", "--duration", "20", "--seed", "1",
                    "--lockstep", "--out", str(out), "--port", str(free_port()), *flags]  # fmt: skip
            done = subprocess.run(argv, check=False, cwd=ROOT, capture_output=True, text=True, timeout=300)
            assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
            summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
            assert summary["exit_reason"] == "completed" and summary["compose"] == bool(flags)
            assert summary["referee"]["violations"] == 0
            logs.append((out / "log.csv").read_text(encoding="utf-8"))
            names = {p.name.removesuffix(".log") for p in (out / "logs").iterdir()}
            assert ({"robot1", "robot2", "services"} <= names) == bool(flags), names
        assert logs[0].count("\n") > 150
        assert logs[0] == logs[1]
