"""`auro up --secure` and `--host`: the host shares, the launch plans deploy/hosts.py gives the
runner (routers, per-process identities, what the sim host waits for), their refusals, and a
short secure mission on loopback run by `auro up --secure` itself."""

from __future__ import annotations

import asyncio
import json
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from conftest import ROOT, free_port

from bus_schema import keys
from bus_schema.bus import Bus
from bus_schema.world import robot_ids
from bus_schema.zconfig import ZenohSettings
from deploy import hosts, procfile
from deploy.secure import configs

ROBOTS = tuple(robot_ids(2))
ENTRIES = procfile.load(procfile.DEFAULT_PROCFILE)
PARAMS = {
    "robots": "2", "seed": "0", "duration": "10", "speed": "max", "camera": "fast", "strategy": "fleet",
    "out": "/tmp/x", "obstacles_flag": "", "sim_extra": "",
}  # fmt: skip
SPECS = procfile.expand(ENTRIES, PARAMS, ROBOTS)
ROBOT1 = {"controller-robot1", "pose-robot1", "nav_planner-robot1"}


def names(specs: list[procfile.ProcSpec]) -> set[str]:
    return {s.name for s in specs}


def plan(out: Path, **kw: object) -> hosts.Launch:
    args: dict[str, object] = {"host": None, "secure": True, "connect": None, "port": free_port(), "namespace": "auro"} | kw
    launch = hosts.plan(SPECS, ENTRIES, ROBOTS, out=out, **args)  # type: ignore[arg-type]
    assert launch is not None
    return launch


@pytest.fixture(scope="module")
def sim_launch(tmp_path_factory: pytest.TempPathFactory) -> hosts.Launch:
    """The sim host of a namespace deployment: its credentials serve the robot-host tests too."""
    return plan(tmp_path_factory.mktemp("sim"), host="sim", connect="tls/10.200.1.1:7447")


class TestShares:
    def test_each_robot_host_runs_its_robots_entries_and_the_sim_host_the_rest(self) -> None:
        assert names(hosts.share(SPECS, ENTRIES, ROBOTS, "robot1")) == ROBOT1
        sim = names(hosts.share(SPECS, ENTRIES, ROBOTS, "sim"))
        assert sim == {"simulator", "item_assessment", "random_goal", "world_model", "logger", "recorder"}
        every = sim | {n for r in ROBOTS for n in names(hosts.share(SPECS, ENTRIES, ROBOTS, r))}
        assert every == names(SPECS)

    def test_an_unknown_host_is_refused_by_name(self) -> None:
        with pytest.raises(hosts.HostError, match="robot3"):
            hosts.share(SPECS, ENTRIES, ROBOTS, "robot3")


