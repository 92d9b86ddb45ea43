"""The process runner and `auro up` on fake services: restarts with counts, the simulator's exit
ending the mission, exit status, summary.json, and no process left behind in any ending."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from conftest import ROOT, free_port

from bus_schema import runtime
from deploy import procfile
from deploy.progress import MissionMonitor
from deploy.runner import Child, Runner, RunnerConfig, RunnerError, RunResult, port_listening

# A fake service / simulator built on bus_schema.runtime. Every start leaves `{name}.{pid}` in
# --pid-dir so tests can check that no process outlives the run.
FAKE = textwrap.dedent(
    """
    import argparse, asyncio, os, signal, subprocess, sys
    from pathlib import Path
    from bus_schema import keys, runtime
    from bus_schema.messages import Clock, ItemLog
    from bus_schema.zconfig import add_zenoh_args, settings_from_args

    p = argparse.ArgumentParser()
    p.add_argument("role", choices=["service", "sim"])
    p.add_argument("--name", required=True)
    p.add_argument("--pid-dir", type=Path, required=True)
    p.add_argument("--duration", type=float, default=2.0)
    p.add_argument("--code", type=int, default=0)
    p.add_argument("--finish-file", type=Path)
    p.add_argument("--ignore-term", action="store_true")
    p.add_argument("--spawn-sleeper", action="store_true")
    p.add_argument("--hang-on-stop", action="store_true")
    add_zenoh_args(p)
    a = p.parse_args()
    runtime.setup_logging(a.name)
    a.pid_dir.mkdir(parents=True, exist_ok=True)
    (a.pid_dir / f"{a.name}.{os.getpid()}").touch()

    async def service(bus, stop):
        if a.spawn_sleeper:
            sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(300)"])
            (a.pid_dir / f"{a.name}-sleeper.{sleeper.pid}").touch()
        if a.ignore_term:
            asyncio.get_running_loop().remove_signal_handler(signal.SIGTERM)
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
            await asyncio.Event().wait()
        if a.hang_on_stop:
            (a.pid_dir / f"{a.name}-serving.{os.getpid()}").touch()
        await stop.wait()
        if a.hang_on_stop:  # a shutdown stuck in a blocking call, holding the loop
            import time
            time.sleep(600)

    async def sim(bus, stop):
        t = 0.0
        while t < a.duration - 1e-9 and not (a.finish_file and a.finish_file.exists()):
            t = round(t + 0.1, 3)
            bus.publish(keys.CLOCK, Clock(stamp=t))
            if round(t * 10) % 10 == 0:
                n = round(t)
                bus.publish(keys.ITEM_LOG, ItemLog(
                    stamp=t, red_count=n, green_count=1, blue_count=0, total_count=n + 1,
                    red_value=5 * n, green_value=10, blue_value=0, total_value=5 * n + 10))
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.1)
        if a.code:
            os._exit(a.code)

    sys.exit(runtime.run(settings_from_args(a), a.name, service if a.role == "service" else sim))
    """
)

PARAMS = {
    "robots": "2", "seed": "0", "duration": "2", "speed": "max", "camera": "fast", "strategy": "seed",
    "out": "out", "obstacles_flag": "", "sim_extra": "",
}  # fmt: skip


class Fleet:
    """Paths of one test's fake fleet."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.fake = root / "fake.py"
        self.fake.write_text(FAKE)
        self.pids = root / "pids"
        self.out = root / "out"
        self.finish = root / "finish"

    def service(self, name: str, *flags: str) -> str:
        return f"{name}: python {self.fake} service --name {name} --pid-dir {self.pids} {' '.join(flags)}"

    def sim(self, *flags: str) -> str:
        fake = f"python {self.fake} sim --name simulator --pid-dir {self.pids}"
        return f"simulator: {fake} --duration {{duration}} {' '.join(flags)}"

    def procfile(self, *lines: str) -> Path:
        path = self.root / "Procfile"
        path.write_text("\n".join(lines) + "\n")
        return path

    def specs(self, *lines: str, robots: int = 2, **params: str) -> list[procfile.ProcSpec]:
        entries = procfile.parse("\n".join(lines))
        return procfile.expand(entries, {**PARAMS, **params}, [f"robot{i}" for i in range(1, robots + 1)])

    def started(self, name: str) -> list[int]:
        """Pids of every start of `name` (from the pid files)."""
        if not self.pids.is_dir():
            return []
        return [int(p.suffix[1:]) for p in self.pids.iterdir() if p.stem == name]

    def all_pids(self) -> list[int]:
        return [int(p.suffix[1:]) for p in self.pids.iterdir()] if self.pids.is_dir() else []


