"""The "first hour" list of issue 13: what a new user tripped over, each checked here."""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import pytest
from conftest import ROOT, free_port
from test_bench_results import write_run

from bus_schema import keys, registry
from bus_schema.bus import Bus
from bus_schema.messages import Clock, EStopState
from bus_schema.world import DEFAULT_STRATEGY
from deploy import cli, introspect
from deploy.bench import launch, plot, results
from deploy.progress import MissionMonitor, PlainDisplay, watch_commands
from deploy.runner import RunResult


def _defaults(argv: list[str]) -> Any:
    """The parsed defaults of `auro argv` (parsing only: nothing runs)."""
    return cli.build_parser().parse_args(argv)


class TestBenchDefaults:
    def test_every_bench_command_defaults_to_auro_ups_strategy(self) -> None:
        """bench mission, speed and speed-check run `auro up`'s default strategy (fleet) unless told."""
        up = _defaults(["up"]).strategy
        assert up == DEFAULT_STRATEGY == "fleet"
        assert _defaults(["bench", "mission"]).strategy == [up]
        assert _defaults(["bench", "speed"]).strategy == up
        assert _defaults(["bench", "speed-check"]).strategy == up
        assert launch.MissionSpec("x", Path("/o"), 1, 0, 10.0).strategy == up

    def test_every_process_and_command_defaults_to_the_one_default(self) -> None:
        """chaos, fuzz, bench profile, the controller and the world model default to
        bus_schema.world.DEFAULT_STRATEGY, as `auro up` does."""
        from services.controller.service import ControllerSettings  # noqa: PLC0415
        from services.world_model.service import WorldModelSettings  # noqa: PLC0415

        for command in (["chaos"], ["fuzz"], ["bench", "profile"]):
            assert _defaults(command).strategy == DEFAULT_STRATEGY, command
        assert ControllerSettings.strategy == WorldModelSettings.strategy == DEFAULT_STRATEGY


