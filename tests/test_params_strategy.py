"""The parameters file's strategy and world model sections (issue 13): every tunable listed, its
defaults the dataclasses' own, bad values refused by full name, and the file's values reaching
the controller's strategies and the world model."""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any, cast

import pytest
import yaml
from conftest import ROOT, stop_group

from bus_schema import keys
from bus_schema import params as bp
from bus_schema.bus import Bus
from bus_schema.messages import ParamGet, ParamReply, ParamSet
from deploy import params as dp
from services.controller import __main__ as controller_main
from services.controller import params as controller_params
from services.controller.fleet import FleetStrategy
from services.controller.fleet_plan import PlanParams
from services.controller.fleet_types import FleetParams
from services.controller.oracle import OracleParams, OracleStrategy, TruthBelief
from services.controller.seed import SeedParams, SeedStrategy
from services.controller.service import ControllerSettings, build_strategy
from services.controller.strategy import StrategyContext
from services.mapping.fusion import FusionParams
from services.world_model import __main__ as world_model_main
from services.world_model import params as world_model_params
from services.world_model.service import WorldModelService

# (section, group) -> (its dataclass, the dataclass fields deliberately not in the file)
GROUPS: dict[tuple[str, str], tuple[type[Any], set[str]]] = {
    ("controller", "fleet"): (FleetParams, {"fallback_viewpoint", "plan"}),  # a point; plan is fleet_plan
    ("controller", "fleet_plan"): (PlanParams, set()),
    ("controller", "oracle"): (OracleParams, set()),
    ("controller", "seed"): (SeedParams, set()),
    ("world_model", "fusion"): (FusionParams, set()),
    ("world_model", "service"): (world_model_params.ServiceParams, set()),
}

TUNED = """\
controller:
  fleet:
    replan_period: 2.5
    keep_out_max: 12
  fleet_plan:
    speed: 0.2
  oracle:
    claim_settle: 0.4
  seed:
    backoff: 1.5
    query_retries: 4
world_model:
  fusion:
    gate: 9.2
  service:
    pose_wait: 0.5
"""


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "params.yaml"
    path.write_text(text, encoding="utf-8")
    return path


def controller_settings(path: Path, strategy: str) -> ControllerSettings:
    settings, _, _ = controller_main.parse_args(["--robot", "robot1", "--strategy", strategy, "--params", str(path)])
    return settings


