"""`auro bench profile`: process names from command lines, robot ids collapsed, CPU and traffic
windows, the tables, argument refusals, and one short real profile end to end (slow)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT, stop_group

from bus_schema.world import robot_ids
from deploy import cli, procfile
from deploy.bench import profile as p
from deploy.bench.launch import MissionSpec


def refused(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    """Run `auro argv`, expect a usage error (exit 2) and return its message."""
    with pytest.raises(SystemExit) as info:
        cli.main(argv)
    assert info.value.code == 2
    return capsys.readouterr().err


class TestNames:
    def test_every_procfile_entry_gets_the_runners_name(self) -> None:
        """Each process of the real Procfile, expanded for three robots, is named as the runner names it."""
        params = dict.fromkeys(procfile.PLACEHOLDERS - {"robot"}, "1") | {
            "out": "/tmp/o", "obstacles_flag": "--no-obstacles", "sim_extra": "--lag 0", "strategy": "fleet",
        }  # fmt: skip
        specs = procfile.expand(procfile.load(procfile.DEFAULT_PROCFILE), params, robot_ids(3))
        assert len(specs) > 3
        for spec in specs:
            assert p.process_name(spec.argv) == spec.name

    @pytest.mark.parametrize(
        ("cmdline", "name"),
        [
            ([sys.executable, "-m", "deploy.router", "--port", "7447"], "router"),
            ([sys.executable, "-m", "deploy.secure.router", "--zenoh-config", "x.json5"], "router"),
            (["/x/.venv/bin/python", "/x/.venv/bin/auro", "up", "--robots", "3"], "auro up"),
            (["/x/.venv/bin/auro", "bench", "profile"], "auro bench"),
            (["python3", "-m", "services.controller", "--robots", "2", "--robot=robot2"], "controller-robot2"),
            (["python3", "-u", "-m", "services.pose", "--robot", "robot3"], "pose-robot3"),
            ([sys.executable, "-m", "deploy.compose", "robot2", "--", "services.pose", "--robot", "robot2"], "composed-robot2"),
            ([sys.executable, "-m", "deploy.compose", "services", "--", "services.logger"], "composed-services"),
            (["/bin/sh", "-c", "sleep 1"], "sh"),
            ([], None),
        ],
    )
    def test_names_from_command_lines(self, cmdline: list[str], name: str | None) -> None:
        """The module after -m (its last part), plus the robot after --robot; deploy.cli is `auro SUB`."""
        assert p.process_name(cmdline) == name

    def test_a_benchmark_mission_is_the_runner(self) -> None:
        """The `auro up` a benchmark starts is named `auro up`."""
        assert p.process_name(MissionSpec("x", Path("/o"), 1, 0, 10.0).argv(5555)) == p.RUNNER

    def test_robot_scoped_names_split_into_kind_and_robot(self) -> None:
        """`controller-robot2` is kind controller of robot2; other names have no robot."""
        assert p.split_robot("controller-robot2") == ("controller", "robot2")
        assert p.split_robot("nav_planner-robot1") == ("nav_planner", "robot1")
        assert p.split_robot("world_model") == ("world_model", None)
        assert p.split_robot("auro up") == ("auro up", None)

    @pytest.mark.parametrize(
        ("key", "pattern"),
        [
            ("auro/robot1/odom", "auro/{robot}/odom"),
            ("auro/robot12/nav/feedback", "auro/{robot}/nav/feedback"),
            ("auro/pace/controller-robot3", "auro/pace/controller-{robot}"),
            ("auro/clock", "auro/clock"),
            ("auro/robotic/arm", "auro/robotic/arm"),
            ("auro/sim/truth", "auro/sim/truth"),
        ],
    )
    def test_keys_collapse_robot_ids(self, key: str, pattern: str) -> None:
        """Robot ids in a key become `{robot}`; nothing else changes."""
        assert p.key_pattern(key) == pattern


class TestAccounting:
    def test_tracker_sums_processes_of_one_name_and_keeps_the_latest_name(self) -> None:
        """A restarted process adds its new pid's CPU; a pid's latest name wins (fork before exec)."""
        t = p.CpuTracker()
        t.update((10, 1.0), "controller-robot1", 2.0)
        t.update((11, 1.0), "auro up", 0.01)  # polled between fork and exec
        t.update((10, 1.0), "controller-robot1", 3.0)  # later poll: the last value counts
        t.update((11, 1.0), "pose-robot1", 0.5)
        t.update((12, 5.0), "controller-robot1", 1.0)  # restarted
        assert t.totals() == {"controller-robot1": 4.0, "pose-robot1": 0.5}
        assert t.pids() == {"controller-robot1": 2, "pose-robot1": 1}

    def test_difference_counts_late_processes_from_zero(self) -> None:
        """A name that did not exist at the start of a window counts all its CPU."""
        assert p.difference({"a": 3.0, "b": 1.0}, {"a": 1.0}) == {"a": 2.0, "b": 1.0}

    def test_kinds_collapse_robot_scoped_names(self) -> None:
        """Per kind: how many names and their sum; the label says `x3`."""
        kinds = p.by_kind({"controller-robot1": 1.0, "controller-robot2": 2.0, "controller-robot3": 3.0, "simulator": 5.0})
        assert kinds == {"controller": (3, 6.0), "simulator": (1, 5.0)}
        assert p.kind_label("controller", 3) == "controller x3" and p.kind_label("simulator", 1) == "simulator"

    def test_patterns_sum_keys(self) -> None:
        """Per pattern: how many keys, samples and bytes."""
        counts = {"auro/robot1/odom": (10, 1000), "auro/robot2/odom": (20, 2000), "auro/clock": (5, 50)}
        assert p.by_pattern(counts) == {"auro/{robot}/odom": (2, 30, 3000), "auro/clock": (1, 5, 50)}
        assert p.count_difference({"k": (10, 100), "n": (1, 2)}, {"k": (4, 40)}) == {"k": (6, 60), "n": (1, 2)}


def measurement(*, clock: bool = True) -> p.Measurement:
    """Two robots: a 20 s run whose clock ticked from 0.5 to 10.5 sim s in 5 s of wall time."""
    whole = {"simulator": 6.0, "controller-robot1": 2.0, "controller-robot2": 3.0, "router": 1.0}
    counts = {"auro/clock": (1000, 26000), "auro/robot1/odom": (500, 75000), "auro/robot2/odom": (500, 75000)}
    first = p.Window(100.0, 0.5, {"simulator": 1.0, "controller-robot1": 1.0, "controller-robot2": 1.0},
                     {"auro/clock": (10, 260)}, 0.1)  # fmt: skip
    last = p.Window(105.0, 10.5, {"simulator": 5.0, "controller-robot1": 1.5, "controller-robot2": 2.0, "router": 0.5},
                    {"auro/clock": (1010, 26260), "auro/robot1/odom": (500, 75000)}, 0.3)  # fmt: skip
    pids = {"controller-robot2": 2}
    return p.Measurement(whole, pids, counts, 0.4, first if clock else None, last if clock else None)


def sample_profile(fig: dict[str, object]) -> dict[str, object]:
    return {
        "mission": {"robots": 2, "duration": 20.0, "seed": 0, "strategy": "fleet", "speed": "max", "camera": "fast",
                    "up_args": ["--lockstep"]},
        "run": {"real_time_factor": 2.0, "sim_seconds": 20.0, "wall_seconds": 10.0, "score": 15, "returncode": 0},
        "git": {"revision": "abc1234", "dirty": True},
        "machine": {"cores": 2},
        **fig,
    }  # fmt: skip


class TestFigures:
    def test_ticking_window_cpu_per_sim_second(self) -> None:
        """Ticking CPU is the window's difference, per window sim second and per wall second of a core."""
        fig = p.figures(measurement(), sim_seconds=20.0, wall_seconds=30.0, tree_cpu=12.5)
        cpu = fig["cpu"]
        rows = {r["name"]: r for r in cpu["processes"]}
        assert cpu["processes"][0]["name"] == "simulator"  # the most ticking CPU first
        sim = rows["simulator"]
        assert sim["cpu_seconds"] == 6.0 and sim["ms_per_sim_s"] == 300.0  # 6 s over 20 sim s, start-up included
        assert sim["ticking_cpu_seconds"] == 4.0 and sim["ticking_ms_per_sim_s"] == 400.0  # 4 s over 10 sim s
        assert sim["ticking_core_percent"] == 80.0  # 4 s over 5 s wall
        assert rows["router"]["ticking_cpu_seconds"] == 0.5  # appeared after the first snapshot
        assert rows["controller-robot2"]["pids"] == 2
        kinds = {r["name"]: r for r in cpu["kinds"]}
        assert kinds["controller x2"]["cpu_seconds"] == 5.0 and kinds["controller x2"]["ticking_cpu_seconds"] == 1.5
        assert cpu["total"]["cpu_seconds"] == 12.0 and cpu["total"]["ticking_cpu_seconds"] == 6.0
        assert cpu["ticking"] == {"sim_seconds": 10.0, "wall_seconds": 5.0}
        assert cpu["kernel_tree_cpu_seconds"] == 12.5
        assert cpu["profiler_cpu_seconds"] == 0.4 and cpu["profiler_ticking_cpu_seconds"] == pytest.approx(0.2)

    def test_traffic_rates_over_the_ticking_window(self) -> None:
        """Samples and bytes per sim second come from the window; totals from the whole run."""
        traffic = p.figures(measurement(), 20.0, 30.0, None)["traffic"]
        assert traffic["rate_window"] == "ticking window" and traffic["rate_sim_seconds"] == 10.0
        keys = {r["name"]: r for r in traffic["keys"]}
        assert keys["auro/clock"]["samples"] == 1000 and keys["auro/clock"]["samples_per_sim_s"] == 100.0
        assert keys["auro/clock"]["bytes_per_sim_s"] == 2600.0 and keys["auro/clock"]["bytes_per_sample"] == 26.0
        assert keys["auro/robot2/odom"]["samples_per_sim_s"] == 0.0  # none inside the window
        patterns = {r["name"]: r for r in traffic["patterns"]}
        odom = patterns["auro/{robot}/odom"]
        assert odom["keys"] == 2 and odom["samples"] == 1000 and odom["samples_per_sim_s"] == 50.0
        assert traffic["total"]["samples"] == 2000

    def test_without_a_clock_only_the_whole_run_is_given(self) -> None:
        """No clock seen: no ticking figures, and traffic rates over the whole run's sim seconds."""
        fig = p.figures(measurement(clock=False), 20.0, 30.0, None)
        assert fig["cpu"]["ticking"] is None and "ticking_cpu_seconds" not in fig["cpu"]["total"]
        assert fig["traffic"]["rate_window"] == "whole run"
        keys = {r["name"]: r for r in fig["traffic"]["keys"]}
        assert keys["auro/clock"]["samples_per_sim_s"] == 50.0  # 1000 over 20 sim s
        text = p.text(sample_profile(fig))
        assert "clock not seen" in text and "ticking CPU s" not in text


    def test_query_round_trips_in_milliseconds(self) -> None:
        """The probe's round trips become n, nearest-rank percentiles and max in ms, with the losses."""
        rtts = tuple(0.001 * k for k in range(1, 101))  # 1 .. 100 ms
        m = p.Measurement(*[getattr(measurement(), f) for f in ("cpu", "pids", "counts", "own_cpu", "first", "last")],
                          query_rtts=rtts, queries_lost=2)  # fmt: skip
        q = p.figures(m, 20.0, 30.0, None)["queries"]
        assert (q["n"], q["p50"], q["p99"], q["max"], q["lost"]) == (100, 50.0, 99.0, 100.0, 2)
        line = p.query_line(q)
        assert line is not None and "p99 99.00 ms" in line and "2 lost" in line
        assert p.query_line(p.figures(measurement(), 20.0, 30.0, None)["queries"]) == (
            "query round trips (svc/item_assessment): none measured, 0 lost"
        )
        assert p.query_line(None) is None  # a profile.json written before queries were timed