class TestPlans:
    def test_a_plain_run_needs_no_plan(self, tmp_path: Path) -> None:
        launch = hosts.plan(SPECS, ENTRIES, ROBOTS, host=None, secure=False, connect=None, port=7447, out=tmp_path, namespace="a")
        assert launch is None

    def test_secure_on_one_machine_runs_every_router_and_gives_each_process_its_identity(self, tmp_path: Path) -> None:
        port = free_port()
        launch = plan(tmp_path, port=port)
        assert launch.simulator == "simulator" and names(launch.specs) == names(SPECS)
        assert launch.router_argv.count("--zenoh-config") == 3  # router-sim, router-robot1, router-robot2
        assert (launch.router_host, launch.port, launch.wait_for) == ("127.0.0.1", port, ())
        assert launch.child_env["nav_planner-robot2"] == {
            "AURO_ZENOH_CONFIG": str(tmp_path / "secure" / "client-nav_planner-robot2.json5"),
            "AURO_ZENOH_CONNECT": f"tls/127.0.0.1:{port + 2}",
        }
        assert launch.child_env["logger"]["AURO_ZENOH_CONNECT"] == f"tls/127.0.0.1:{port}"
        assert launch.bus_settings.config_file == tmp_path / "secure" / "client-viewer.json5"
        assert launch.extra_env == {}  # loopback: the remote guard stays on
        info = json.loads((tmp_path / "secure" / hosts.CREDENTIALS).read_text())
        assert info == {"robots": list(ROBOTS), "sim_endpoint": f"tls/127.0.0.1:{port}", "namespace": "auro"}
        assert (tmp_path / "secure" / "passwords.txt").stat().st_mode & 0o077 == 0

    def test_the_sim_host_waits_for_every_robot_hosts_processes(self, sim_launch: hosts.Launch) -> None:
        assert "simulator" in names(sim_launch.specs) and not names(sim_launch.specs) & ROBOT1
        assert set(sim_launch.wait_for) == ROBOT1 | {"controller-robot2", "pose-robot2", "nav_planner-robot2"}
        assert (sim_launch.router_host, sim_launch.port) == ("10.200.1.1", 7447)
        assert sim_launch.router_argv.count("--zenoh-config") == 1 and sim_launch.router_argv[-1].endswith("router-sim.json5")
        assert sim_launch.extra_env == {"AURO_ZENOH_ALLOW_REMOTE": "1"}

    def test_a_robot_host_runs_its_router_and_a_watcher_instead_of_the_simulator(
        self, sim_launch: hosts.Launch, tmp_path: Path
    ) -> None:
        assert sim_launch.secure_dir is not None
        launch = plan(tmp_path, host="robot1", connect="tls/10.200.1.1:7447", port=7448, secure_dir=sim_launch.secure_dir)
        assert names(launch.specs) == ROBOT1 | {hosts.WATCHER} and launch.simulator == hosts.WATCHER
        assert (launch.router_host, launch.port) == ("127.0.0.1", 7448)
        assert launch.router_argv[-1].endswith("router-robot1.json5")
        watcher = launch.child_env[hosts.WATCHER]
        assert watcher["AURO_ZENOH_CONFIG"].endswith("client-viewer-robot1.json5")
        assert watcher["AURO_ZENOH_CONNECT"] == "tls/127.0.0.1:7448"
        router = (tmp_path / "secure" / "router-robot1.json5").read_text()
        assert "tls/10.200.1.1:7447" in router and str(sim_launch.secure_dir / "certs") in router
        # Its link password is the one the sim host's router expects.
        sim_users = configs.read_passwords(sim_launch.secure_dir / "users-router-sim.txt")
        ours = configs.read_passwords(tmp_path / "secure" / "passwords.txt")
        assert ours["router-robot1"] == sim_users["router-robot1"]

    @pytest.mark.parametrize(
        ("kw", "match"),
        [
            ({"host": "robot1", "connect": None}, "--connect"),
            ({"host": "robot1", "connect": "tls/10.200.1.1:7447"}, "--secure-dir"),
            ({"host": "robot7", "connect": "tls/10.200.1.1:7447"}, "robot7"),
            ({"host": None, "connect": "tls/10.200.1.1:7447"}, "only a --host launch"),
            ({"host": "sim", "connect": "tcp/10.200.1.1:7447"}, "tcp/10.200.1.1:7447"),
            ({"host": "sim", "connect": "tls/10.200.1.1"}, "tls/10.200.1.1"),
            ({"host": "sim", "secure": False, "connect": "tls/10.200.1.1:7447"}, "tls needs --secure"),
            ({"host": "robot1", "connect": "tls/127.0.0.1:7450", "port": 7450}, "--port 7450"),
        ],
    )
    def test_refusals_name_the_bad_value(self, tmp_path: Path, kw: dict[str, object], match: str) -> None:
        with pytest.raises(hosts.HostError, match=re.escape(match)):
            plan(tmp_path, **kw)

    def test_credentials_for_another_fleet_or_sim_endpoint_are_refused(self, sim_launch: hosts.Launch, tmp_path: Path) -> None:
        with pytest.raises(hosts.HostError, match=re.escape("tls/10.200.9.9:7447")):
            plan(tmp_path, host="robot1", connect="tls/10.200.9.9:7447", port=7448, secure_dir=sim_launch.secure_dir)
        with pytest.raises(hosts.HostError, match=re.escape("not ['robot1']")):
            hosts.plan(SPECS, ENTRIES, ("robot1",), host="robot1", secure=True, connect="tls/10.200.1.1:7447", port=7448,
                       out=tmp_path, namespace="auro", secure_dir=sim_launch.secure_dir)  # fmt: skip

    def test_a_plain_multi_host_launch_writes_a_tcp_router_tree(self, tmp_path: Path) -> None:
        launch = plan(tmp_path, host="robot2", secure=False, connect="tcp/10.200.1.1:7447", port=7448)
        router = (tmp_path / hosts.HOSTS_DIR / "router-robot2.json5").read_text()
        assert "tcp/127.0.0.1:7448" in router and "tcp/10.200.1.1:7447" in router and "tls" not in router
        assert launch.child_env["pose-robot2"] == {"AURO_ZENOH_CONNECT": "tcp/127.0.0.1:7448"}


