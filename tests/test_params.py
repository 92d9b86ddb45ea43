"""The parameters file (issue 13): schema, defaults, refusals, and param get/set on real processes."""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml
from conftest import ROOT, free_port, stop_group
from pydantic import BaseModel, ValidationError

from bus_schema import keys
from bus_schema import params as bp
from bus_schema.bus import Bus
from bus_schema.messages import ParamGet, ParamReply, ParamSet, RandomGoalReply, RandomGoalRequest
from deploy import cli
from deploy import params as dp
from services.controller import params as controller_params
from services.controller.fleet_types import FleetParams
from services.controller.oracle import OracleParams
from services.controller.seed import SeedParams
from services.controller.service import ControllerSettings
from services.mapping.fusion import FusionParams
from services.nav.costmap import CostmapParams
from services.nav.localiser import LocaliserParams
from services.nav.navigator import NavigatorParams
from services.nav_planner import params as nav_params
from services.pose import params as pose_params
from services.random_goal import params as goal_params
from services.random_goal.goal import GoalParams
from services.world_model import params as world_model_params

AURO = str(Path(sys.executable).parent / "auro")


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "params.yaml"
    path.write_text(text, encoding="utf-8")
    return path


class TestDefaults:
    def test_every_section_builds_the_services_own_defaults(self) -> None:
        """The default sections give exactly the dataclasses the services use without a file."""
        s = dp.defaults()
        assert nav_params.navigator_params(s["nav_planner"]) == NavigatorParams()
        assert nav_params.costmap_params(s["nav_planner"]) == CostmapParams()
        assert pose_params.localiser_params(s["pose"]) == LocaliserParams()
        assert goal_params.goal_params(s["random_goal"]) == GoalParams()
        base = ControllerSettings("robot1")
        tuning = (FleetParams(), OracleParams(), SeedParams())
        assert controller_params.settings(base, s["controller"]) == dataclasses.replace(base, tuning=tuning)
        assert world_model_params.check(s["world_model"]) == (FusionParams(), world_model_params.ServiceParams())

    def test_the_printed_file_loads_back_as_the_defaults(self, tmp_path: Path) -> None:
        """`auro params` output is valid YAML whose values are the defaults, float for float."""
        text = dp.render(dp.defaults())
        loaded = dp.load(write(tmp_path, text))
        assert {k: v.model_dump() for k, v in loaded.items()} == {k: v.model_dump() for k, v in dp.defaults().items()}
        assert set(yaml.safe_load(text)) == set(dp.SECTIONS)

    def test_every_parameter_has_unit_range_and_description(self) -> None:
        for name, section in dp.defaults().items():
            for p in bp.infos(section):
                assert p.unit and p.description, f"{name}.{p.name}"
                if not isinstance(p.value, (bool, str)):
                    assert p.minimum is not None and p.maximum is not None, f"{name}.{p.name}"
                    assert p.minimum <= p.value <= p.maximum, f"{name}.{p.name}"

    def test_each_line_of_the_file_states_unit_range_and_liveness(self) -> None:
        text = dp.render(dp.defaults())
        assert "    max_linear: 0.26  # [m/s] 0..0.26, live: " in text
        assert "    inflation_radius: 0.55  # [m] 0..3: " in text  # not live

    def test_auro_params_prints_the_file(self, capsys: pytest.CaptureFixture[str]) -> None:
        assert dp.cmd_params(argparse.Namespace(check=None), argparse.ArgumentParser()) == 0
        assert capsys.readouterr().out == dp.render(dp.defaults())