class TestTables:
    def test_markdown_table_aligns_numbers_right_and_escapes_pipes(self) -> None:
        """A Markdown table: bold title, header, alignment row (text left, numbers right), escaped `|`."""
        md = p.Table("T", ("name", "n"), (("a|b", "1"), ("c", "22"))).markdown().splitlines()
        assert md == ["**T**", "", "| name | n |", "| --- | ---: |", "| a\\|b | 1 |", "| c | 22 |"]

    def test_text_table_pads_columns(self) -> None:
        """A text table: columns as wide as their widest cell, numbers right-aligned; empty tables print."""
        lines = p.Table("T", ("name", "n"), (("long name", "1"), ("c", "22"))).text().splitlines()
        assert lines == ["T", "name        n", "---------  --", "long name   1", "c          22"]
        assert p.Table("E", ("key", "samples"), ()).text().splitlines()[1].startswith("key")

    def test_profile_markdown_holds_every_table_and_the_notes(self) -> None:
        """profile.md: the mission line, the four tables with their rows and totals, and the notes."""
        md = p.markdown(sample_profile(p.figures(measurement(), 20.0, 30.0, 12.5)))
        assert md.startswith("Profile of one mission: 2 robot(s), 20 sim s, seed 0, strategy fleet")
        assert "auro up --lockstep" in md and "abc1234 (dirty)" in md and "real-time factor 2.0" in md
        for title in ("CPU per process", "CPU per kind", "Bus traffic per key pattern", "Bus traffic per key**"):
            assert title in md
        assert "| simulator | 1 | 6.00 | 300.0 | 4.00 | 400.0 | 80.0 |" in md
        assert "| controller x2 | 5.00 | 250.0 | 1.50 | 150.0 | 30.0 |" in md
        assert "| auro/{robot}/odom | 1,000 | 150.0 | 50.0 | 7.50 | 150 |" in md
        assert "| auro/robot1/odom | 500 | 75.0 | 50.0 | 50 | 7.50 | 150 |" in md  # with the registry's nominal
        assert "| auro/clock | 1,000 | 26.0 | 100.0 | - | 2.60 | 26 |" in md and "nominal/sim s is the bus registry's" in md
        assert "| total |  | 12.00 | 600.0 | 6.00 | 600.0 | 120.0 |" in md
        assert "one more subscriber" in md and "the kernel's total for the tree 12.50 s" in md


