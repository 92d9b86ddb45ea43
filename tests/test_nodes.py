"""`auro nodes`: live processes from their liveliness tokens, pace state from `pace/{name}` acks,
restarts from the runner's OUT/nodes.json."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys

import pytest
from conftest import ROOT
from test_deploy_runner import Fleet, config, fleet, until  # noqa: F401  (fleet is a fixture)

from bus_schema import keys
from bus_schema.bus import Bus
from bus_schema.messages import Clock, PaceAck
from deploy import cli, introspect
from deploy.introspect import NodesSnapshot, PaceState, format_nodes, pace_text
from deploy.runner import NODES_FILE, Runner


class TestPaceText:
    def test_a_loop_ahead_of_the_clock_waits_for_it(self) -> None:
        assert pace_text(PaceState(False, 2.05, 3), 2.0) == "paced loop: awaits sim 2.050 s (clock 2.000): waits for the clock"

    def test_a_loop_at_or_behind_the_clock_holds_it(self) -> None:
        assert pace_text(PaceState(True, 2.0, 1), 2.0).endswith("working, the clock waits for it")
        assert pace_text(PaceState(True, 2.0, 1), 2.0).startswith("input-driven")

    def test_no_ack_and_not_paced(self) -> None:
        assert pace_text(PaceState(False), 1.0) == "paced loop: no ack in the window"
        assert pace_text(None, 1.0) == "-"


class TestFormat:
    def test_rows_join_the_runner_and_the_bus(self) -> None:
        """A started process shows its token, pid and restarts; a dead one is flagged; an unknown token has no restarts."""
        snap = NodesSnapshot(1.0, {"solo", "simulator", "extra"}, {"solo": PaceState(False, 5.1, 2)}, 5.0)
        runner = {"port": 1, "state": "running", "updated": "now", "processes": [
            {"name": "router", "role": "router", "pid": 10, "running": True, "restarts": 0, "exit_codes": []},
            {"name": "solo", "role": "service", "pid": 11, "running": True, "restarts": 2, "exit_codes": [-9, 1]},
            {"name": "gone", "role": "service", "pid": 12, "running": False, "restarts": 0, "exit_codes": [1]},
            {"name": "simulator", "role": "simulator", "pid": 13, "running": True, "restarts": 0, "exit_codes": []},
        ]}  # fmt: skip
        lines = format_nodes(snap, runner, "127.0.0.1:1").splitlines()
        row = {line.split()[0]: line.split(maxsplit=1)[1] for line in lines[2:-1]}
        assert row["solo"].split()[:5] == ["yes", "11", "2", "(exit", "codes"] and "waits for the clock" in row["solo"]
        assert row["gone"].startswith("NO (exited)")
        assert row["router"].startswith("running")
        assert row["extra"].split()[:4] == ["yes", "-", "-", "-"]
        assert list(row) == ["gone", "router", "simulator", "solo", "extra"]

    def test_without_nodes_json_restarts_are_unknown(self) -> None:
        text = format_nodes(NodesSnapshot(1.0, {"solo"}, {}, None), None, "127.0.0.1:1")
        assert "no clock" in text and "restarts unknown: no readable nodes.json" in text


class TestSnapshot:
    async def test_tokens_acks_and_clock_are_read_from_the_bus(self, bus: Bus, bus2: Bus) -> None:
        """Process and pace tokens and the newest pace ack of each participant come from a real router."""
        tokens = [bus.declare_token(keys.alive(n)) for n in ("loop", "driven")]
        tokens += [bus.declare_token(keys.alive_pace("loop")), bus.declare_token(keys.alive_pace_input("driven"))]

        async def publish() -> None:
            for i in range(1, 40):
                bus.publish(keys.CLOCK, Clock(stamp=i * 0.05))
                bus.publish(keys.pace("loop"), PaceAck(participant="loop", awaiting=i * 0.05 + 0.05))
                await asyncio.sleep(0.02)

        publisher = asyncio.create_task(publish())
        snap = await introspect.nodes_snapshot(bus2, 0.6)
        await publisher
        for token in tokens:
            token.undeclare()
        assert {"loop", "driven"} <= snap.processes
        assert snap.pace["loop"].input_driven is False and snap.pace["loop"].acks > 0
        assert snap.pace["driven"] == PaceState(True)
        assert snap.clock is not None and snap.pace["loop"].awaiting is not None
        assert snap.pace["loop"].awaiting > 0.05


class TestRunnerNodesFile:
    async def test_restarts_reach_nodes_json_and_auro_nodes(self, fleet: Fleet) -> None:  # noqa: F811
        """The runner rewrites OUT/nodes.json on a restart; `auro nodes --out OUT` finds the port in it and
        prints the process alive with its restart and exit code."""
        specs = fleet.specs(fleet.service("solo"), fleet.sim("--finish-file", str(fleet.finish)), duration="100000")
        cfg = config(fleet)
        runner = Runner(specs, cfg)
        task = asyncio.create_task(runner.run())
        try:
            await until(lambda: runner.simulator.starts == 1)
            solo = runner.services[0]
            assert solo.proc is not None
            nodes = json.loads((fleet.out / NODES_FILE).read_text())
            assert nodes["port"] == cfg.port and nodes["state"] == "running"
            os.killpg(solo.proc.pid, signal.SIGKILL)
            await until(lambda: solo.restarts == 1)
            nodes = json.loads((fleet.out / NODES_FILE).read_text())
            entry = next(p for p in nodes["processes"] if p["name"] == "solo")
            assert (entry["restarts"], entry["exit_codes"], entry["pid"]) == (1, [-signal.SIGKILL], solo.proc.pid)
            env = dict(os.environ, AURO_NAMESPACE=cfg.namespace)

            def solo_row() -> str:
                command = [sys.executable, "-m", "deploy.cli", "nodes", "--out", str(fleet.out), "--duration", "0.3"]
                done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=60, check=False)
                assert done.returncode == 0, done.stderr
                return next(line for line in done.stdout.splitlines() if line.startswith("solo "))

            row = await asyncio.to_thread(solo_row)
            for _ in range(20):  # the restarted process's token may still be on its way
                if row.split()[1] == "yes":
                    break
                await asyncio.sleep(0.2)
                row = await asyncio.to_thread(solo_row)
            assert row.split()[1:4] == ["yes", str(solo.proc.pid), "1"] and "exit codes -9" in row
        finally:
            fleet.finish.touch()
            result = await asyncio.wait_for(task, 30)
        assert result.reason == "completed"
        assert json.loads((fleet.out / NODES_FILE).read_text())["state"] == "stopped"

    def test_a_bad_port_is_refused(self, capsys: pytest.CaptureFixture[str]) -> None:
        """`auro nodes --port 0` exits 2 naming the value."""
        with pytest.raises(SystemExit) as info:
            cli.main(["nodes", "--port", "0"])
        assert info.value.code == 2
        assert "--port: must be 1..65535, got 0" in capsys.readouterr().err
