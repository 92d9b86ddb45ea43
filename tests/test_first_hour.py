"""The "first hour" list of issue 13: what a new user tripped over, each checked here."""

from __future__ import annotations

import asyncio
import io
import json
import sys
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import pytest
from test_bench_results import write_run

from bus_schema import keys, registry
from bus_schema.bus import Bus
from bus_schema.messages import Clock, EStopState
from deploy import cli, introspect
from deploy.bench import launch, plot, results
from deploy.progress import MissionMonitor, PlainDisplay


def _defaults(argv: list[str]) -> Any:
    """The parsed defaults of `auro argv` (parsing only: nothing runs)."""
    return cli.build_parser().parse_args(argv)


class TestBenchDefaults:
    def test_every_bench_command_defaults_to_auro_ups_strategy(self) -> None:
        """bench mission, speed and speed-check run `auro up`'s default strategy (fleet) unless told."""
        up = _defaults(["up"]).strategy
        assert up == launch.DEFAULT_STRATEGY == "fleet"
        assert _defaults(["bench", "mission"]).strategy == [up]
        assert _defaults(["bench", "speed"]).strategy == up
        assert _defaults(["bench", "speed-check"]).strategy == up
        assert launch.MissionSpec("x", Path("/o"), 1, 0, 10.0).strategy == up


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