@pytest.fixture
def fleet(tmp_path: Path) -> Fleet:
    return Fleet(tmp_path)


def pid_alive(pid: int) -> bool:
    """Whether `pid` is a live (not zombie) process, without psutil."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def processes_mentioning(*needles: str) -> list[int]:
    """Live pids whose command line contains any of `needles` (scans /proc)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if any(n in cmdline for n in needles) and pid_alive(int(entry.name)):
            found.append(int(entry.name))
    return found


def runner_pids(runner: Runner) -> list[int]:
    return [pid for child in runner.children for pid in child.pids]


async def until(predicate: Callable[[], bool], timeout: float = 30.0) -> None:
    async with asyncio.timeout(timeout):
        while not predicate():  # noqa: ASYNC110 - process state has no event to wait on
            await asyncio.sleep(0.05)


def config(fleet: Fleet, **overrides: object) -> RunnerConfig:
    values: dict[str, object] = {"port": free_port(), "out": fleet.out, "namespace": "runnertest", "ready_timeout": 30.0}
    values.update(overrides)
    return RunnerConfig(**values)  # type: ignore[arg-type]


def assert_nothing_left(fleet: Fleet, runner: Runner | None = None) -> None:
    pids = fleet.all_pids() + (runner_pids(runner) if runner else [])
    assert pids, "the test started no process"
    assert [pid for pid in pids if pid_alive(pid)] == []


class TestBackoff:
    def test_delay_doubles_to_the_cap_and_resets_after_a_stable_run(self, tmp_path: Path) -> None:
        """Restart delays go 0.2, 0.4, 0.8, 1.6, 2.0, 2.0 s, and start over after a stable run."""
        runner = Runner(
            [procfile.ProcSpec("simulator", ("true",))], RunnerConfig(port=1, out=tmp_path, stable_after=10.0)
        )
        child = Child(procfile.ProcSpec("svc", ("true",)), "service", started_at=time.monotonic())
        assert [runner._backoff(child) for _ in range(6)] == [0.2, 0.4, 0.8, 1.6, 2.0, 2.0]
        child.started_at = time.monotonic() - 11.0
        assert runner._backoff(child) == 0.2