class TestRefusals:
    @pytest.mark.parametrize(
        ("text", "expected"),
        [
            ("nav_planner:\n  controller:\n    max_speed: 0.2\n", "nav_planner.controller.max_speed: unknown key"),
            ("nav_planner:\n  controller:\n    max_linear: 0.5\n", "nav_planner.controller.max_linear: Input should be less"),
            ("nav_planner:\n  controller:\n    max_linear: '0.2'\n", "nav_planner.controller.max_linear: Input should"),
            ("nav_planner:\n  planner:\n    smooth_iterations: 3.0\n", "nav_planner.planner.smooth_iterations: Input should"),
            ("pose:\n  localiser:\n    huber: true\n", "pose.localiser.huber: Input should be a valid number"),
            ("pose:\n  localiser:\n    huber: .nan\n", "pose.localiser.huber: Input should be a finite number"),
            ("world:\n  x: 1\n", "world: unknown key"),
            ("random_goal:\n  goal:\n    min_distance: 3.0\n", "random_goal: need 0 < min_distance <= max_distance"),
            ("- 1\n- 2\n", "must be a mapping of service sections"),
            ("nav_planner: [\n", "not YAML"),
        ],
    )  # fmt: skip
    def test_a_bad_file_is_refused_naming_the_key(self, tmp_path: Path, text: str, expected: str) -> None:
        with pytest.raises(bp.ParamsError, match=r".*") as info:
            dp.load(write(tmp_path, text))
        assert expected in str(info.value)

    def test_a_partial_file_keeps_the_other_defaults(self, tmp_path: Path) -> None:
        loaded = dp.load(write(tmp_path, "nav_planner:\n  navigator:\n    replan_period: 2\n"))
        assert nav_params.navigator_params(loaded["nav_planner"]) == NavigatorParams(replan_period=2.0)
        assert loaded["pose"] == pose_params.Section()

    def test_auro_up_refuses_a_bad_file_before_anything_starts(
        self, tmp_path: Path, capsys: pytest.CaptureFixture[str]
    ) -> None:
        bad = write(tmp_path, "nav_planner:\n  costmap:\n    inflation_radius: -1\n")
        out = tmp_path / "out"
        with pytest.raises(SystemExit) as exit_info:
            cli.main(["up", "--params", str(bad), "--out", str(out), "--port", str(free_port())])
        assert exit_info.value.code == 2
        assert "nav_planner.costmap.inflation_radius: Input should be greater than or equal to 0" in capsys.readouterr().err
        assert not (out / "logs").exists()

    def test_a_service_refuses_a_bad_file_with_exit_2(self, tmp_path: Path) -> None:
        bad = write(tmp_path, "random_goal:\n  goal:\n    tries: 0\n")
        proc = subprocess.run(
            [sys.executable, "-m", "services.random_goal", "--params", str(bad)],
            cwd=ROOT, capture_output=True, text=True, timeout=60, check=False,
        )  # fmt: skip
        assert proc.returncode == 2
        assert "random_goal.goal.tries" in proc.stderr

    def test_auro_param_refuses_a_bad_name_before_connecting(self, capsys: pytest.CaptureFixture[str]) -> None:
        assert cli.main(["param", "set", "random_goal", "tries", "3", "--port", "1"]) == 2
        assert "tries" in capsys.readouterr().err


class TestParamServer:
    def server(self) -> tuple[bp.ParamServer, list[BaseModel]]:
        seen: list[BaseModel] = []
        server = bp.ParamServer("random_goal", goal_params.Section())

        def watch(section: BaseModel) -> None:
            goal_params.goal_params(section)  # raises ValueError on min > max
            seen.append(section)

        server.watch(watch)
        return server, seen

    def test_get_one_and_all(self) -> None:
        server, _ = self.server()
        (one,) = server.get(ParamGet(name="goal.tries")).params
        assert (one.value, one.unit, one.live, one.minimum) == (40, "-", True, 1.0)
        assert len(server.get(ParamGet()).params) == 4

    def test_a_live_set_is_applied_and_watched(self) -> None:
        server, seen = self.server()
        reply = server.set(ParamSet(name="goal.max_distance", value=2))
        assert reply.accepted and reply.params[0].value == 2.0
        assert goal_params.goal_params(server.current).max_distance == 2.0
        assert len(seen) == 1

    @pytest.mark.parametrize(
        ("name", "value", "reason"),
        [
            ("goal.clearance", 0.1, "random_goal.goal.clearance is not live"),
            ("goal.bogus", 1, "unknown parameter 'goal.bogus'"),
            ("goal.tries", 0, "random_goal.goal.tries: Input should be greater than or equal to 1"),
            ("goal.tries", 2.5, "random_goal.goal.tries: Input should be a valid integer"),
            ("goal.max_distance", True, "random_goal.goal.max_distance: Input should be a valid number"),
            ("goal.max_distance", 0.5, "random_goal.goal.max_distance: need 0 < min_distance <= max_distance"),
        ],
    )
    def test_a_bad_set_is_refused_and_changes_nothing(self, name: str, value: bool | float, reason: str) -> None:
        server, _ = self.server()
        before = server.current
        reply = server.set(ParamSet(name=name, value=value))
        assert not reply.accepted
        assert reason in reply.reason
        assert server.current == before

    def test_a_malformed_name_fails_validation(self) -> None:
        with pytest.raises(ValidationError):
            ParamSet(name="tries", value=3)


