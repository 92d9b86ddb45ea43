"""The process runner behind `auro up`: router, services, then the simulator, supervised.

Order: the zenoh router (`python -m deploy.router --port P`), every service, a wait until every
service's liveliness token `alive/{name}` is up, then the simulator. A service or the router
that exits unexpectedly is restarted with a capped exponential backoff and counted; the
simulator is never restarted: its exit ends the mission (exit 0 means the mission ran to its
end). Every child runs in its own process group and is stopped with SIGTERM, a grace period,
then SIGKILL; on Linux each child also gets SIGTERM should the runner itself die, so nothing is
left behind even when the runner is killed outright.

The runner keeps OUT/nodes.json current (rewritten atomically at every start, exit and restart
of a child, and at the end): the router's port and namespace, and per process its role, pid,
whether it runs, its starts, restarts and exit codes. `auro nodes` reads it for the restarts,
which no process on the bus can know about itself.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import json
import logging
import os
import signal
import socket
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Literal

from bus_schema import keys
from bus_schema.bus import Alive, Bus
from bus_schema.keys import DEFAULT_NAMESPACE
from bus_schema.zconfig import ZenohSettings
from deploy.procfile import ProcSpec

log = logging.getLogger("auro.runner")

Role = Literal["router", "service", "simulator"]

SIMULATOR = "simulator"
ROUTER = "router"
NODES_FILE = "nodes.json"  # in OUT: the runner's view of its processes (see the module doc)
# zenoh's thread pools in every child (its own variable, RON): one receive worker and one app
# worker instead of two each. Every process here is a small one whose samples all end on one
# Python thread, so a second worker only adds wake-ups and context switches; on the 2-core
# machine a 3-robot mission ran 4 to 11 % faster with this (4 interleaved pairs). A value the
# user exported wins.
ZENOH_RUNTIME = "(rx: (worker_threads: 1), app: (worker_threads: 1))"


class RunnerError(Exception):
    """The run cannot start (port taken, no simulator, ...); the message says why."""


def port_free(port: int, host: str = "127.0.0.1") -> bool:
    """Whether a TCP listener could bind `host`:`port` (default 127.0.0.1) right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        # As the router's listener does: TIME_WAIT leftovers of a previous run do not count.
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def port_listening(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.5)
        return s.connect_ex((host, port)) == 0


def _die_with_parent_hook() -> Callable[[], None] | None:
    """A preexec_fn asking Linux to SIGTERM the child when the runner dies (PR_SET_PDEATHSIG).

    Everything it needs is prepared here, before fork, so the child only makes one syscall.
    """
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        prctl = libc.prctl
    except (OSError, AttributeError):
        return None
    parent = os.getpid()
    pr_set_pdeathsig = 1

    def hook() -> None:
        prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0)
        if os.getppid() != parent:  # the runner died between fork and prctl
            os._exit(1)

    return hook


@dataclass(frozen=True)
class RunnerConfig:
    port: int
    out: Path
    namespace: str = DEFAULT_NAMESPACE
    simulator: str = SIMULATOR  # the Procfile entry whose exit ends the mission
    ready_timeout: float = 90.0  # [s] wall, for every service's liveliness token
    router_timeout: float = 15.0  # [s] wall, for the router's port to accept connections
    grace: float = 5.0  # [s] wall between SIGTERM and SIGKILL
    backoff_initial: float = 0.2  # [s] wall before the first restart
    backoff_max: float = 2.0  # [s] wall; restarts never wait longer than this
    stable_after: float = 10.0  # [s] wall up after which a process's backoff starts over
    drain: float = 0.5  # [s] wall after the simulator's exit for the last messages to land
    settle: float = 30.0  # [s] wall after the mission for services still restarting to come up
    router_argv: tuple[str, ...] | None = None  # default: this interpreter's deploy.router
    extra_env: Mapping[str, str] = field(default_factory=dict)
    # Multi-host and secure launches (deploy/hosts.py): the router's address, each process's
    # own zenoh env (identity, endpoint), the runner's own session, and processes of other
    # hosts whose liveliness tokens the simulator also waits for.
    router_host: str = "127.0.0.1"
    child_env: Mapping[str, Mapping[str, str]] = field(default_factory=dict)
    bus_settings: ZenohSettings | None = None
    wait_for: tuple[str, ...] = ()

    @property
    def logs(self) -> Path:
        return self.out / "logs"