class TestRunner:
    async def test_mission_runs_to_its_end(self, fleet: Fleet) -> None:
        """Services, then the simulator; its exit 0 completes the run, logs per process, nothing left."""
        monitor = MissionMonitor(duration=2.0)
        specs = fleet.specs(fleet.service("svc-{robot}"), fleet.service("solo"), fleet.sim())
        runner = Runner(specs, config(fleet), on_bus=monitor.attach)
        result = await runner.run()
        assert (result.exit_code, result.reason) == (0, "completed")
        assert result.restarts == {"router": 0, "svc-robot1": 0, "svc-robot2": 0, "solo": 0, "simulator": 0}
        assert result.sim_returncode == 0
        assert monitor.sim_time == 2.0
        assert monitor.score == 20
        assert monitor.items()["RED"] == {"count": 2, "value": 10}
        for name in ("router", "svc-robot1", "svc-robot2", "solo", "simulator"):
            assert (fleet.out / "logs" / f"{name}.log").is_file()
        assert "start #1" in (fleet.out / "logs" / "solo.log").read_text()
        assert_nothing_left(fleet, runner)

    async def test_killed_service_is_restarted_and_counted(self, fleet: Fleet) -> None:
        """A SIGKILLed service comes back, its restart is counted, and the mission still completes."""
        specs = fleet.specs(fleet.service("solo"), fleet.sim("--finish-file", str(fleet.finish)), duration="100000")
        runner = Runner(specs, config(fleet))
        task = asyncio.create_task(runner.run())
        await until(lambda: runner.simulator.starts == 1)
        solo = runner.services[0]
        assert solo.proc is not None
        os.killpg(solo.proc.pid, signal.SIGKILL)
        await until(lambda: len(fleet.started("solo")) == 2)
        assert solo.restarts == 1
        fleet.finish.touch()
        result = await asyncio.wait_for(task, 30)
        assert (result.exit_code, result.reason) == (0, "completed")
        assert result.restarts == {"router": 0, "solo": 1, "simulator": 0}
        assert solo.exit_codes[0] == -signal.SIGKILL
        assert (fleet.out / "logs" / "solo.log").read_text().count("--- auro runner") == 2
        assert_nothing_left(fleet, runner)

    async def test_dead_router_is_restarted_and_the_bus_recovers(self, fleet: Fleet) -> None:
        """After the router dies it is restarted, and sim time flows to the runner again."""
        monitor = MissionMonitor(duration=1e5)
        specs = fleet.specs(fleet.service("solo"), fleet.sim("--finish-file", str(fleet.finish)), duration="100000")
        cfg = config(fleet)
        runner = Runner(specs, cfg, on_bus=monitor.attach)
        task = asyncio.create_task(runner.run())
        await until(lambda: monitor.sim_time > 0.5)
        assert runner.router.proc is not None
        os.killpg(runner.router.proc.pid, signal.SIGKILL)
        await until(lambda: runner.router.restarts == 1 and port_listening(cfg.port))
        resumed_from = monitor.sim_time
        await until(lambda: monitor.sim_time > resumed_from + 1.0)
        fleet.finish.touch()
        result = await asyncio.wait_for(task, 30)
        assert (result.exit_code, result.reason) == (0, "completed")
        assert result.restarts["router"] == 1
        assert_nothing_left(fleet, runner)

    async def test_failed_simulator_fails_the_mission_and_is_not_restarted(self, fleet: Fleet) -> None:
        """A simulator exiting non-zero ends the run with exit 1 and reason simulator_failed."""
        runner = Runner(fleet.specs(fleet.service("solo"), fleet.sim("--code", "3")), config(fleet))
        result = await runner.run()
        assert (result.exit_code, result.reason, result.sim_returncode) == (1, "simulator_failed", 3)
        assert "code 3" in result.detail
        assert runner.simulator.starts == 1
        assert result.restarts["simulator"] == 0
        assert_nothing_left(fleet, runner)

    async def test_service_that_never_comes_up_fails_the_start(self, fleet: Fleet) -> None:
        """A service without its liveliness token stops the run before the simulator starts, naming it."""
        mute = f"mute: python -c 'import time; time.sleep(300)' {fleet.root}"
        runner = Runner(fleet.specs(fleet.service("solo"), mute, fleet.sim()), config(fleet, ready_timeout=2.0))
        result = await runner.run()
        assert (result.exit_code, result.reason) == (1, "startup_failed")
        assert "not up after 2 s: mute" in result.detail
        assert runner.simulator.starts == 0
        assert_nothing_left(fleet, runner)

    async def test_stubborn_service_and_grandchildren_are_killed(self, fleet: Fleet) -> None:
        """A service ignoring SIGTERM is SIGKILLed after the grace period; a child it spawned goes too."""
        specs = fleet.specs(fleet.service("stubborn", "--ignore-term"), fleet.service("parent", "--spawn-sleeper"), fleet.sim())
        runner = Runner(specs, config(fleet, grace=1.0))
        result = await runner.run()
        assert result.reason == "completed"
        assert fleet.started("parent-sleeper"), "the sleeper grandchild never started"
        assert runner.services[0].exit_codes == [-signal.SIGKILL]
        assert_nothing_left(fleet, runner)

    async def test_stop_request_interrupts_the_mission(self, fleet: Fleet) -> None:
        """request_stop() (what SIGINT / SIGTERM call) stops everything with a non-zero exit."""
        specs = fleet.specs(fleet.service("solo"), fleet.sim(), duration="100000")
        runner = Runner(specs, config(fleet))
        task = asyncio.create_task(runner.run())
        await until(lambda: runner.simulator.starts == 1)
        runner.request_stop("interrupted", "test")
        result = await asyncio.wait_for(task, 30)
        assert (result.exit_code, result.reason) == (1, "interrupted")
        assert_nothing_left(fleet, runner)

    async def test_occupied_port_fails_before_starting_anything(self, fleet: Fleet) -> None:
        """A taken router port is reported and no process is started."""
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            s.listen()
            runner = Runner(fleet.specs(fleet.sim()), config(fleet, port=s.getsockname()[1]))
            result: RunResult = await runner.run()
        assert result.reason == "startup_failed"
        assert "in use" in result.detail
        assert runner_pids(runner) == []

    def test_refuses_a_run_without_simulator_or_with_a_router_entry(self, fleet: Fleet) -> None:
        """The simulator entry is required and the router is the runner's own."""
        with pytest.raises(RunnerError, match="no 'simulator' entry"):
            Runner(fleet.specs(fleet.service("solo")), config(fleet))
        with pytest.raises(RunnerError, match="started by the runner"):
            Runner(fleet.specs(fleet.service("router"), fleet.sim()), config(fleet))