@pytest.fixture
def params_file(tmp_path: Path) -> Path:
    return write(tmp_path, "random_goal:\n  goal:\n    tries: 7\npose:\n  localiser:\n    max_iterations: 9\n")


def _run(cmd: list[str], env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=60, check=False)


def _start(argv: list[str], env: dict[str, str], tmp_path: Path) -> subprocess.Popen[bytes]:
    with (tmp_path / "proc.log").open("wb") as log:  # the child has its own copy of the descriptor
        return subprocess.Popen([sys.executable, "-m", *argv], cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)  # fmt: skip


async def _alive(bus: Bus, *processes: str) -> None:
    """Wait for the processes' liveliness tokens (their queryables are declared before them)."""
    expected = {keys.alive(p) for p in processes}
    await asyncio.wait_for(bus.alive(keys.ALL_ALIVE).wait_for(lambda tokens: expected <= tokens), 30)


async def _ask(bus: Bus, key: str, request: ParamGet | ParamSet) -> ParamReply:
    return await bus.query(key, request, ParamReply, timeout=5.0)


@pytest.fixture
def random_goal(proc_env: dict[str, str], params_file: Path, tmp_path: Path) -> Iterator[subprocess.Popen[bytes]]:
    proc = _start(["services.random_goal", "--seed", "1"], proc_env | {bp.PARAMS_ENV: str(params_file)}, tmp_path)
    yield proc
    stop_group(proc)


@pytest.fixture
def composed(proc_env: dict[str, str], params_file: Path, tmp_path: Path) -> Iterator[subprocess.Popen[bytes]]:
    argv = ["deploy.compose", "grp", "--", "services.random_goal", "--seed", "1", "--params", str(params_file),
            "--", "services.pose", "--robot", "robot1", "--params", str(params_file)]  # fmt: skip
    proc = _start(argv, proc_env, tmp_path)
    yield proc
    stop_group(proc)


class TestOnTheBus:
    async def test_a_process_serves_its_file_values_and_takes_a_live_set(
        self, bus: Bus, random_goal: subprocess.Popen[bytes], proc_env: dict[str, str], router_port: int
    ) -> None:
        """random_goal reads $AURO_PARAMS; param/get shows the file's value; a live set changes it; others are refused."""
        await _alive(bus, "random_goal")
        reply = await _ask(bus, bp.get_key("random_goal"), ParamGet(name="goal.tries"))
        assert (reply.process, reply.params[0].value) == ("random_goal", 7)
        reply = await _ask(bus, bp.set_key("random_goal"), ParamSet(name="goal.clearance", value=0.2))
        assert not reply.accepted and "not live" in reply.reason
        # The CLI, as a user runs it, on the same router and namespace.
        cmd = [AURO, "param", "set", "random_goal", "goal.tries", "12", "--port", str(router_port)]
        done = await asyncio.to_thread(_run, cmd, proc_env)
        assert done.returncode == 0, done.stderr
        assert "random_goal goal.tries: 12" in done.stdout
        reply = await _ask(bus, bp.get_key("random_goal"), ParamGet(name="goal.tries"))
        assert reply.params[0].value == 12
        cmd = [AURO, "param", "set", "random_goal", "goal.tries", "0", "--port", str(router_port)]
        done = await asyncio.to_thread(_run, cmd, proc_env)
        assert done.returncode == 1
        assert "random_goal.goal.tries: Input should be greater than or equal to 1" in done.stderr
        # The service still answers its own queryable after the refused set.
        request = RandomGoalRequest(robot_id="robot1", x=-3.5, y=0.0)
        goal = await bus.query(keys.SVC_RANDOM_GOAL, request, RandomGoalReply, timeout=5.0)
        assert goal.x > -3.975

    async def test_each_composed_service_serves_under_its_own_process_name(
        self, bus: Bus, composed: subprocess.Popen[bytes]
    ) -> None:
        """`auro up --compose` keeps each service's process name: pose-robot1 and random_goal answer in one process."""
        await _alive(bus, "pose-robot1", "random_goal", "grp")
        reply = await _ask(bus, bp.get_key("pose-robot1"), ParamGet(name="localiser.max_iterations"))
        assert (reply.process, reply.params[0].value) == ("pose-robot1", 9)
        reply = await _ask(bus, bp.set_key("pose-robot1"), ParamSet(name="localiser.max_iterations", value=5))
        assert reply.accepted and reply.params[0].value == 5
        reply = await _ask(bus, bp.get_key("random_goal"), ParamGet(name="goal.tries"))
        assert (reply.process, reply.params[0].value) == ("random_goal", 7)

