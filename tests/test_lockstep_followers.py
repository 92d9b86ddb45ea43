"""The lock step's follower lags against its reference: a world that waits for every paced loop
before each step (`python -m simulator --wait-all`) and the default lock step, which waits
for the nav planners and holds only the clock for the other loops, write the same files. Real
`auro up` missions of 3 robots."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT, free_port

from bus_schema import registry
from deploy.procfile import DEFAULT_PROCFILE


def mission(out: Path, procfile: Path) -> str:
    argv = [
        sys.executable, "-m", "deploy.cli", "up", "--robots", "3", "--duration", "20", "--seed", "1", "--lockstep",
        "--out", str(out), "--port", str(free_port()), "--procfile", str(procfile),
    ]  # fmt: skip
    result = subprocess.run(argv, check=False, cwd=ROOT, capture_output=True, text=True, timeout=170)
    assert result.returncode == 0, result.stderr[-3000:]
    return (out / "logs" / "simulator.log").read_text()


@pytest.mark.slow
def test_the_lock_step_writes_what_the_world_waiting_for_every_loop_writes(tmp_path: Path) -> None:
    reference = tmp_path / "Procfile"
    text = DEFAULT_PROCFILE.read_text()
    assert text.count("python -m simulator ") == 1
    reference.write_text(text.replace("python -m simulator ", "python -m simulator --wait-all "))
    waited = mission(tmp_path / "wait-all", reference)
    default = mission(tmp_path / "default", DEFAULT_PROCFILE)
    steps = {name: re.search(r"lock step: (\d+) of (\d+) steps taken while a loop finished its tick", log)
             for name, log in (("wait-all", waited), ("default", default))}  # fmt: skip
    assert all(steps.values()), steps
    # The reference never steps ahead of a loop; the default does, on many steps.
    assert int(steps["wait-all"][1]) == 0, steps["wait-all"][0]  # type: ignore[index]
    assert int(steps["default"][1]) > int(steps["default"][2]) // 20, steps["default"][0]  # type: ignore[index]
    for name in ("log.csv", "truth.jsonl"):
        assert (tmp_path / "wait-all" / name).read_bytes() == (tmp_path / "default" / name).read_bytes(), name


def test_the_loops_that_follow_publish_nothing_the_simulator_reads() -> None:
    """`follows` is a promise: the services that make it (their Clock says follows=True) publish
    no key the simulator reads but their acks, as the bus registry has it."""
    followers = {
        path.parent.name for path in (ROOT / "services").glob("*/service.py") if "follows=True" in path.read_text()
    }
    assert followers == {"controller", "world_model"}
    for entry in registry.topics():
        if "simulator" in entry.readers and entry.key != "pace/{participant}":
            assert not followers & set(entry.publishers), entry.key