class TestArguments:
    @pytest.mark.parametrize(
        ("flags", "message"),
        [
            (["--robots", "0"], "must be 1..3"),
            (["--robots", "4"], "must be 1..3"),
            (["--duration", "-5"], "positive, finite"),
            (["--speed", "fast"], "'max' or a positive real-time factor"),
            (["--camera", "fisheye"], "invalid choice"),
            (["--strategy", "greedy"], "'greedy' is not an installed strategy"),
            (["--up-args", "--robots 2"], "set --robots: use `bench profile --robots`"),
            (["--up-args=--rob=2"], "set --robots"),
            (["--", "--port", "7447"], "set --port: the profile picks a free one"),
            (["--", "--port", "1"], "set --port"),
            (["--up-args", "'unclosed"], "No closing quotation"),
            (["--", "--bogus"], "unrecognized arguments: --bogus"),
            (["--up-args=--odom-noise x"], "--odom-noise: must be a number"),
        ],
    )
    def test_profile_refuses(self, flags: list[str], message: str, capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
        """Bad values and `auro up` flags that clash with the profile's own exit 2 naming the problem."""
        err = refused(["bench", "profile", "--out", str(tmp_path / "o"), *flags], capsys)
        assert message in err and "auro bench profile" in err

    def test_further_flags_come_from_up_args_then_after_the_separator(self) -> None:
        """--up-args is split as a shell would; flags after `--` follow it."""
        spec = MissionSpec("profile", Path("/o"), 1, 0, 10.0, "fleet")
        assert p.check_up_args("--lockstep --odom-noise '0.01'", ["--no-obstacles"], spec) == [
            "--lockstep", "--odom-noise", "0.01", "--no-obstacles",
        ]  # fmt: skip
        assert p.check_up_args("", [], spec) == []


@pytest.mark.slow
class TestRealProfile:
    @pytest.mark.timeout(300)
    def test_one_robot_profile_end_to_end(self, tmp_path: Path) -> None:
        """A 1-robot, 10 s profile of the real system writes profile.json and profile.md with every
        process's CPU, the clock's and odometry's rates, and a real-time factor."""
        argv = [sys.executable, "-m", "deploy.cli", "bench", "profile", "--robots", "1", "--duration", "10",
                "--out", str(tmp_path)]  # fmt: skip
        proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            out, _ = proc.communicate(timeout=240)
        finally:
            stop_group(proc)
        text = out.decode(errors="replace")
        assert proc.returncode == 0, text
        profile = json.loads((tmp_path / "profile.json").read_text(encoding="utf-8"))
        assert profile["run"]["ok"] and profile["run"]["real_time_factor"] > 0
        assert (tmp_path / "mission" / "summary.json").exists()
        cpu = {r["name"]: r for r in profile["cpu"]["processes"]}
        for name in ("simulator", "controller-robot1", "nav_planner-robot1", "pose-robot1", "router", "auro up"):
            assert cpu[name]["cpu_seconds"] > 0, name
        assert profile["cpu"]["ticking"] is not None
        assert profile["cpu"]["total"]["ticking_cpu_seconds"] > 0
        keys = {r["name"]: r for r in profile["traffic"]["keys"]}
        assert keys["auro/clock"]["samples_per_sim_s"] > 0
        assert keys["auro/robot1/odom"]["samples_per_sim_s"] > 0
        assert profile["git"]["revision"]
        md = (tmp_path / "profile.md").read_text(encoding="utf-8")
        assert "| controller-robot1 |" in md and "auro/{robot}/odom" in md
        assert "CPU per kind" in text and "auro/clock" in text
        queries = profile["queries"]  # item-assessment round trips timed while the clock advanced
        assert queries["n"] > 0 and queries["lost"] == 0 and 0 < queries["p50"] <= queries["p99"] <= queries["max"]
        assert "query round trips" in md


@pytest.mark.slow
def test_a_real_mission_runs_at_the_registrys_nominal_rates(tmp_path: Path) -> None:
    """`auro bench profile` on a real 1-robot mission: every key the registry gives a nominal rate
    for is measured at that rate (an independent check of both the registry and the probe), and
    the per-key table shows the nominal beside it."""
    out = tmp_path / "profile"
    done = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "bench", "profile", "--robots", "1", "--duration", "12", "--out", str(out)],
        capture_output=True, text=True, timeout=240, check=False, cwd=ROOT,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    profile = json.loads((out / "profile.json").read_text())
    rows = {r["name"]: r for r in profile["traffic"]["keys"]}
    checked = []
    for name, row in rows.items():
        nominal = row.get("nominal_per_sim_s")
        if nominal is None or name.endswith("/camera"):  # no frames in the fast camera mode
            continue
        assert row["samples_per_sim_s"] == pytest.approx(nominal, rel=0.1), name
        checked.append(name.removeprefix("auro/"))
    expected = {"robot1/odom", "robot1/pose", "robot1/scan", "robot1/items", "robot1/pose_10hz", "robot1/cmd_vel",
                "sim/truth", "item_holders", "item_log"}  # fmt: skip
    assert expected <= set(checked)
    assert "nominal/sim s" in (out / "profile.md").read_text()