class TestBenchReport:
    def test_report_without_a_bench_says_what_is_missing_and_what_to_run(
        self, tmp_path: Path, capsys: pytest.CaptureFixture[str]
    ) -> None:
        """`auro bench report DIR` with no DIR/runs names the missing folder and the command that makes one."""
        with pytest.raises(SystemExit) as info:
            cli.main(["bench", "report", str(tmp_path / "bench")])
        assert info.value.code == 2
        err = capsys.readouterr().err
        assert f"{tmp_path / 'bench' / 'runs'}: it is missing" in err
        assert "auro bench mission" in err

    def test_an_empty_runs_folder_is_named_empty(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        (tmp_path / "runs").mkdir()
        with pytest.raises(SystemExit):
            cli.main(["bench", "report", str(tmp_path)])
        assert "it is empty" in capsys.readouterr().err

    def test_a_single_run_prints_no_spread(self, tmp_path: Path) -> None:
        """With one run per configuration the table prints the value alone, not `± 0.0`; with two, mean ± std."""
        write_run(tmp_path, "fleet", 1, 100, [(2.0, "BLUE")])
        write_run(tmp_path, "seed", 1, 100, [(2.0, "RED")])
        write_run(tmp_path, "seed", 1, 101, [(2.0, "RED"), (3.0, "RED")])
        runs, _ = results.load_runs(tmp_path / "runs")
        table = results.markdown(results.aggregate(runs))
        fleet = next(line for line in table.splitlines() if line.startswith("| fleet |"))
        seed = next(line for line in table.splitlines() if line.startswith("| seed |"))
        assert "±" not in fleet and "| 15.0 |" in fleet
        assert "| 7.5 ± 3.5 |" in seed

    def test_the_figure_gives_each_strategy_its_own_colour(self, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
        """Two strategies on the same fleet size are drawn in different colours (they shared one per fleet size)."""
        write_run(tmp_path, "fleet", 1, 100, [(2.0, "BLUE"), (5.0, "RED")])
        write_run(tmp_path, "seed", 1, 100, [(2.0, "RED"), (6.0, "RED")])
        write_run(tmp_path, "seed", 2, 100, [(3.0, "RED"), (4.0, "RED")])
        runs, _ = results.load_runs(tmp_path / "runs")
        figures: list[Any] = []
        monkeypatch.setattr(plot.plt, "close", figures.append)
        plot.score_vs_time(runs, results.aggregate(runs), tmp_path / "fig.png")
        fits = {line.get_label().split(":")[0]: line for line in figures[0].axes[0].get_lines() if "best fit" in line.get_label()}
        assert fits["best fit fleet 1R"].get_color() != fits["best fit seed 1R"].get_color()
        assert fits["best fit seed 1R"].get_color() == fits["best fit seed 2R"].get_color()
        assert fits["best fit seed 1R"].get_linestyle() != fits["best fit seed 2R"].get_linestyle()
        plt.close(figures[0])
        assert len(set(plot.strategy_colours(["seed", "fleet", "oracle", "a", "b", "c"]).values())) == 6


class TestCallExamples:
    def test_every_queryable_has_an_example_that_validates(self) -> None:
        """`auro call --example KEY` builds a request each queryable's type accepts (what `auro call` checks)."""
        served = {e.key for e in registry.queryables()}
        services = {"sim/item_log_history", "svc/item_assessment", "svc/random_goal", "{robot}/nav/goal", "{robot}/nav/cancel"}
        assert services <= served
        for entry in (e for e in registry.queryables() if e.key in services):
            key = entry.instance(robot="robot1") if entry.per_robot else entry.key
            text = introspect.example_request(key, "auro")
            _, request = introspect.check_call(key, text, "auro")
            assert json.loads(text) == json.loads(request.model_dump_json(include=set(json.loads(text))))

    def test_the_example_is_printed_and_a_topic_is_refused(self, capsys: pytest.CaptureFixture[str]) -> None:
        assert cli.main(["call", "--example", "svc/random_goal"]) == 0
        out, err = capsys.readouterr()
        assert json.loads(out) == {"x": 0.0, "y": 0.0} and "auro call svc/random_goal" in err
        assert cli.main(["call", "--example", "robot1/pose"]) == 2
        assert "'robot1/pose' is a topic, not a queryable" in capsys.readouterr().err


class TestPorts:
    def test_the_printed_commands_name_the_missions_port(self) -> None:
        """`auro up --port P` prints watch, e-stop and view commands for P (the zenoh config file is fixed to 7447)."""
        lines = watch_commands(7601, "auro", "out/x")
        watch = next(line for line in lines if line.startswith("watch:"))
        assert "--connect tcp/127.0.0.1:7601" in watch and "--line '{key}: {value}'" in watch
        assert "grep -v '^auro/pace/'" in watch
        assert any("auro estop on --port 7601" in line for line in lines)
        assert any("rerun out/x/recording.rrd" in line for line in lines)
        assert not any("--port" in line for line in watch_commands(7447, "auro", "out") if line.startswith("e-stop"))

    def test_estop_without_a_router_names_the_port_and_the_flag(self, capsys: pytest.CaptureFixture[str]) -> None:
        port = free_port()
        assert cli.main(["estop", "on", "--port", str(port)]) == 1
        assert f"no router listens on 127.0.0.1:{port}" in capsys.readouterr().err


class TestSummary:
    def test_an_interrupted_run_records_the_exit_status_it_returns(self, tmp_path: Path) -> None:
        """summary.json's exit_code is auro up's exit status: 130 after ^C (it said 1)."""
        args = argparse.Namespace(robots=1, seed=0, duration=10.0, speed="max", strategy="fleet", camera="fast",
                                  no_obstacles=False, odom_noise=None, lockstep=False, port=7447)  # fmt: skip
        result = RunResult(1, "interrupted", "stop requested", {}, 0.0, 1.0)
        summary = cli.build_summary(args, result, MissionMonitor(10.0), [], tmp_path)
        assert summary["exit_code"] == 128 + signal.SIGINT == cli.EXIT_ON_SIGNAL["interrupted"]
        completed = RunResult(0, "completed", "done", {}, 0.0, 1.0)
        assert cli.build_summary(args, completed, MissionMonitor(10.0), [], tmp_path)["exit_code"] == 0


class TestBrokenPipe:
    def test_a_closed_stdout_ends_any_command_quietly(self, tmp_path: Path) -> None:
        """A reader that goes away (`| head`) ends the command with exit 0 and no BrokenPipeError traceback."""
        command = [sys.executable, "-m", "deploy.cli", "map", str(tmp_path / "map")]
        proc = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        assert proc.stdout is not None and proc.stderr is not None
        proc.stdout.close()  # before the command has written anything: its first write fails
        with proc.stderr:
            err = proc.stderr.read().decode()
        assert proc.wait(timeout=60) == 0, err
        assert "Traceback" not in err and "BrokenPipeError" not in err
        assert (tmp_path / "map" / "map.yaml").is_file()


async def until(condition: Any, timeout: float = 10.0) -> None:
    """Wait for `condition()` (state filled in by a subscription) within `timeout` [s] wall."""
    deadline = asyncio.get_running_loop().time() + timeout
    while not condition():
        if asyncio.get_running_loop().time() > deadline:
            raise TimeoutError("condition not met")
        await asyncio.sleep(0.02)


class TestEStopInTheProgressLine:
    async def test_the_progress_line_shows_the_applied_stop(self, bus: Bus, bus2: Bus) -> None:
        """`auro up`'s monitor reads sim/estop: the plain line names the stop while it holds, at once
        when it changes (not only every 5 s), and drops it once released."""
        monitor = MissionMonitor(duration=60.0)
        monitor.attach(bus2)
        out = io.StringIO()
        display = PlainDisplay(out)
        bus.publish(keys.CLOCK, Clock(stamp=1.0))
        await until(lambda: monitor.sim_time == 1.0)
        display.refresh(monitor)
        assert "E-STOP" not in out.getvalue()
        bus.publish(keys.SIM_ESTOP, EStopState(stamp=2.0, engaged=True, source="cli", since=2.0))
        await until(lambda: monitor.estop_engaged)
        display.refresh(monitor)
        assert out.getvalue().splitlines()[-1].endswith("E-STOP (by cli since sim 2.0 s)")
        bus.publish(keys.SIM_ESTOP, EStopState(stamp=3.0, engaged=False, source="cli", since=3.0))
        await until(lambda: not monitor.estop_engaged)
        display.refresh(monitor)
        lines = out.getvalue().splitlines()
        assert len(lines) == 3 and "E-STOP" not in lines[-1]


if __name__ == "__main__":
    sys.exit(pytest.main([__file__]))
