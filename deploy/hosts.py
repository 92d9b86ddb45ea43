"""Multi-host and secure launches of `auro up`: which processes run on which host, with which router.

A deployment is a tree of routers: the sim host's router is the root, each robot host runs its
own router connected to it (deploy/secure/README.md). `auro up --host H` runs one host's share
of the Procfile:

- `sim`: the simulator and every fleet-wide entry (item_assessment, random_goal, world_model,
  logger, recorder, ...). Its router listens on `--connect` (the endpoint every host reaches the
  sim router at). The simulator starts once this host's services *and* every robot host's
  services hold their liveliness tokens (they arrive through the router tree).
- `robot1`, `robot2`, ...: that robot's entries (`controller-{robot}`, `pose-{robot}`,
  `nav_planner-{robot}`). Its router listens on 127.0.0.1:`--port` for its own services and
  connects to `--connect`. No simulator runs here: in its place the runner starts `sim-host`
  (`python -m deploy.hosts watch`), which exits 0 once the sim host's simulator has come and
  gone (the mission ended, or the sim host went away with it), and 1 when the sim host's
  processes all vanish before a simulator ever appeared. So a robot host ends with the mission,
  or on Ctrl-C; its router, like every service, is restarted if it dies.

`--secure` runs every link over mutual TLS with a user and password per process and access
control on every router (deploy/secure/configs.py). Without `--host` the whole fleet runs on
this machine, every "host" router on loopback in one router process (sim router on `--port`,
robot i's on `--port` + i). Credentials (passwords.txt, certs/) are throwaway: made into
OUT/secure unless `--secure-dir DIR` names existing ones. A robot host needs the sim host's:
`--secure-dir SIM_OUT/secure` (copied over); OUT/secure/credentials.json says what they are
for, and a robot host refuses credentials made for another fleet or sim endpoint.

Endpoints other than loopback (a real host's address, or a test's network namespace) need no
flag: the runner sets AURO_ZENOH_ALLOW_REMOTE=1 for its children when `--connect` is not on
loopback. Multicast scouting stays off everywhere.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from bus_schema import keys
from bus_schema.bus import Bus
from bus_schema.runtime import setup_logging
from bus_schema.zconfig import ZenohSettings, add_zenoh_args, settings_from_args
from deploy.procfile import Entry, ProcSpec
from deploy.runner import SIMULATOR, port_free
from deploy.secure import configs
from deploy.secure.certs import DEFAULT_HOSTS, make_certs

log = logging.getLogger("auro.hosts")

SIM_HOST = "sim"
WATCHER = "sim-host"  # a robot host's stand-in for the simulator (see the module doc)
SECURE_DIR = "secure"  # in OUT: credentials and this host's configs
CREDENTIALS = "credentials.json"  # in the credentials folder: what they were made for
HOSTS_DIR = "hosts"  # in OUT: the routers' configs of a plain (tcp) multi-host launch
_ENDPOINT = re.compile(r"^(tcp|tls)/([A-Za-z0-9.\-]+):(\d{1,5})$")
_LOOPBACK = re.compile(r"^(127\.\d+\.\d+\.\d+|localhost)$")


class HostError(ValueError):
    """A multi-host or secure launch that cannot work; the message names the bad value."""


@dataclass(frozen=True)
class Endpoint:
    protocol: str
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.protocol}/{self.host}:{self.port}"

    @property
    def loopback(self) -> bool:
        return bool(_LOOPBACK.match(self.host))


def parse_endpoint(text: str) -> Endpoint:
    match = _ENDPOINT.match(text)
    if not match or not 1 <= int(match[3]) <= 65535:
        raise HostError(f"--connect wants PROTOCOL/HOST:PORT with tcp or tls, got {text!r}")
    return Endpoint(match[1], match[2], int(match[3]))


@dataclass(frozen=True)
class Launch:
    """What the runner needs for one host's share (see RunnerConfig's fields of the same names)."""

    specs: list[ProcSpec]
    simulator: str
    port: int
    router_host: str
    router_argv: tuple[str, ...]
    bus_settings: ZenohSettings
    child_env: dict[str, dict[str, str]] = field(default_factory=dict)
    wait_for: tuple[str, ...] = ()
    extra_env: dict[str, str] = field(default_factory=dict)
    secure_dir: Path | None = None


def robot_processes(entries: Sequence[Entry], robot: str) -> tuple[str, ...]:
    return tuple(e.name.format(robot=robot) for e in entries if e.per_robot)


def share(specs: Sequence[ProcSpec], entries: Sequence[Entry], robots: Sequence[str], host: str) -> list[ProcSpec]:
    """The processes of `specs` that run on `host`: a robot's entries, or everything else on sim."""
    if host == SIM_HOST:
        theirs = {name for robot in robots for name in robot_processes(entries, robot)}
        return [s for s in specs if s.name not in theirs]
    if host not in robots:
        raise HostError(f"--host must be {SIM_HOST} or one of {', '.join(robots)}, got {host!r}")
    mine = set(robot_processes(entries, host))
    return [s for s in specs if s.name in mine]


