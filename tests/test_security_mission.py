"""A short mission of the real processes through the secure deployment: every Procfile entry runs
with its own identity (AURO_ZENOH_CONFIG + AURO_ZENOH_CONNECT) on its own host's router, robot1's
services behind router-robot1, the rest behind router-sim, and the test watches as the read-only
viewer. `auro up` gives every process one shared tcp endpoint, so this test starts them itself.
"""

from __future__ import annotations

import asyncio
import csv
import os
import subprocess
import sys
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from conftest import ROOT, free_port, stop_group, wait_port

from bus_schema import keys
from bus_schema.bus import Bus, Envelope
from bus_schema.messages import SimTruth, Twist
from bus_schema.zconfig import ZenohSettings
from deploy import procfile
from deploy.secure.certs import make_certs
from deploy.secure.configs import Topology, Written, write_deployment

pytestmark = pytest.mark.slow

DURATION = 15.0  # [s] sim time
START = (-3.5, 0.0)  # robot1's start pose with one robot


def start(argv: list[str] | tuple[str, ...], env: dict[str, str], log: Path) -> subprocess.Popen[bytes]:
    with log.open("wb") as sink:
        return subprocess.Popen(argv, cwd=ROOT, env=env, start_new_session=True, stdout=sink, stderr=subprocess.STDOUT)


def tail_logs(folder: Path) -> dict[str, str]:
    return {p.stem: p.read_text(errors="replace")[-2000:] for p in folder.glob("*.log")}


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture
def secure(tmp_path: Path) -> Iterator[tuple[Topology, Written]]:
    sim = f"tls/127.0.0.1:{free_port()}"
    topology = Topology(
        robots=("robot1",),
        cert_dir=tmp_path / "certs",
        namespace=f"secm{uuid.uuid4().hex[:8]}",
        sim_listen=sim,
        sim_endpoint=sim,
        robot_endpoints={"robot1": f"tls/127.0.0.1:{free_port()}"},
    )
    make_certs(topology.cert_dir, servers=topology.routers, clients=topology.client_identities)
    written = write_deployment(topology, tmp_path / "zenoh")
    routers = []
    try:
        for router in topology.routers:
            routers.append(
                start(
                    [sys.executable, "-m", "deploy.secure.router", "--zenoh-config", str(written.routers[router])],
                    dict(os.environ),
                    tmp_path / f"{router}.log",
                )
            )
            wait_port(int(topology.endpoint_of(router).rsplit(":", 1)[1]), timeout=60)
        yield topology, written
    finally:
        for proc in routers:
            stop_group(proc)


class TestSecureMission:
    async def test_a_mission_runs_with_every_process_under_its_own_identity(
        self, secure: tuple[Topology, Written], tmp_path: Path
    ) -> None:
        """The robot drives (planner cmd_vel reaches the simulator), the logger logs, the simulator exits 0."""
        topology, written = secure
        out = tmp_path / "out"
        out.mkdir()
        params = {
            "robots": "1", "seed": "0", "duration": f"{DURATION:g}", "speed": "max", "camera": "fast",
            "strategy": "fleet", "out": str(out), "obstacles_flag": "", "sim_extra": "",
        }  # fmt: skip
        specs = procfile.expand(procfile.load(procfile.DEFAULT_PROCFILE), params, topology.robots)
        base = {k: v for k, v in os.environ.items() if not k.startswith("AURO_")}

        def env_for(name: str) -> dict[str, str]:
            return base | {
                "AURO_NAMESPACE": topology.namespace,
                "AURO_ZENOH_CONFIG": str(written.clients[name]),
                "AURO_ZENOH_CONNECT": topology.endpoint_of(topology.router_of(name)),
                "PYTHONUNBUFFERED": "1",
            }

        viewer = ZenohSettings(
            connect=(topology.sim_endpoint,), config_file=written.clients["viewer"], namespace=topology.namespace
        )
        procs: dict[str, subprocess.Popen[bytes]] = {}
        try:
            async with Bus.open(viewer) as bus:
                alive = bus.alive(keys.ALL_ALIVE)
                commands = bus.reliable(keys.cmd_vel("robot1"), Twist, maxsize=100_000)
                truths: list[SimTruth] = []

                def on_truth(env: Envelope[SimTruth]) -> None:
                    truths.append(env.msg)

                bus.latest(keys.SIM_TRUTH, SimTruth).on_update.append(on_truth)
                services = [s for s in specs if s.name != "simulator"]
                for spec in services:
                    procs[spec.name] = start(spec.argv, env_for(spec.name), tmp_path / f"{spec.name}.log")
                expected = {keys.alive(s.name) for s in services}
                await alive.wait_for(lambda tokens: expected <= tokens, 90)
                sim = next(s for s in specs if s.name == "simulator")
                procs["simulator"] = start(sim.argv, env_for("simulator"), tmp_path / "simulator.log")
                code = await asyncio.to_thread(procs["simulator"].wait, 150)
                crashed = {name: p.returncode for name, p in procs.items() if name != "simulator" and p.poll() is not None}
        finally:
            codes = {name: stop_group(p) for name, p in procs.items()}
        logs = tail_logs(tmp_path)
        assert code == 0, logs.get("simulator")
        assert crashed == {}, {name: logs.get(name) for name in crashed}
        assert all(c == 0 for c in codes.values()), codes
        moving = [c.msg for c in iter(commands.get_nowait, None) if abs(c.msg.linear_x) > 0.01]
        assert moving, "the planner's cmd_vel never reached the viewer"
        assert truths and truths[-1].stamp >= DURATION - 1.0
        final = truths[-1].robots[0]
        assert abs(final.x - START[0]) + abs(final.y - START[1]) > 0.3, "robot1 never left its start pose"
        rows = read_csv(out / "log.csv")
        assert rows and float(rows[-1]["sim_time"]) >= DURATION - 2.0