class TestHostViewerAcl:
    def test_a_robot_routers_host_viewer_is_allow_listed_read_only(self, tmp_path: Path) -> None:
        topology = configs.Topology(robots=ROBOTS, cert_dir=tmp_path, host_viewers=True)
        acl = configs.access_control(topology, "router-robot1")
        held = {str(p["id"]) for p in acl["policies"] if "viewer-robot1" in p["subjects"]}  # type: ignore[attr-defined]
        assert held == {"bus", "watch-services", "history", "history-readers"}  # watch, receive, query what anyone may
        assert "publish-nav_planner-robot1" not in held
        assert "viewer-robot2" not in topology.local_identities("router-robot1")
        assert topology.router_of("viewer-robot2") == "router-robot2"
        plain = configs.Topology(robots=ROBOTS, cert_dir=tmp_path)
        assert "viewer-robot1" not in plain.client_identities  # off by default: the examples stay as they are


class TestWatcher:
    """A robot host's stand-in for the simulator, on a real router (liveliness tokens)."""

    async def test_it_ends_0_once_the_simulator_has_come_and_gone(self, bus: Bus, zsettings: ZenohSettings) -> None:
        watcher = asyncio.create_task(hosts.watch(zsettings, ("logger", "simulator")))
        logger: Any = bus.declare_token(keys.alive("logger"))
        await asyncio.sleep(0.5)
        assert not watcher.done()  # the sim host is up, its simulator not yet
        simulator: Any = bus.declare_token(keys.alive("simulator"))
        await asyncio.sleep(0.5)
        assert not watcher.done()  # the mission runs
        simulator.undeclare()
        assert await asyncio.wait_for(watcher, 15) == 0
        logger.undeclare()

    async def test_it_ends_1_when_the_sim_host_goes_away_before_its_simulator_started(
        self, bus: Bus, zsettings: ZenohSettings
    ) -> None:
        watcher = asyncio.create_task(hosts.watch(zsettings, ("logger", "simulator")))
        logger: Any = bus.declare_token(keys.alive("logger"))
        await asyncio.sleep(0.5)
        assert not watcher.done()
        logger.undeclare()
        assert await asyncio.wait_for(watcher, 15) == 1


def test_auro_up_refuses_a_robot_host_without_connect_with_exit_2(tmp_path: Path) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "up", "--secure", "--host", "robot1", "--out", str(tmp_path)],
        cwd=ROOT, capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert done.returncode == 2, done.stderr
    assert "--host robot1 needs --connect" in done.stderr


@pytest.mark.slow
def test_auro_up_secure_runs_a_mission_on_loopback(tmp_path: Path) -> None:
    """Every router on loopback, every process under its own identity: the mission completes."""
    out = tmp_path / "out"
    port = free_port()
    done = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "up", "--secure", "--robots", "2", "--duration", "8", "--seed", "1",
         "--port", str(port), "--out", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["exit_reason"] == "completed" and summary["sim_seconds"] >= 7.99
    assert not any(summary["restarts"].values()), summary["restarts"]
    client = (out / "secure" / "client-nav_planner-robot1.json5").read_text()
    assert f"tls/127.0.0.1:{port + 1}" in client and "usrpwd" in client
    log = (out / "logs" / "nav_planner-robot1.log").read_text()
    assert "cannot open a session" not in log
    rows = (out / "log.csv").read_text().splitlines()
    assert len(rows) > 1