def auro_up(fleet: Fleet, procfile_path: Path, port: int, *args: str) -> list[str]:
    return [sys.executable, "-m", "deploy.cli", "up", "--procfile", str(procfile_path), "--port", str(port),
            "--out", str(fleet.out), *args]  # fmt: skip


def run(argv: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=120, check=False)


class TestAuroUp:
    def test_writes_summary_and_clears_the_previous_run(self, fleet: Fleet) -> None:
        """`auro up` exits 0, writes summary.json from the bus, and removes the last run's outputs."""
        fleet.out.mkdir()
        for stale in ("log.csv", "recording.rrd", "summary.json"):
            (fleet.out / stale).write_text("old run")
        (fleet.out / "logs").mkdir()
        (fleet.out / "logs" / "gone-service.log").write_text("old run")
        (fleet.out / "notes.txt").write_text("not ours")
        path = fleet.procfile(fleet.service("svc-{robot}"), fleet.service("solo"), fleet.sim())
        port = free_port()
        done = run(auro_up(fleet, path, port, "--robots", "2", "--duration", "3", "--seed", "5"))
        assert done.returncode == 0, done.stderr
        summary = json.loads((fleet.out / "summary.json").read_text())
        assert summary["robots"] == 2 and summary["seed"] == 5 and summary["duration"] == 3.0
        assert summary["sim_seconds"] == 3.0
        assert summary["wall_seconds"] > 0 and summary["real_time_factor"] > 0
        assert summary["score"] == 25
        assert summary["items"] == {"RED": {"count": 3, "value": 15}, "GREEN": {"count": 1, "value": 10},
                                    "BLUE": {"count": 0, "value": 0}}  # fmt: skip
        assert summary["restarts"] == {"router": 0, "svc-robot1": 0, "svc-robot2": 0, "solo": 0, "simulator": 0}
        assert (summary["exit_reason"], summary["strategy"], summary["camera"]) == ("completed", "fleet", "fast")
        assert "score 25" in done.stdout
        assert str(fleet.out / "summary.json") in done.stdout and str(fleet.out / "log.csv") in done.stdout
        assert not (fleet.out / "log.csv").exists() and not (fleet.out / "recording.rrd").exists()
        assert not (fleet.out / "logs" / "gone-service.log").exists()
        assert (fleet.out / "logs" / "simulator.log").is_file()
        assert (fleet.out / "notes.txt").read_text() == "not ours"
        assert processes_mentioning(str(fleet.root), f"--port {port}") == []

    def test_failed_simulator_gives_a_non_zero_exit(self, fleet: Fleet) -> None:
        """The exit status is non-zero when the mission did not run to its end."""
        path = fleet.procfile(fleet.service("solo"), fleet.sim("--code", "4"))
        done = run(auro_up(fleet, path, free_port(), "--duration", "1"))
        assert done.returncode == 1
        assert json.loads((fleet.out / "summary.json").read_text())["exit_reason"] == "simulator_failed"

    def test_missing_module_is_named_and_the_rest_runs(self, fleet: Fleet) -> None:
        """A Procfile entry whose module does not exist is reported and skipped."""
        path = fleet.procfile(fleet.service("solo"), "ghost: python -m services.no_such_service", fleet.sim())
        done = run(auro_up(fleet, path, free_port(), "--duration", "1"))
        assert done.returncode == 0, done.stderr
        assert "running without ghost: module services.no_such_service cannot be found" in done.stderr
        assert json.loads((fleet.out / "summary.json").read_text())["missing_processes"] == ["ghost"]

    @pytest.mark.parametrize(
        ("sig", "code", "reason"), [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")]
    )
    def test_signal_to_the_runner_stops_everything(self, fleet: Fleet, sig: signal.Signals, code: int, reason: str) -> None:
        """Ctrl-C or SIGTERM to `auro up` stops every process, exits 128+signal, still writes the summary."""
        path = fleet.procfile(fleet.service("solo"), fleet.sim())
        port = free_port()
        proc = subprocess.Popen(
            auro_up(fleet, path, port, "--duration", "100000"),
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        )  # fmt: skip
        try:
            wait_for(lambda: bool(fleet.started("simulator")), 60)
            os.kill(proc.pid, sig)
            assert proc.wait(30) == code
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        assert json.loads((fleet.out / "summary.json").read_text())["exit_reason"] == reason
        assert processes_mentioning(str(fleet.root), f"--port {port}") == []

    @pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux only")
    def test_killed_runner_takes_its_children_along(self, fleet: Fleet) -> None:
        """Even SIGKILL of `auro up` (no cleanup possible) leaves no child behind."""
        path = fleet.procfile(fleet.service("solo"), fleet.sim())
        port = free_port()
        proc = subprocess.Popen(
            auro_up(fleet, path, port, "--duration", "100000"),
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        )  # fmt: skip
        wait_for(lambda: bool(fleet.started("simulator")), 60)
        assert processes_mentioning(str(fleet.root), f"--port {port}")
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        try:
            wait_for(lambda: processes_mentioning(str(fleet.root), f"--port {port}") == [], 20)
        except TimeoutError:
            raise AssertionError(describe(processes_mentioning(str(fleet.root), f"--port {port}"), fleet)) from None

    def test_a_stop_stuck_in_shutdown_still_ends_the_process(self, fleet: Fleet, router_port: int) -> None:
        """A service whose shutdown blocks (its loop held in a blocking call) leaves by itself
        STOP_DEADLINE after SIGTERM, with EXIT_OVERDUE, saying why: nobody else is left to kill
        it when its runner died."""
        proc = subprocess.Popen(
            [sys.executable, str(fleet.fake), "service", "--name", "hung", "--pid-dir", str(fleet.pids),
             "--hang-on-stop", "--connect", f"tcp/127.0.0.1:{router_port}"],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
        )  # fmt: skip
        try:
            wait_for(lambda: bool(fleet.started("hung-serving")), 60)  # the session is open: the stop reaches the shutdown
            os.kill(proc.pid, signal.SIGTERM)
            code = proc.wait(runtime.STOP_DEADLINE + 30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
            if proc.stderr:
                proc.stderr.close()
        assert code == runtime.EXIT_OVERDUE, err
        assert f"did not stop within {runtime.STOP_DEADLINE:g} s" in err


def describe(pids: list[int], fleet: Fleet) -> str:
    """What is left of a run, for a failure message: each process's state, where it waits, its
    command line, and the tail of every log of the run."""
    lines = []
    for pid in pids:
        proc = Path(f"/proc/{pid}")
        try:
            status = dict(line.split(":", 1) for line in (proc / "status").read_text().splitlines() if ":" in line)
            wchan = (proc / "wchan").read_text()
            cmdline = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            threads = len(list((proc / "task").iterdir()))
        except OSError as exc:
            lines.append(f"pid {pid}: {exc}")
            continue
        lines.append(f"pid {pid} state {status.get('State', '?').strip()} ppid {status.get('PPid', '?').strip()} "
                     f"sigpnd {status.get('ShdPnd', '?').strip()} sigblk {status.get('SigBlk', '?').strip()} "
                     f"sigign {status.get('SigIgn', '?').strip()} threads {threads} wchan {wchan}: {cmdline}")  # fmt: skip
    for log_path in sorted((fleet.out / "logs").glob("*.log")) if (fleet.out / "logs").is_dir() else []:
        tail = log_path.read_text(errors="replace").splitlines()[-8:]
        lines.append(f"--- {log_path.name}\n" + "\n".join(tail))
    return "processes left after the runner's SIGKILL:\n" + "\n".join(lines)


def wait_for(predicate: Callable[[], bool], timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError(f"condition not met within {timeout} s")
        time.sleep(0.05)