@dataclass
class Child:
    """One supervised process and its history."""

    spec: ProcSpec
    role: Role
    proc: asyncio.subprocess.Process | None = None
    starts: int = 0
    restarts: int = 0
    consecutive_failures: int = 0
    started_at: float = 0.0  # time.monotonic() of the current start
    exit_codes: list[int] = field(default_factory=list)
    pids: list[int] = field(default_factory=list)  # of every start, for leak checks
    # One (exited_at, restarted_at) pair of time.monotonic() [s] per restart, so fault tests
    # and `auro chaos` can measure restart latency from the runner's own records.
    restart_times: list[tuple[float, float]] = field(default_factory=list)

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.returncode is None


@dataclass
class RunResult:
    exit_code: int
    reason: str  # completed, simulator_failed, interrupted, startup_failed, error
    detail: str
    restarts: dict[str, int]
    started: float  # time.monotonic() at run start
    ended: float
    sim_started: float | None = None
    sim_ended: float | None = None
    sim_returncode: int | None = None

    @property
    def mission_wall(self) -> float:
        """Wall time from the simulator's start to its exit (or to the end of the run) [s]."""
        if self.sim_started is None:
            return 0.0
        return (self.sim_ended or self.ended) - self.sim_started


class Runner:
    """Runs `specs` (services plus the simulator entry) around one router; see module doc."""

    def __init__(
        self,
        specs: Sequence[ProcSpec],
        config: RunnerConfig,
        on_bus: Callable[[Bus], None] | None = None,
    ) -> None:
        names = [s.name for s in specs]
        if len(set(names)) != len(names):
            raise RunnerError(f"duplicate process names in {names}")
        if config.simulator not in names:
            raise RunnerError(f"no {config.simulator!r} entry: nothing would run the mission")
        if ROUTER in names:
            raise RunnerError(f"{ROUTER!r} is started by the runner itself; remove it from the Procfile")
        self.config = config
        self._on_bus = on_bus
        router_argv = config.router_argv or (sys.executable, "-m", "deploy.router", "--port", str(config.port))
        self.router = Child(ProcSpec(ROUTER, router_argv), "router")
        self.services = [Child(s, "service") for s in specs if s.name != config.simulator]
        self.simulator = next(Child(s, "simulator") for s in specs if s.name == config.simulator)
        self._stop_requested = asyncio.Event()
        self._stop_reason = ("interrupted", "stop requested")
        self._sim_exited = asyncio.Event()
        self._stopping = False
        self._supervisors: list[asyncio.Task[None]] = []
        self._preexec = _die_with_parent_hook()
        self._env = self._child_env()
        self._state = "starting"  # of the run, in nodes.json: starting, running, stopping, stopped

    @property
    def children(self) -> list[Child]:
        return [self.router, *self.services, self.simulator]

    def restarts(self) -> dict[str, int]:
        return {c.name: c.restarts for c in self.children}

    def nodes(self) -> dict[str, Any]:
        """What OUT/nodes.json holds: the run and, per process, its role, pid and history."""
        return {
            "port": self.config.port,
            "namespace": self.config.namespace,
            "runner_pid": os.getpid(),
            "state": self._state,
            "updated": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "processes": [
                {
                    "name": c.name,
                    "role": c.role,
                    "pid": c.proc.pid if c.proc is not None else None,
                    "running": c.running,
                    "starts": c.starts,
                    "restarts": c.restarts,
                    "exit_codes": c.exit_codes[-10:],  # the last ten
                }
                for c in self.children
            ],
        }

    def write_nodes(self) -> None:
        """Rewrite OUT/nodes.json atomically (a reader never sees half a file)."""
        path = self.config.out / NODES_FILE
        tmp = path.with_name(f".{NODES_FILE}.{os.getpid()}.tmp")
        try:
            self.config.out.mkdir(parents=True, exist_ok=True)
            tmp.write_text(json.dumps(self.nodes(), indent=2) + "\n", encoding="utf-8")
            tmp.replace(path)
        except OSError as exc:  # a full disk must not stop the mission
            log.warning("could not write %s: %s", path, exc)

    def request_stop(self, reason: str = "interrupted", detail: str = "stop requested") -> None:
        """Ask the run to stop everything and end (safe from signal handlers on the loop)."""
        if not self._stop_requested.is_set():
            self._stop_reason = (reason, detail)
            self._stop_requested.set()

    def _child_env(self) -> dict[str, str]:
        env = dict(os.environ)
        for stale in ("AURO_ZENOH_LISTEN", "AURO_ZENOH_MODE"):
            env.pop(stale, None)
        env.update(self.config.extra_env)
        env["AURO_ZENOH_CONNECT"] = f"tcp/127.0.0.1:{self.config.port}"
        env["AURO_NAMESPACE"] = self.config.namespace
        env["PYTHONUNBUFFERED"] = "1"
        env.setdefault("ZENOH_RUNTIME", ZENOH_RUNTIME)
        return env

    # --- processes ------------------------------------------------------------------------

    async def _spawn(self, child: Child) -> None:
        self.config.logs.mkdir(parents=True, exist_ok=True)
        log_path = self.config.logs / f"{child.name}.log"
        logfile: IO[bytes]
        with log_path.open("ab") as logfile:
            stamp = time.strftime("%Y-%m-%d %H:%M:%S")
            logfile.write(f"--- auro runner {stamp}: start #{child.starts + 1}: {' '.join(child.spec.argv)}\n".encode())
            logfile.flush()
            child.proc = await asyncio.create_subprocess_exec(
                *child.spec.argv,
                stdin=asyncio.subprocess.DEVNULL,
                stdout=logfile,
                stderr=asyncio.subprocess.STDOUT,
                env=self._env | dict(self.config.child_env.get(child.name, {})),
                start_new_session=True,
                preexec_fn=self._preexec,
            )
        child.starts += 1
        child.pids.append(child.proc.pid)
        child.started_at = time.monotonic()
        log.debug("started %s (pid %d)", child.name, child.proc.pid)
        self.write_nodes()

    @staticmethod
    def _kill_group(child: Child, sig: signal.Signals) -> None:
        if child.proc is None:
            return
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(child.proc.pid, sig)

    def _backoff(self, child: Child) -> float:
        if time.monotonic() - child.started_at >= self.config.stable_after:
            child.consecutive_failures = 0
        delay = min(self.config.backoff_initial * 2.0**child.consecutive_failures, self.config.backoff_max)
        child.consecutive_failures += 1
        return delay

    async def _supervise(self, child: Child) -> None:
        """Wait for `child` to exit; restart it unless it is the simulator or we are stopping."""
        while True:
            assert child.proc is not None
            code = await child.proc.wait()
            exited_at = time.monotonic()
            child.exit_codes.append(code)
            # Whatever the leader left in its group (a stray grandchild) goes with it.
            self._kill_group(child, signal.SIGKILL)
            self.write_nodes()
            if self._stopping:
                return
            if child.role == "simulator":
                self._sim_exited.set()
                return
            delay = self._backoff(child)
            log.warning(
                "%s exited unexpectedly with code %d; restarting in %.1f s (restart #%d, see %s)",
                child.name, code, delay, child.restarts + 1, self.config.logs / f"{child.name}.log",
            )  # fmt: skip
            await asyncio.sleep(delay)
            if self._stopping:
                return
            await self._spawn(child)
            child.restarts += 1
            child.restart_times.append((exited_at, child.started_at))
            self.write_nodes()
            assert child.proc is not None
            log.info("restarted %s (pid %d) %.3f s after it exited", child.name, child.proc.pid, child.started_at - exited_at)

    def _start_supervising(self, child: Child) -> None:
        self._supervisors.append(asyncio.create_task(self._supervise(child), name=f"supervise-{child.name}"))

    async def _stop_children(self, children: Sequence[Child]) -> None:
        """SIGTERM every group, wait up to the grace period, SIGKILL what is left."""
        live = [c for c in children if c.running]
        for child in live:
            log.debug("stopping %s", child.name)
            self._kill_group(child, signal.SIGTERM)
        if live:
            waits = [asyncio.create_task(c.proc.wait()) for c in live if c.proc is not None]
            _, pending = await asyncio.wait(waits, timeout=self.config.grace)
            for task in pending:
                task.cancel()
        for child in live:
            if child.running:
                log.warning("%s ignored SIGTERM for %.1f s; killing it", child.name, self.config.grace)
            self._kill_group(child, signal.SIGKILL)
        for child in live:
            if child.proc is not None:
                await child.proc.wait()

    async def _stop_all(self) -> None:
        self._stopping = True
        self._state = "stopping"
        for task in self._supervisors:
            task.cancel()
        await asyncio.gather(*self._supervisors, return_exceptions=True)
        self._supervisors.clear()
        await self._stop_children([self.simulator, *self.services])
        await self._stop_children([self.router])

    # --- phases ---------------------------------------------------------------------------

    async def _until(self, awaitable: asyncio.Future[Any], timeout: float | None) -> bool:
        """Wait for `awaitable` or a stop request; True when `awaitable` finished first."""
        stopper = asyncio.ensure_future(self._stop_requested.wait())
        try:
            done, _ = await asyncio.wait({awaitable, stopper}, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
        finally:
            stopper.cancel()
        if awaitable in done:
            return True
        awaitable.cancel()
        return False

    async def _start_router(self) -> None:
        host = self.config.router_host
        if not port_free(self.config.port, host):
            raise RunnerError(f"port {self.config.port} on {host} is in use; stop what holds it or pass --port")
        await self._spawn(self.router)
        deadline = time.monotonic() + self.config.router_timeout
        while not await asyncio.to_thread(port_listening, self.config.port, host):
            if not self.router.running:
                raise RunnerError(f"the router exited at start; see {self.config.logs / 'router.log'}")
            if time.monotonic() > deadline:
                raise RunnerError(f"the router did not listen on port {self.config.port} within {self.config.router_timeout:g} s")
            await asyncio.sleep(0.05)
        self._start_supervising(self.router)
        log.info("router up on %s:%d", host, self.config.port)

    async def _wait_ready(self, alive: Alive) -> tuple[bool, str]:
        expected = {keys.alive(name) for name in (*(c.name for c in self.services), *self.config.wait_for)}
        task = asyncio.ensure_future(alive.wait_for(lambda tokens: expected <= tokens))
        if await self._until(task, self.config.ready_timeout):
            with contextlib.suppress(TimeoutError):
                task.result()
            return True, ""
        missing = sorted(keys.relative(k).removeprefix("alive/") for k in expected - alive.tokens)
        return False, f"not up after {self.config.ready_timeout:g} s: {', '.join(missing)}"

    async def _settle(self, alive: Alive) -> None:
        """Wait (bounded) for services restarting when the mission ended: a recorder or logger
        stopped before it is back would never merge its recording or write the rows it missed."""
        expected = {keys.alive(c.name) for c in self.services}
        if expected <= alive.tokens:
            return
        waiting = sorted(keys.relative(k).removeprefix("alive/") for k in expected - alive.tokens)
        log.info("waiting up to %g s for %s to come back before stopping", self.config.settle, ", ".join(waiting))
        task = asyncio.ensure_future(alive.wait_for(lambda tokens: expected <= tokens))
        if await self._until(task, self.config.settle):
            with contextlib.suppress(TimeoutError):
                task.result()
            await asyncio.sleep(self.config.drain)  # let them catch up on what they missed

    async def run(self) -> RunResult:
        """Run the mission; every child is stopped when this returns or raises."""
        started = time.monotonic()
        result = RunResult(1, "error", "", {}, started, started)
        try:
            await self._run(result)
        except RunnerError as exc:
            result.exit_code, result.reason, result.detail = 1, "startup_failed", str(exc)
            log.error("%s", exc)
        except Exception as exc:
            result.exit_code, result.reason, result.detail = 1, "error", f"{type(exc).__name__}: {exc}"
            log.exception("the runner failed")
        finally:
            await self._stop_all()
            result.ended = time.monotonic()
            result.restarts = self.restarts()
            self._state = "stopped"
            self.write_nodes()
        return result

    async def _run(self, result: RunResult) -> None:
        await self._start_router()
        settings = self.config.bus_settings or ZenohSettings(
            connect=(f"tcp/127.0.0.1:{self.config.port}",), namespace=self.config.namespace
        )
        async with Bus.open(settings) as bus:
            alive = bus.alive(keys.ALL_ALIVE)
            if self._on_bus is not None:
                self._on_bus(bus)
            for child in self.services:
                await self._spawn(child)
                self._start_supervising(child)
            log.info("started %d service(s); waiting for their liveliness tokens", len(self.services))
            ready, why = await self._wait_ready(alive)
            if self._stop_requested.is_set():
                result.reason, result.detail = self._stop_reason
                result.exit_code = 1
                return
            if not ready:
                raise RunnerError(f"services did not come up ({why}); see {self.config.logs}")
            await self._spawn(self.simulator)
            self._start_supervising(self.simulator)
            result.sim_started = self.simulator.started_at
            self._state = "running"
            self.write_nodes()
            log.info("all services up; simulator started")
            exited = asyncio.ensure_future(self._sim_exited.wait())
            finished = await self._until(exited, None)
            if not finished:
                result.reason, result.detail = self._stop_reason
                result.exit_code = 1
                return
            result.sim_ended = time.monotonic()
            assert self.simulator.proc is not None
            code = self.simulator.proc.returncode
            result.sim_returncode = code
            await asyncio.sleep(self.config.drain)
            await self._settle(alive)
            if code == 0:
                result.exit_code, result.reason, result.detail = 0, "completed", "the mission ran to its end"
                log.info("simulator finished the mission")
            else:
                result.exit_code, result.reason = 1, "simulator_failed"
                result.detail = f"the simulator exited with code {code}; see {self.config.logs / (self.simulator.name + '.log')}"
                log.error("%s", result.detail)
            # Stop services while the router still carries their goodbyes.
            self._stopping = True
            self._state = "stopping"
            await self._stop_children([self.simulator, *self.services])