class TestNewSections:
    def test_auro_params_lists_every_new_group(self, capsys: pytest.CaptureFixture[str]) -> None:
        """`auro params` prints the strategies' groups under controller and a world_model section."""
        assert dp.cmd_params(argparse.Namespace(check=None), argparse.ArgumentParser()) == 0
        data = yaml.safe_load(capsys.readouterr().out)
        for section, group in GROUPS:
            assert group in data[section], f"{section}.{group}"
        assert "    replan_period: 1.0  # [s] 0.01..60: re-evaluate options" in dp.render(dp.defaults())
        assert "    gate: 13.8  # [-] 0.1..100, live: chi-square gate" in dp.render(dp.defaults())

    def test_the_printed_file_passes_the_check(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """The defaults file, as `auro params` prints it, passes `auro params --check`."""
        path = write(tmp_path, dp.render(dp.defaults()))
        assert dp.cmd_params(argparse.Namespace(check=path), argparse.ArgumentParser()) == 0
        assert "valid" in capsys.readouterr().out

    def test_changed_values_round_trip(self, tmp_path: Path) -> None:
        """A tuned file loads, renders and loads back to the same values."""
        loaded = dp.load(write(tmp_path, TUNED))
        again = dp.load(write(tmp_path, dp.render(loaded)))
        assert {k: v.model_dump() for k, v in again.items()} == {k: v.model_dump() for k, v in loaded.items()}
        assert controller_params.fleet_params(again["controller"]).plan.speed == 0.2
        assert world_model_params.fusion_params(again["world_model"]).gate == 9.2

    def test_only_the_world_model_is_live(self) -> None:
        """The strategies read their numbers once, when built; the world model reads its at each use."""
        s = dp.defaults()
        assert not any(p.live for p in bp.infos(s["controller"]))
        assert all(p.live for p in bp.infos(s["world_model"]))


class TestDefaults:
    @pytest.mark.parametrize(("section", "group"), sorted(GROUPS))
    def test_each_default_is_the_dataclass_default(self, section: str, group: str) -> None:
        """Field by field, and every field is in the file but the documented exceptions."""
        dc, left_out = GROUPS[section, group]
        values = bp.group(dp.defaults()[section], group)
        defaults = dc()
        names = set(type(values).model_fields)
        assert names == {f.name for f in dataclasses.fields(dc)} - left_out
        for name in names:
            assert getattr(values, name) == getattr(defaults, name), f"{section}.{group}.{name}"
            assert type(getattr(values, name)) is type(getattr(defaults, name)), f"{section}.{group}.{name}"

    def test_the_default_sections_build_the_default_dataclasses(self) -> None:
        s = dp.defaults()
        assert controller_params.tuning(s["controller"]) == (FleetParams(), OracleParams(), SeedParams())
        assert world_model_params.check(s["world_model"]) == (FusionParams(), world_model_params.ServiceParams())

    @pytest.mark.parametrize("strategy", ["fleet", "oracle", "seed"])
    def test_a_defaults_file_builds_the_same_strategy_as_no_file(self, tmp_path: Path, strategy: str) -> None:
        path = write(tmp_path, dp.render(dp.defaults()))
        with_file = build_strategy(controller_settings(path, strategy), nonce="t")
        without = build_strategy(ControllerSettings("robot1", strategy=strategy), nonce="t")
        assert with_file.params == without.params == (SeedParams() if strategy == "seed" else FleetParams())  # type: ignore[attr-defined]

    def test_a_context_without_tuning_gives_the_defaults(self) -> None:
        ctx = StrategyContext("robot1", tuning=(SeedParams(backoff=2.0),))
        assert ctx.tuned(SeedParams).backoff == 2.0
        assert ctx.tuned(FleetParams) == FleetParams()


class TestRefusals:
    @pytest.mark.parametrize(
        ("text", "expected"),
        [
            ("controller:\n  fleet:\n    replan_period: 0\n", "controller.fleet.replan_period: Input should be greater"),
            ("controller:\n  fleet:\n    keep_out_max: 65\n", "controller.fleet.keep_out_max: Input should be less"),
            ("controller:\n  fleet:\n    fallback_viewpoint: 1\n", "controller.fleet.fallback_viewpoint: unknown key"),
            ("controller:\n  fleet_plan:\n    speed: 0.5\n", "controller.fleet_plan.speed: Input should be less"),
            ("controller:\n  fleet_plan:\n    saturation: 2.0\n", "controller.fleet_plan.saturation: Input should be a valid"),
            ("controller:\n  oracle:\n    peer_stale: -1\n", "controller.oracle.peer_stale: Input should be greater"),
            ("controller:\n  seed:\n    query_retries: -1\n", "controller.seed.query_retries: Input should be greater"),
            ("controller:\n  seed:\n    item_tolerance: 0.2\n", "controller.seed.item_tolerance: Input should be less"),
            ("world_model:\n  fusion:\n    gate: 0\n", "world_model.fusion.gate: Input should be greater"),
            ("world_model:\n  fusion:\n    misses_to_remove: 0\n", "world_model.fusion.misses_to_remove: Input should be"),
            ("world_model:\n  service:\n    pose_wait: .inf\n", "world_model.service.pose_wait: Input should be a finite"),
            ("world_model:\n  camera:\n    x: 1\n", "world_model.camera: unknown key"),
        ],
    )  # fmt: skip
    def test_an_out_of_range_value_is_refused_by_its_full_name(self, tmp_path: Path, text: str, expected: str) -> None:
        with pytest.raises(bp.ParamsError) as info:
            dp.load(write(tmp_path, text))
        assert expected in str(info.value)

    def test_the_world_model_refuses_a_bad_file_with_exit_2(self, tmp_path: Path) -> None:
        bad = write(tmp_path, "world_model:\n  fusion:\n    max_gate: 5\n")
        proc = subprocess.run(
            [sys.executable, "-m", "services.world_model", "--params", str(bad)],
            cwd=ROOT, capture_output=True, text=True, timeout=60, check=False,
        )  # fmt: skip
        assert proc.returncode == 2
        assert "world_model.fusion.max_gate" in proc.stderr


class TestTheFileReachesTheStrategy:
    def test_fleet(self, tmp_path: Path) -> None:
        """The controller built from a file runs the fleet strategy on the file's numbers."""
        strategy = build_strategy(controller_settings(write(tmp_path, TUNED), "fleet"))
        assert isinstance(strategy, FleetStrategy)
        assert (strategy.params.replan_period, strategy.params.keep_out_max, strategy.params.plan.speed) == (2.5, 12, 0.2)
        assert strategy.drive.params is strategy.params and strategy.belief.params is strategy.params
        assert strategy.params.goal_tolerance == FleetParams().goal_tolerance  # not in the file: the default

    def test_oracle_reads_the_fleet_groups_and_its_own(self, tmp_path: Path) -> None:
        strategy = build_strategy(controller_settings(write(tmp_path, TUNED), "oracle"))
        assert isinstance(strategy, OracleStrategy) and isinstance(strategy.belief, TruthBelief)
        assert (strategy.params.replan_period, strategy.params.plan.speed) == (2.5, 0.2)
        assert strategy.belief.params is strategy.params
        assert strategy.belief.oracle == OracleParams(claim_settle=0.4)

    def test_seed(self, tmp_path: Path) -> None:
        strategy = build_strategy(controller_settings(write(tmp_path, TUNED), "seed"))
        assert isinstance(strategy, SeedStrategy)
        assert strategy.params == SeedParams(backoff=1.5, query_retries=4)


class TestTheFileReachesTheWorldModel:
    def test_the_service_runs_on_the_files_values_and_takes_a_live_set(self, tmp_path: Path) -> None:
        settings, _ = world_model_main.parse_args(["--robots", "2", "--params", str(write(tmp_path, TUNED))])
        service = WorldModelService(cast(Bus, None), settings)  # the bus is used by service.run only
        assert service.model.params == FusionParams(gate=9.2)
        assert service.timing == world_model_params.ServiceParams(pose_wait=0.5)
        reply = settings.params.set(ParamSet(name="fusion.claim_stale", value=4))
        assert reply.accepted, reply.reason
        assert service.model.params == FusionParams(gate=9.2, claim_stale=4.0)
        settings.params.set(ParamSet(name="service.coverage_period", value=2))
        assert service.timing.coverage_period == 2.0


@pytest.fixture
def world_model(proc_env: dict[str, str], tmp_path: Path) -> Iterator[subprocess.Popen[bytes]]:
    env = proc_env | {bp.PARAMS_ENV: str(write(tmp_path, TUNED))}
    with (tmp_path / "proc.log").open("wb") as log:  # the child has its own copy of the descriptor
        proc = subprocess.Popen([sys.executable, "-m", "services.world_model", "--robots", "1"], cwd=ROOT, env=env,
                                stdout=log, stderr=subprocess.STDOUT, start_new_session=True)  # fmt: skip
    yield proc
    stop_group(proc)


class TestOnTheBus:
    async def test_the_world_model_serves_its_section(self, bus: Bus, world_model: subprocess.Popen[bytes]) -> None:
        """world_model reads $AURO_PARAMS and serves world_model/param/get|set."""
        expected = {keys.alive("world_model")}
        await asyncio.wait_for(bus.alive(keys.ALL_ALIVE).wait_for(lambda tokens: expected <= tokens), 30)
        reply = await bus.query(bp.get_key("world_model"), ParamGet(name="fusion.gate"), ParamReply, timeout=5.0)
        assert (reply.process, reply.params[0].value, reply.params[0].live) == ("world_model", 9.2, True)
        reply = await bus.query(bp.set_key("world_model"), ParamSet(name="fusion.gate", value=11), ParamReply, timeout=5.0)
        assert reply.accepted and reply.params[0].value == 11.0
