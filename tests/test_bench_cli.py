"""`auro bench`: argument parsing and refusals, the paired-seed plan, resuming, and one small
real mission benchmark end to end (slow)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from deploy import cli
from deploy.bench import mission, results
from deploy.bench.launch import MissionSpec


def refused(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    """Run `auro argv`, expect a usage error (exit 2) and return its message."""
    with pytest.raises(SystemExit) as info:
        cli.main(argv)
    assert info.value.code == 2
    return capsys.readouterr().err


class TestRefusals:
    @pytest.mark.parametrize(
        ("flags", "message"),
        [
            (["--robots", "0"], "fleet sizes must be 1..3"),
            (["--robots", "1,4"], "fleet sizes must be 1..3"),
            (["--robots", "1,,2"], "comma-separated list"),
            (["--robots", "1,1"], "more than once"),
            (["--robots", "two"], "whole numbers"),
            (["--runs", "0"], "must be 1..1000"),
            (["--seeds", "1,x"], "seeds must be whole numbers"),
            (["--duration", "-5"], "positive, finite"),
            (["--duration", "nan"], "positive, finite"),
            (["--jobs", "0"], "must be 1..64"),
            (["--speed", "fast"], "'max' or a positive real-time factor"),
            (["--camera", "fisheye"], "invalid choice"),
            (["--strategy", "greedy"], "'greedy' is not an installed strategy"),
            (["--runs", "3", "--seeds", "1,2"], "--runs 3 but --seeds lists 2 seed(s)"),
            (["--jobs", "64"], "more than twice"),
        ],
    )
    def test_mission_refuses(
        self, flags: list[str], message: str, capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
    ) -> None:
        """Bad `bench mission` values exit 2 with a message naming the problem."""
        monkeypatch.setattr("os.cpu_count", lambda: 2)  # the --jobs bound is relative to the cores
        err = refused(["bench", "mission", "--out", str(tmp_path / "o"), *flags], capsys)
        assert message in err and "auro bench mission" in err

    def test_out_that_is_a_file_is_refused(self, capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
        """An --out that exists as a file is refused before anything runs."""
        (tmp_path / "f").write_text("x", encoding="utf-8")
        assert "is not a folder" in refused(["bench", "mission", "--out", str(tmp_path / "f")], capsys)

    @pytest.mark.parametrize(
        ("argv", "message"),
        [
            (["bench", "speed", "--camera", "fast,zoom"], "camera modes are fast, render"),
            (["bench", "speed", "--robots", "5"], "fleet sizes must be 1..3"),
            (["bench", "speed", "--strategy", "nope"], "not an installed strategy"),
            (["bench", "speed-check", "--slow-speed", "max"], "must be a finite real-time factor"),
            (["bench", "speed-check", "--robots", "4"], "must be 1..3"),
            (["bench", "speed-check", "--repeats", "0"], "must be 1..20"),
            (["bench", "speed-check", "--sim-lag", "-1"], "finite number >= 0"),
            (["bench", "report", "NOWHERE"], "no readable run folders"),
            (["bench"], "required"),
        ],
    )
    def test_other_commands_refuse(
        self, argv: list[str], message: str, capsys: pytest.CaptureFixture[str], tmp_path: Path
    ) -> None:
        """speed, speed-check and report refuse bad values the same way."""
        argv = [str(tmp_path / a) if a == "NOWHERE" else a for a in argv]
        if argv[:2] != ["bench", "report"] and argv != ["bench"]:
            argv += ["--out", str(tmp_path / "o")]
        assert message in refused(argv, capsys)


class TestPlan:
    def test_default_seeds_are_deterministic(self) -> None:
        """Without --seeds the runs use 100, 101, ... (the same every time)."""
        assert mission.resolve_seeds(3, None) == [100, 101, 102]
        assert mission.resolve_seeds(None, None) == [100, 101, 102, 103, 104]
        assert mission.resolve_seeds(None, [7, 9]) == [7, 9]

    def test_every_strategy_and_fleet_uses_the_same_seeds(self, tmp_path: Path) -> None:
        """The plan pairs runs: every (strategy, robots) gets exactly the seed list, in its own folder."""
        specs = mission.plan(["seed", "oracle"], [1, 3], [5, 6], 30.0, tmp_path)
        assert len(specs) == 8 and len({s.out for s in specs}) == 8
        for strategy in ("seed", "oracle"):
            for robots in (1, 3):
                assert sorted(s.seed for s in specs if (s.strategy, s.robots) == (strategy, robots)) == [5, 6]
        assert specs[0].robots == 3  # the slowest first
        assert specs[0].out == tmp_path / "runs" / "seed-r3-s5"

    def test_spec_runs_auro_up(self) -> None:
        """A mission is the real `auro up` with every setting and its own port and folder."""
        argv = MissionSpec("x", Path("/o/x"), 2, 7, 30.0, "oracle", "4", "render").argv(5555)
        assert argv[1:4] == ["-m", "deploy.cli", "up"]
        text = " ".join(argv)
        for part in ("--robots 2", "--seed 7", "--duration 30", "--speed 4", "--camera render", "--strategy oracle",
                     "--out /o/x", "--port 5555"):  # fmt: skip
            assert part in text

    def test_dry_run_lists_missions_and_warns_about_the_oracle(self, capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
        """--dry-run prints each planned `auro up` and warns that the oracle reads ground truth."""
        argv = ["bench", "mission", "--robots", "1,2", "--runs", "2", "--strategy", "seed,oracle", "--dry-run"]
        assert cli.main([*argv, "--out", str(tmp_path)]) == 0
        out, err = capsys.readouterr()
        assert out.count("deploy.cli up") == 8 and "[100, 101]" in out
        assert "ground truth" in err
        assert "--lockstep" not in out

    def test_lockstep_runs_every_mission_in_the_lock_step(self, capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
        """--lockstep (and --compose) pass on to every mission; a run made otherwise is not reused for it."""
        argv = ["bench", "mission", "--robots", "1,2", "--runs", "2", "--lockstep", "--dry-run", "--out", str(tmp_path)]
        assert cli.main(argv) == 0
        out = capsys.readouterr().out
        assert out.count("deploy.cli up") == 4 and out.count("--lockstep") == 4 and "in lock step" in out
        assert "--compose" not in out
        assert cli.main([*argv, "--compose"]) == 0
        out = capsys.readouterr().out
        assert out.count("--compose") == 4 and "composed" in out
        spec = mission.plan(["seed"], [1], [1], 30.0, tmp_path, lockstep=True)[0]
        spec = MissionSpec(spec.name, tmp_path, 1, 1, 30.0, "seed", extra=spec.extra)
        here = {"revision": "abc1234", "dirty": False}
        summary = {"exit_code": 0, "robots": 1, "seed": 1, "duration": 30.0, "strategy": "seed", "speed": "max", "camera": "fast",
                   "git": here}  # fmt: skip
        for lockstep, compose, reused in ((True, False, True), (False, False, False), (True, True, False)):
            (tmp_path / "summary.json").write_text(json.dumps(summary | {"lockstep": lockstep, "compose": compose}),
                                                   encoding="utf-8")  # fmt: skip
            assert mission.reusable(spec, here) is reused

    def test_resume_reuses_only_matching_completed_runs(self, tmp_path: Path) -> None:
        """A completed run of the same configuration and revision is reusable; a failed or
        different one, or one made by other or uncommitted code, is not."""
        spec = MissionSpec("seed-r1-s1", tmp_path, 1, 1, 30.0, "seed")
        here = {"revision": "abc1234", "dirty": False}
        summary = {"exit_code": 0, "robots": 1, "seed": 1, "duration": 30.0, "strategy": "seed", "speed": "max", "camera": "fast",
                   "git": here}  # fmt: skip
        (tmp_path / "summary.json").write_text(json.dumps(summary), encoding="utf-8")
        assert mission.reusable(spec, here)
        for changed in ({"duration": 60.0}, {"exit_code": 1}, {"git": {"revision": "def5678", "dirty": False}},
                        {"git": {"revision": "abc1234", "dirty": True}}, {"git": None}):  # fmt: skip
            (tmp_path / "summary.json").write_text(json.dumps(summary | changed), encoding="utf-8")
            assert not mission.reusable(spec, here), changed
        (tmp_path / "summary.json").write_text(json.dumps(summary), encoding="utf-8")
        assert not mission.reusable(spec, here | {"dirty": True})
        assert not mission.reusable(spec, {"revision": None, "dirty": None})

    def test_a_configuration_with_violations_fails_the_benchmark(self, tmp_path: Path) -> None:
        """Any referee violation in a configuration's runs is a failure line; none, or runs
        made before the referee, are not."""
        base = {"exit_code": 0, "robots": 1, "duration": 30.0, "strategy": "seed", "sim_seconds": 30.0, "wall_seconds": 5.0,
                "real_time_factor": 6.0, "score": 0,
                "items": {c: {"count": 0, "value": 0} for c in ("RED", "GREEN", "BLUE")}}  # fmt: skip
        for seed, referee in ((1, {"violations": 0, "contacts": 0}), (2, {"violations": 2, "contacts": 1}), (3, None)):
            folder = tmp_path / "runs" / f"seed-r1-s{seed}"
            folder.mkdir(parents=True)
            summary = base | {"seed": seed} | ({"referee": referee} if referee else {})
            (folder / "summary.json").write_text(json.dumps(summary), encoding="utf-8")
        runs, _ = results.load_runs(tmp_path / "runs")
        problems = mission.referee_problems(results.aggregate(runs))
        assert len(problems) == 1 and "2 rule violation(s) in seed x 1" in problems[0]
        assert mission.referee_problems(results.aggregate([r for r in runs if r.seed != 2])) == []


@pytest.mark.slow
class TestRealBenchmark:
    def test_one_short_mission_end_to_end(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """A 1-robot, 30 s benchmark runs the real system and writes the run folder, tables and figure."""
        code = cli.main(["bench", "mission", "--robots", "1", "--runs", "1", "--duration", "30", "--out", str(tmp_path)])
        out = capsys.readouterr().out
        assert code == 0, out
        run = results.load_run(tmp_path / "runs" / "fleet-r1-s100")  # the default strategy, as auro up
        assert run.completed and run.sim_seconds == pytest.approx(30.0, abs=0.05) and run.times[-1] >= 29.0
        assert (tmp_path / "runs" / "fleet-r1-s100" / "recording.rrd").exists()
        table = (tmp_path / "table.md").read_text(encoding="utf-8")
        assert "| fleet | 1 | 1 |" in table and table in out
        assert (tmp_path / "score_vs_time.png").read_bytes()[:4] == b"\x89PNG"
        meta = json.loads((tmp_path / "bench.json").read_text(encoding="utf-8"))
        assert meta["seeds"] == [100] and meta["failed"] == []
        assert run.violations == 0 and meta["git"]["revision"] == run.revision.removesuffix("+dirty")