def watcher_spec() -> ProcSpec:
    return ProcSpec(WATCHER, (sys.executable, "-m", "deploy.hosts", "watch"))


def _router_argv(files: Sequence[Path]) -> tuple[str, ...]:
    argv: list[str] = [sys.executable, "-m", "deploy.secure.router"]
    for path in files:
        argv += ["--zenoh-config", str(path)]
    return tuple(argv)


def plan(
    specs: Sequence[ProcSpec],
    entries: Sequence[Entry],
    robots: Sequence[str],
    *,
    host: str | None,
    secure: bool,
    connect: str | None,
    port: int,
    out: Path,
    namespace: str,
    secure_dir: Path | None = None,
) -> Launch | None:
    """The launch of `host`'s share (all hosts when None); None for a plain one-machine run."""
    if host is None and connect is not None:
        raise HostError(f"--connect {connect}: only a --host launch connects to another host's router")
    if secure_dir is not None and not secure:
        raise HostError(f"--secure-dir {secure_dir}: only with --secure")
    if host is not None and host != SIM_HOST and host not in robots:
        raise HostError(f"--host must be {SIM_HOST} or one of {', '.join(robots)}, got {host!r}")
    if host is not None and host != SIM_HOST and connect is None:
        raise HostError(f"--host {host} needs --connect: the sim host's router endpoint")
    if not secure and host is None:
        return None
    protocol = "tls" if secure else "tcp"
    sim = parse_endpoint(connect) if connect is not None else Endpoint(protocol, "127.0.0.1", port)
    if sim.protocol != protocol:
        want = "tls/HOST:PORT with --secure" if secure else "tcp/HOST:PORT (tls needs --secure)"
        raise HostError(f"--connect wants {want}, got {connect!r}")
    extra_env = {} if sim.loopback else {"AURO_ZENOH_ALLOW_REMOTE": "1"}
    allow_remote = not sim.loopback
    is_robot = host is not None and host != SIM_HOST
    if is_robot and sim.loopback and sim.port == port:
        raise HostError(f"--port {port}: the sim router already listens there ({sim}); give this robot host's router another")
    mine = list(specs) if host is None else share(specs, entries, robots, host)
    simulator = SIMULATOR
    if is_robot:
        mine.append(watcher_spec())
        simulator = WATCHER
    wait_for = tuple(n for r in robots for n in robot_processes(entries, r)) if host == SIM_HOST else ()
    robot_ports = {r: port if is_robot else port + i for i, r in enumerate(robots, start=1)}
    if host is None:
        taken = [p for p in robot_ports.values() if p > 65535 or not port_free(p)]
        if taken:
            raise HostError(f"--port {port}: the robot routers need ports {port + 1}..{port + len(robots)}, {taken[0]} is taken")
    router_port = port if is_robot else sim.port
    router_host = "127.0.0.1" if is_robot else sim.host
    if secure:
        return _secure_plan(
            mine, entries, robots, host=host, sim=sim, robot_ports=robot_ports, out=out, namespace=namespace,
            secure_dir=secure_dir, simulator=simulator, wait_for=wait_for, extra_env=extra_env, allow_remote=allow_remote,
            router_port=router_port, router_host=router_host,
        )  # fmt: skip
    # Plain tcp: the same tree of routers, no credentials.
    folder = out / HOSTS_DIR
    folder.mkdir(parents=True, exist_ok=True)
    if is_robot:
        router = {"mode": "router", "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]}, "connect": {"endpoints": [str(sim)]}}
        local = f"tcp/127.0.0.1:{port}"
    else:
        router = {"mode": "router", "listen": {"endpoints": [str(sim)]}, "connect": {"endpoints": []}}
        local = str(sim)
    router["scouting"] = {"multicast": {"enabled": False}}
    path = folder / f"router-{host}.json5"
    configs.write_json5(path, router, private=False)
    return Launch(
        specs=mine,
        simulator=simulator,
        port=router_port,
        router_host=router_host,
        router_argv=_router_argv([path]),
        bus_settings=ZenohSettings(connect=(local,), namespace=namespace, allow_remote=allow_remote),
        child_env={s.name: {"AURO_ZENOH_CONNECT": local} for s in mine},
        wait_for=wait_for,
        extra_env=extra_env,
    )


def _secure_plan(
    mine: list[ProcSpec],
    entries: Sequence[Entry],
    robots: Sequence[str],
    *,
    host: str | None,
    sim: Endpoint,
    robot_ports: dict[str, int],
    out: Path,
    namespace: str,
    secure_dir: Path | None,
    simulator: str,
    wait_for: tuple[str, ...],
    extra_env: dict[str, str],
    allow_remote: bool,
    router_port: int,
    router_host: str,
) -> Launch:
    folder = out / SECURE_DIR
    creds = secure_dir.expanduser().resolve() if secure_dir is not None else folder
    topology = configs.Topology(
        robots=tuple(robots),
        cert_dir=creds / "certs",
        namespace=namespace,
        sim_listen=str(sim),
        sim_endpoint=str(sim),
        robot_endpoints={r: f"tls/127.0.0.1:{p}" for r, p in robot_ports.items()},
        sim_services=tuple(e.name for e in entries if not e.per_robot),
        robot_services=tuple(e.name for e in entries if e.per_robot),
        host_viewers=True,
    )
    if secure_dir is None:
        if host is not None and host != SIM_HOST:
            raise HostError(f"--host {host} --secure needs --secure-dir: the sim host's OUT/{SECURE_DIR} (its credentials)")
        passwords = make_credentials(topology, folder, sim)
    else:
        passwords = load_credentials(creds, robots, sim)
    written = configs.write_deployment(topology, folder, passwords)
    if host is None:
        routers = list(topology.routers)
    elif host == SIM_HOST:
        routers = [configs.SIM_ROUTER]
    else:
        routers = [configs.robot_router(host)]
    viewer = configs.VIEWER if host is None or host == SIM_HOST else configs.host_viewer(host)

    def env_for(identity: str) -> dict[str, str]:
        return {
            "AURO_ZENOH_CONFIG": str(written.clients[identity]),
            "AURO_ZENOH_CONNECT": topology.endpoint_of(topology.router_of(identity)),
        }

    # A process without an identity of its own (the bagger, the watcher) only watches: the viewer's.
    child_env = {s.name: env_for(s.name if s.name in written.clients else viewer) for s in mine}
    return Launch(
        specs=mine,
        simulator=simulator,
        port=router_port,
        router_host=router_host,
        router_argv=_router_argv([written.routers[r] for r in routers]),
        bus_settings=ZenohSettings(
            connect=(topology.endpoint_of(topology.router_of(viewer)),),
            config_file=written.clients[viewer],
            namespace=namespace,
            allow_remote=allow_remote,
        ),
        child_env=child_env,
        wait_for=wait_for,
        extra_env=extra_env,
        secure_dir=creds,
    )


def make_credentials(topology: configs.Topology, folder: Path, sim: Endpoint) -> dict[str, str]:
    """Throwaway passwords and certificates for every identity; credentials.json written last."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / CREDENTIALS).unlink(missing_ok=True)
    passwords = configs.make_passwords(topology.client_identities + topology.link_identities)
    hosts = DEFAULT_HOSTS if sim.host in DEFAULT_HOSTS else (*DEFAULT_HOSTS, sim.host)
    make_certs(topology.cert_dir, servers=topology.routers, clients=topology.client_identities, hosts=hosts)
    configs.write_passwords(folder / "passwords.txt", passwords)
    info = {"robots": list(topology.robots), "sim_endpoint": str(sim), "namespace": topology.namespace}
    tmp = folder / f".{CREDENTIALS}.tmp"
    tmp.write_text(json.dumps(info, indent=2) + "\n")
    tmp.replace(folder / CREDENTIALS)
    return passwords


def load_credentials(creds: Path, robots: Sequence[str], sim: Endpoint) -> dict[str, str]:
    """The passwords of credentials made by another host's launch, checked against this one."""
    marker = creds / CREDENTIALS
    if not marker.is_file():
        raise HostError(f"--secure-dir {creds}: no {CREDENTIALS} (copy the sim host's OUT/{SECURE_DIR} here)")
    info = json.loads(marker.read_text())
    if list(robots) != info.get("robots"):
        raise HostError(f"--secure-dir {creds}: made for robots {info.get('robots')}, not {list(robots)}")
    if str(sim) != info.get("sim_endpoint"):
        raise HostError(f"--connect {sim}: the credentials in {creds} are for a sim router at {info.get('sim_endpoint')}")
    try:
        return configs.read_passwords(creds / "passwords.txt")
    except (OSError, configs.TopologyError) as exc:
        raise HostError(f"--secure-dir {creds}: {exc}") from exc


# --- the robot host's stand-in for the simulator -------------------------------------------


async def watch(settings: ZenohSettings, sim_services: Sequence[str] = ()) -> int:
    """Wait for the sim host's simulator to come and go (0); 1 if the sim host vanished first."""
    simulator = keys.alive(SIMULATOR)
    async with Bus.open(settings) as bus:
        alive = bus.alive(keys.ALL_ALIVE)
        seen_sim_host = False

        def sim_host(tokens: set[str]) -> set[str]:
            return {t for t in tokens if keys.relative(t).removeprefix("alive/") in sim_services}

        gone = False

        def started(tokens: set[str]) -> bool:
            nonlocal seen_sim_host, gone
            if sim_host(tokens):
                seen_sim_host = True
            elif seen_sim_host:
                gone = True
            return simulator in tokens or gone

        await alive.wait_for(started)
        if gone and simulator not in alive.tokens:
            log.error("the sim host's processes went away before its simulator started")
            return 1
        log.info("the sim host's simulator is up; waiting for the mission to end")
        await alive.wait_for(lambda tokens: simulator not in tokens)
        log.info("the sim host's simulator is gone: the mission is over")
        return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m deploy.hosts", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    sub = parser.add_subparsers(dest="command", required=True)
    w = sub.add_parser("watch", help="exit once the sim host's simulator has come and gone")
    w.add_argument("--sim-service", action="append", default=[], help="a sim-host process name (default: the Procfile's)")
    add_zenoh_args(w)
    args = parser.parse_args(argv)
    setup_logging(WATCHER)
    names = tuple(args.sim_service) or configs.procfile_services()[0]
    try:
        settings = settings_from_args(args, os.environ)
    except ValueError as exc:
        parser.error(str(exc))
    try:
        return asyncio.run(watch(settings, names))
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
