"""The `auro` command line: bad values are refused before anything starts, estop reaches the
bus, map exports the occupancy grid, and the subcommands are discoverable."""

from __future__ import annotations

import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from conftest import ROOT, free_port, wait_matching

from bus_schema import keys, world
from bus_schema.bus import Bus
from bus_schema.messages import EStop
from bus_schema.world import MAP_HEIGHT, MAP_WIDTH, robot_ids
from deploy import cli, procfile
from deploy.outputs import build_summary
from deploy.progress import MissionMonitor
from deploy.runner import RunResult
from simulator import __main__ as simulator_main


def refused(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    """Run `auro argv`, expect a usage error (exit 2) and return its message."""
    with pytest.raises(SystemExit) as info:
        cli.main(argv)
    assert info.value.code == 2
    return capsys.readouterr().err


@pytest.fixture
def busy_port() -> Iterator[int]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield s.getsockname()[1]


class TestUpRefusals:
    @pytest.mark.parametrize(
        ("flags", "message"),
        [
            (["--robots", "0"], "--robots: must be 1..3, got 0"),
            (["--robots", "4"], "--robots: must be 1..3, got 4"),
            (["--robots", "two"], "--robots: must be a whole number"),
            (["--duration", "0"], "--duration: must be a positive"),
            (["--duration", "-5"], "--duration: must be a positive"),
            (["--duration", "nan"], "--duration: must be a positive, finite"),
            (["--duration", "inf"], "--duration: must be a positive, finite"),
            (["--duration", "long"], "--duration: must be a number of sim seconds"),
            (["--speed", "0"], "--speed: must be 'max' or a positive"),
            (["--speed", "-2"], "--speed: must be 'max' or a positive"),
            (["--speed", "fast"], "--speed: must be 'max' or a positive real-time factor"),
            (["--speed", "inf"], "--speed: must be 'max' or a positive, finite"),
            (["--seed", "x"], "--seed: invalid int value"),
            (["--camera", "hd"], "--camera: invalid choice"),
            (["--odom-noise", "-0.1"], "--odom-noise: must be a finite number >= 0"),
            (["--wheel-accel", "-1"], "--wheel-accel: must be a finite number >= 0, got -1"),
            (["--wheel-accel", "inf"], "--wheel-accel: must be a finite number >= 0"),
            (["--lidar-noise", "-0.01"], "--lidar-noise: must be a finite number >= 0, got -0.01"),
            (["--lidar-noise", "nan"], "--lidar-noise: must be a finite number >= 0"),
            (["--lidar-noise", "loud"], "--lidar-noise: must be a number, got 'loud'"),
            (["--strategy", "a b"], "--strategy: must be one word"),
            (["--port", "0"], "--port: must be 1..65535"),
            (["--port", "70000"], "--port: must be 1..65535"),
            (["--ready-timeout", "0"], "--ready-timeout: must be a positive, finite number of wall seconds"),
        ],
    )
    def test_bad_value_is_refused_with_its_reason(
        self, flags: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
    ) -> None:
        """Each bad flag exits 2 with a message naming the flag and what is wrong, creating nothing."""
        out = tmp_path / "out"
        err = refused(["up", "--out", str(out), "--port", str(free_port()), *flags], capsys)
        assert message in err
        assert not out.exists()

    def test_unwritable_output_folder_is_refused(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """An output folder that cannot be created (its parent is a file) is refused."""
        blocker = tmp_path / "file"
        blocker.write_text("")
        err = refused(["up", "--out", str(blocker / "out"), "--port", str(free_port())], capsys)
        assert "--out:" in err and "cannot be written" in err

    def test_output_path_that_is_a_file_is_refused(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """An --out naming an existing file is refused and the file is untouched."""
        target = tmp_path / "results"
        target.write_text("keep")
        assert "is not a folder" in refused(["up", "--out", str(target), "--port", str(free_port())], capsys)
        assert target.read_text() == "keep"

    def test_occupied_port_is_refused(self, busy_port: int, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """A router port already in use is refused before any process starts."""
        out = tmp_path / "out"
        err = refused(["up", "--out", str(out), "--port", str(busy_port)], capsys)
        assert f"--port {busy_port}" in err and "already in use" in err
        assert not (out / "logs").exists()

    def test_bad_procfile_is_refused(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """A missing or malformed Procfile is refused with the file's problem."""
        base = ["up", "--out", str(tmp_path / "out"), "--port", str(free_port()), "--procfile"]
        assert "cannot read Procfile" in refused([*base, str(tmp_path / "none")], capsys)
        bad = tmp_path / "Procfile"
        bad.write_text("simulator python -m simulator\n")
        assert "expected `name: command`" in refused([*base, str(bad)], capsys)

    def test_procfile_without_simulator_is_refused(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """A Procfile with nothing to run the mission is refused."""
        path = tmp_path / "Procfile"
        path.write_text("svc: python -c pass\n")
        err = refused(["up", "--out", str(tmp_path / "out"), "--port", str(free_port()), "--procfile", str(path)], capsys)
        assert "has no 'simulator' entry" in err

    def test_defaults_match_the_design(self) -> None:
        """Defaults: 1 robot, 300 s, seed 0, speed max, fast camera, fleet strategy, out `out`, port 7447."""
        args = cli.build_parser().parse_args(["up"])
        assert (args.robots, args.duration, args.seed, args.speed, args.camera, args.out, args.port) == (
            1, 300.0, 0, "max", "fast", Path("out"), 7447,
        )  # fmt: skip
        assert args.strategy == "fleet" and args.no_obstacles is False and args.odom_noise is None
        assert args.wheel_accel is None and args.lidar_noise is None  # the simulator's own defaults

    def test_placeholders_carry_the_flags(self, tmp_path: Path) -> None:
        """Flags become Procfile values: obstacles flag, odometry noise for the simulator, speed."""
        args = cli.build_parser().parse_args(["up", "--no-obstacles", "--odom-noise", "0.02", "--speed", "2.50", "--robots", "3"])
        params = cli._params(args, tmp_path)
        assert params["obstacles_flag"] == "--no-obstacles"
        assert params["sim_extra"] == "--odom-noise 0.02"
        assert (params["speed"], params["robots"], params["out"]) == ("2.5", "3", str(tmp_path))

    def test_the_robots_dynamics_reach_the_simulators_command_line(self, tmp_path: Path) -> None:
        """--wheel-accel and --lidar-noise go to the simulator's command line from the Procfile, and
        it runs with them; left out, neither is passed and the simulator runs the Gazebo model's."""
        argv = ["up", "--wheel-accel", "0", "--lidar-noise", "0.025", "--lockstep"]
        args = cli.build_parser().parse_args(argv)
        assert cli._params(args, tmp_path)["sim_extra"] == "--wheel-accel 0 --lidar-noise 0.025 --lag 0"
        for flags, expected in (
            (argv[1:], (0.0, 0.025)),
            ([], (world.MAX_WHEEL_ACCELERATION, world.LIDAR_NOISE)),
        ):
            args = cli.build_parser().parse_args(["up", *flags])
            specs = procfile.expand(procfile.load(args.procfile), cli._params(args, tmp_path), robot_ids(1))
            (sim_argv,) = (spec.argv for spec in specs if spec.name == "simulator")
            assert sim_argv[1:3] == ("-m", "simulator")
            assert ("--wheel-accel" in sim_argv, "--lidar-noise" in sim_argv) == (bool(flags), bool(flags))
            parser = simulator_main.build_parser()
            settings = simulator_main.parse_settings(parser, parser.parse_args(list(sim_argv[3:])))
            assert (settings.wheel_accel, settings.lidar_noise) == expected

    def test_the_summary_records_the_dynamics_the_simulator_ran(self, tmp_path: Path) -> None:
        """summary.json's wheel_accel and lidar_noise: the flags' values, or the simulator's defaults."""
        result = RunResult(0, "completed", "done", {}, 0.0, 1.0)
        for flags, expected in (([], (1.0, 0.01)), (["--wheel-accel", "0.5", "--lidar-noise", "0"], (0.5, 0.0))):
            args = cli.build_parser().parse_args(["up", *flags])
            summary = build_summary(args, result, MissionMonitor(10.0), [], tmp_path)
            assert (summary["wheel_accel"], summary["lidar_noise"]) == expected


class TestSubcommands:
    def test_help_lists_every_subcommand(self, capsys: pytest.CaptureFixture[str]) -> None:
        """`auro --help` names up, estop and map."""
        with pytest.raises(SystemExit) as info:
            cli.main(["--help"])
        assert info.value.code == 0
        out = capsys.readouterr().out
        assert all(name in out for name in ("up", "estop", "map"))

    def test_a_subcommand_is_required(self, capsys: pytest.CaptureFixture[str]) -> None:
        """`auro` alone is a usage error."""
        assert "required" in refused([], capsys)


class TestMap:
    def test_map_writes_pgm_and_yaml(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """`auro map DIR` writes a 153x134 binary PGM and its map_server YAML."""
        assert cli.main(["map", str(tmp_path / "maps")]) == 0
        pgm = (tmp_path / "maps" / "map.pgm").read_bytes()
        header = f"P5\n{MAP_WIDTH} {MAP_HEIGHT}\n255\n".encode()
        assert pgm.startswith(header) and len(pgm) == len(header) + MAP_WIDTH * MAP_HEIGHT
        yaml = (tmp_path / "maps" / "map.yaml").read_text()
        assert "image: map.pgm" in yaml and "resolution: 0.05" in yaml and "origin: [-4.33, -3.37, 0.0]" in yaml
        assert str(tmp_path / "maps" / "map.yaml") in capsys.readouterr().out

    def test_map_without_obstacles_has_fewer_occupied_cells(self, tmp_path: Path) -> None:
        """--no-obstacles exports the arena without the four obstacles."""
        cli.main(["map", str(tmp_path / "a")])
        cli.main(["map", str(tmp_path / "b"), "--no-obstacles"])
        with_obstacles = (tmp_path / "a" / "map.pgm").read_bytes().count(0)
        without = (tmp_path / "b" / "map.pgm").read_bytes().count(0)
        assert without < with_obstacles


class TestEstop:
    def estop(self, env: dict[str, str], port: int, state: str, *extra: str) -> subprocess.CompletedProcess[str]:
        argv = [sys.executable, "-m", "deploy.cli", "estop", state, "--port", str(port), *extra]
        return subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True, timeout=60, check=False)

    async def test_estop_without_a_simulator_is_sent_but_fails_clearly(
        self, bus: Bus, bus2: Bus, router_port: int, proc_env: dict[str, str]
    ) -> None:
        """With a router but no simulator, `auro estop on` publishes an engaged EStop yet exits 1:
        nobody acknowledged it (the simulator's acknowledgement is tested in test_estop_ack)."""
        sub = bus.reliable(keys.ESTOP, EStop)
        await wait_matching(bus2, keys.ESTOP)  # the router has it: the CLI, joining later, is told at once
        on = self.estop(proc_env, router_port, "on", "--timeout", "1.5")
        assert on.returncode == 1, on.stdout
        assert "no simulator acknowledged" in on.stderr and on.stdout == ""
        first = await sub.recv(10)
        assert (first.msg.engaged, first.msg.source) == (True, "cli") and first.msg.command_id

    def test_estop_without_router_fails_clearly(self, proc_env: dict[str, str]) -> None:
        """With no router listening, estop exits 1 saying so."""
        done = self.estop(proc_env, free_port(), "on")
        assert done.returncode == 1
        assert "no router listens" in done.stderr

    def test_estop_refuses_a_bad_state(self, capsys: pytest.CaptureFixture[str]) -> None:
        """Only on and off are states."""
        assert "invalid choice" in refused(["estop", "maybe"], capsys)
