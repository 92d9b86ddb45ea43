"""The scheduling policy of a mission's processes (`auro up --sched`, deploy/sched.py): every
process the mission starts runs under it, and it changes the speed, never what the robots do."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ROOT, free_port, stop_group

from deploy import sched

# /proc/PID/stat's policy field (the 41st; the values of sched.h)
SCHED_OTHER, SCHED_BATCH = 0, 3

pytestmark = pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="Linux scheduling policies only")


def policy_of(pid: int) -> int:
    """The policy of process `pid`'s main thread, from /proc (field 41 of stat)."""
    stat = Path(f"/proc/{pid}/stat").read_text(encoding="ascii")
    return int(stat.rsplit(")", 1)[1].split()[38])


def in_child(code: str) -> str:
    """Run `code` in a fresh interpreter (the policy is a thread's: the test's own stays as it is)."""
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60, check=True)
    return done.stdout.strip()


class TestApply:
    def test_batch_then_normal(self) -> None:
        code = (
            "import os; from deploy import sched\n"
            "print(sched.apply('batch'), sched.current(), os.sched_getscheduler(0) == os.SCHED_BATCH)\n"
            "print(sched.apply('normal'), sched.current(), os.sched_getscheduler(0) == os.SCHED_OTHER)\n"
        )
        assert in_child(code).splitlines() == ["None batch True", "None normal True"]

    def test_a_process_started_afterwards_inherits_it(self) -> None:
        code = (
            "import subprocess, sys; from deploy import sched\n"
            "sched.apply('batch')\n"
            "print(subprocess.run([sys.executable, '-c', 'import os; print(os.sched_getscheduler(0))'],"
            " capture_output=True, text=True).stdout.strip())\n"
        )
        assert in_child(code) == str(os.SCHED_BATCH)

    def test_an_unknown_policy_is_refused(self) -> None:
        with pytest.raises(ValueError, match="must be one of batch, normal, got 'fifo'"):
            sched.apply("fifo")

    def test_up_refuses_an_unknown_policy(self, tmp_path: Path) -> None:
        argv = [sys.executable, "-m", "deploy.cli", "up", "--sched", "idle", "--out", str(tmp_path)]
        done = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=60, check=False)
        assert done.returncode == 2 and "--sched: invalid choice: 'idle'" in done.stderr


def run_mission(out: Path, *flags: str) -> dict[int, int]:
    """`auro up` (1 robot, 8 sim s, lock step) with `flags`; the policy of every process it
    started, read from /proc while they ran (pid -> policy)."""
    argv = [sys.executable, "-m", "deploy.cli", "up", "--robots", "1", "--duration", "8", "--seed", "3", "--lockstep",
            "--out", str(out), "--port", str(free_port()), *flags]  # fmt: skip
    err = out.with_name(out.name + ".stderr")
    with err.open("wb") as stderr:
        proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=stderr, start_new_session=True)
    seen: dict[int, int] = {}
    deadline = time.monotonic() + 240
    try:
        while proc.poll() is None and time.monotonic() < deadline:
            try:
                nodes = json.loads((out / "nodes.json").read_text(encoding="utf-8"))
            except (OSError, ValueError):
                nodes = {"processes": []}
            for node in nodes["processes"]:
                if node["running"] and node["pid"] not in seen:
                    with contextlib.suppress(OSError, IndexError):  # it ended in between
                        seen[node["pid"]] = policy_of(node["pid"])
            time.sleep(0.2)
        assert proc.wait(timeout=max(deadline - time.monotonic(), 1)) == 0, err.read_text(encoding="utf-8")[-2000:]
    finally:
        if proc.poll() is None:
            stop_group(proc)
    return seen


@pytest.mark.slow
class TestMission:
    def test_every_process_runs_under_the_policy_and_the_lock_step_is_the_same(self, tmp_path: Path) -> None:
        """By default every process of a mission (router, services, simulator) is SCHED_BATCH,
        with `--sched normal` none is; both lock-step runs write the same log.csv."""
        logs = []
        for flags, policy, name in (((), SCHED_BATCH, "batch"), (("--sched", "normal"), SCHED_OTHER, "normal")):
            out = tmp_path / name
            seen = run_mission(out, *flags)
            assert len(seen) >= 7, seen  # router, 5 services, simulator at least
            assert set(seen.values()) == {policy}, seen
            assert json.loads((out / "summary.json").read_text(encoding="utf-8"))["sched"] == name
            logs.append((out / "log.csv").read_text(encoding="utf-8"))
        assert logs[0].count("\n") > 10 and logs[0] == logs[1]
