"""Procfile parsing, placeholder expansion per robot, and the check for missing modules."""

from __future__ import annotations

import re
import sys

import pytest

from bus_schema.world import robot_ids
from deploy import procfile
from deploy.procfile import ProcfileError, ProcSpec

PARAMS = {
    "robots": "2", "seed": "7", "duration": "60", "speed": "max", "camera": "fast", "strategy": "seed",
    "out": "/tmp/out", "obstacles_flag": "", "sim_extra": "",
}  # fmt: skip


class TestParse:
    def test_parses_entries_and_skips_comments_and_blanks(self) -> None:
        """`name: command` lines become entries in order; comments and blank lines are skipped."""
        entries = procfile.parse("# fleet\n\nctl-{robot}: python -m a --robot {robot}\n  sim : python -m sim --seed {seed}\n")
        assert [(e.name, e.command, e.line) for e in entries] == [
            ("ctl-{robot}", "python -m a --robot {robot}", 3),
            ("sim", "python -m sim --seed {seed}", 4),
        ]
        assert entries[0].per_robot and not entries[1].per_robot

    @pytest.mark.parametrize(
        ("text", "message"),
        [
            ("just a command\n", "expected `name: command`"),
            ("name:\n", "expected `name: command`"),
            ("a b: python x\n", "may hold only"),
            ("a: python x {colour}\n", "unknown placeholder"),
            ("a: python x {seed\n", "bad placeholder syntax"),
            ("a-{seed}: python x\n", "only use the {robot} placeholder"),
            ("a: python x --robot {robot}\n", "uses {robot} in its command but not in its name"),
            ("a: python x\na: python y\n", "duplicate process name 'a'"),
            ("# nothing\n", "no processes"),
        ],
    )
    def test_refuses_bad_lines_naming_the_line(self, text: str, message: str) -> None:
        """Each malformed Procfile is refused with a message saying what is wrong."""
        with pytest.raises(ProcfileError, match=re.escape(message)):
            procfile.parse(text, "P")

    def test_error_names_file_and_line(self) -> None:
        """The error message starts with source:line."""
        with pytest.raises(ProcfileError, match=r"^P:3: "):
            procfile.parse("a: python x\n\nbroken\n", "P")

    def test_missing_file_is_refused(self) -> None:
        """An unreadable Procfile gives a ProcfileError, not an OSError."""
        with pytest.raises(ProcfileError, match="cannot read Procfile"):
            procfile.load(procfile.DEFAULT_PROCFILE.with_name("no-such-Procfile"))


class TestExpand:
    def test_robot_entries_expand_once_per_robot(self) -> None:
        """A {robot} entry yields one process per robot; others yield one."""
        entries = procfile.parse("c-{robot}: python -m c --robot {robot} --robots {robots}\nsim: python -m s --seed {seed}\n")
        specs = procfile.expand(entries, PARAMS, ["robot1", "robot2"])
        assert [s.name for s in specs] == ["c-robot1", "c-robot2", "sim"]
        assert specs[1].argv == (sys.executable, "-m", "c", "--robot", "robot2", "--robots", "2")
        assert specs[2].argv[-2:] == ("--seed", "7")

    def test_python_becomes_this_interpreter_and_empty_flags_vanish(self) -> None:
        """`python` is sys.executable and an empty {obstacles_flag} leaves no empty argument."""
        entries = procfile.parse("n: python -m nav {obstacles_flag} {sim_extra} --x 1\n")
        (spec,) = procfile.expand(entries, PARAMS, ["robot1"])
        assert spec.argv == (sys.executable, "-m", "nav", "--x", "1")
        (spec,) = procfile.expand(entries, {**PARAMS, "obstacles_flag": "--no-obstacles", "sim_extra": "--odom-noise 0.02"}, [])
        assert spec.argv == (sys.executable, "-m", "nav", "--no-obstacles", "--odom-noise", "0.02", "--x", "1")

    def test_quoted_arguments_stay_whole(self) -> None:
        """Commands split like a shell: a quoted argument with spaces is one argument."""
        (spec,) = procfile.expand(procfile.parse("x: python -c 'print(1 + 1)'\n"), PARAMS, [])
        assert spec.argv == (sys.executable, "-c", "print(1 + 1)")
        assert spec.module is None

    def test_missing_parameter_is_refused(self) -> None:
        """Expansion needs a value for every placeholder."""
        params = dict(PARAMS)
        del params["seed"]
        with pytest.raises(ProcfileError, match="seed"):
            procfile.expand(procfile.parse("a: python x\n"), params, [])

    @pytest.mark.parametrize("count", [1, 2, 3])
    def test_shipped_procfile_expands_to_the_fleet(self, count: int) -> None:
        """deploy/Procfile gives controller, pose, nav_planner per robot plus six singletons."""
        specs = procfile.expand(procfile.load(procfile.DEFAULT_PROCFILE), {**PARAMS, "robots": str(count)}, robot_ids(count))
        names = [s.name for s in specs]
        per_robot = {f"{svc}-{r}" for svc in ("controller", "pose", "nav_planner") for r in robot_ids(count)}
        assert set(names) == per_robot | {"item_assessment", "random_goal", "world_model", "logger", "recorder", "simulator"}
        assert len(names) == len(set(names)) == 3 * count + 6
        by_name = {s.name: s for s in specs}
        assert by_name["controller-robot1"].module == "services.controller"
        assert by_name["simulator"].module == "simulator"
        assert "--robots" in by_name["simulator"].argv and str(count) in by_name["simulator"].argv
        assert by_name[f"pose-robot{count}"].argv[-4:] == ("--robot", f"robot{count}", "--robots", str(count))


class TestAvailability:
    def test_missing_modules_are_split_out(self) -> None:
        """`-m` modules that cannot be found are missing; packages need a __main__; others run."""
        exe = sys.executable
        specs = [
            ProcSpec("router", (exe, "-m", "deploy.router")),
            ProcSpec("tool", (exe, "-m", "json.tool")),
            ProcSpec("ghost", (exe, "-m", "services.no_such_service")),
            ProcSpec("nopkg", (exe, "-m", "no_such_package.mod")),
            ProcSpec("pkg_without_main", (exe, "-m", "bus_schema")),
            ProcSpec("inline", (exe, "-c", "pass")),
        ]
        runnable, missing = procfile.split_available(specs)
        assert [s.name for s in runnable] == ["router", "tool", "inline"]
        assert [s.name for s in missing] == ["ghost", "nopkg", "pkg_without_main"]
