"""MCAP bus bags: the writer's records and schemas, reading a crashed file, `auro bag info`, and
the bagger process on a real router (a SIGKILLed bagger loses nothing it had flushed)."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT, stop_group, wait_matching
from mcap.reader import make_reader

from bus_schema import keys
from bus_schema.bus import Bus
from bus_schema.messages import Clock, Odometry, PaceAck, RobotPose
from deploy import bag, bagger
from deploy.cli import main as auro


def _clock(t: float) -> bytes:
    return Clock(stamp=t, speed=0.0).model_dump_json().encode()


def _odom(t: float) -> bytes:
    return Odometry(stamp=t, x=t, y=0.0, yaw=0.0, linear_x=0.1, angular_z=0.0).model_dump_json().encode()


def _write_some(path: Path) -> list[tuple[str, bytes]]:
    rows = [
        (keys.CLOCK, _clock(0.0)),
        (keys.odom("robot1"), _odom(0.0)),
        (keys.pace("pose-robot1"), PaceAck(participant="pose-robot1", awaiting=0.02).model_dump_json().encode()),
        (keys.CLOCK, _clock(0.05)),
        (keys.odom("robot1"), _odom(0.04)),
        ("robot1/odom", b"{not json"),
        ("nobody/knows/this", b'{"stamp": 7.5}'),
    ]
    writer = bag.BagWriter(path)
    for key, payload in rows:
        writer.add(key, payload)
    writer.close()
    return rows


class TestBagFile:
    def test_read_returns_every_sample_in_receive_order_with_its_sim_stamp(self, tmp_path: Path) -> None:
        """Keys and payloads come back in order; the stamp is the payload's, else the newest clock."""
        rows = _write_some(tmp_path / "bus.mcap")
        got = bag.read(tmp_path / "bus.mcap")
        assert got.complete and got.namespace == "auro"
        assert [(s.key, s.payload) for s in got.samples] == rows
        assert [s.stamp for s in got.samples] == [0.0, 0.0, 0.0, 0.05, 0.04, 0.05, 7.5]
        assert [s.seq for s in got.samples] == list(range(len(rows)))

    def test_channels_carry_the_registry_json_schema(self, tmp_path: Path) -> None:
        """Each known key's channel has its model's JSON schema; an unknown key has none; encoding json."""
        _write_some(tmp_path / "bus.mcap")
        with (tmp_path / "bus.mcap").open("rb") as f:
            summary = make_reader(f).get_summary()
        assert summary is not None
        by_topic = {c.topic: c for c in summary.channels.values()}
        assert set(by_topic) == {"auro/clock", "auro/robot1/odom", "auro/pace/pose-robot1", "auro/nobody/knows/this"}
        assert all(c.message_encoding == "json" for c in by_topic.values())
        odom_schema = summary.schemas[by_topic["auro/robot1/odom"].schema_id]
        assert odom_schema.name == "Odometry" and odom_schema.encoding == "jsonschema"
        assert json.loads(odom_schema.data) == Odometry.model_json_schema()
        assert by_topic["auro/nobody/knows/this"].schema_id == 0
        assert summary.statistics is not None and summary.statistics.message_count == 7

    def test_a_file_cut_short_reads_up_to_its_last_whole_chunk(self, tmp_path: Path) -> None:
        """A writer that never closed (a crash) leaves a file readable up to its last flush."""
        path = tmp_path / "bus.mcap"
        writer = bag.BagWriter(path)
        for i in range(20):
            writer.add(keys.odom("robot1"), _odom(i * 0.02))
        writer.flush()
        first = path.stat().st_size
        for i in range(20, 30):
            writer.add(keys.odom("robot1"), _odom(i * 0.02))
        writer.flush()
        writer._file.close()  # the process died: its file is closed without a footer
        data = path.read_bytes()
        path.write_bytes(data[: (first + len(data)) // 2])  # the second chunk loses its tail
        got = bag.read(path)
        assert not got.complete
        assert [s.stamp for s in got.samples] == pytest.approx([i * 0.02 for i in range(20)], abs=1e-9)

    def test_info_prints_keys_counts_rates_and_span(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """`auro bag info` lists every key with type, count and rate, and the clock's sim span."""
        path = tmp_path / "bus.mcap"
        writer = bag.BagWriter(path)
        for i in range(11):
            writer.add(keys.CLOCK, _clock(i * 0.1))
            writer.add(keys.pose("robot1"), RobotPose(stamp=i * 0.1, x=0, y=0, yaw=0).model_dump_json().encode())
        writer.close()
        assert auro(["bag", "info", str(path)]) == 0
        out = capsys.readouterr().out
        assert "sim span:  0.000 .. 1.000 s" in out
        pose_line = next(line for line in out.splitlines() if line.startswith("robot1/pose"))
        assert pose_line.split()[1:4] == ["RobotPose", "11", "10.00"]

    def test_info_refuses_a_missing_or_foreign_file(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """A path that is no file, or no MCAP, exits 2 naming it."""
        with pytest.raises(SystemExit) as exc:
            auro(["bag", "info", str(tmp_path / "nope.mcap")])
        assert exc.value.code == 2 and "nope.mcap" in capsys.readouterr().err
        (tmp_path / "foreign.mcap").write_bytes(b"hello, not a bag")
        with pytest.raises(SystemExit) as exc:
            auro(["bag", "info", str(tmp_path / "foreign.mcap")])
        assert exc.value.code == 2 and "foreign.mcap" in capsys.readouterr().err


def _start_bagger(out: Path, env: dict[str, str]) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "deploy.bagger", "--out", str(out)], cwd=ROOT, env=env, start_new_session=True,
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip


async def _bagged(path: Path, n: int, timeout: float = 10.0) -> bag.Bag:
    """Wait until the file at `path` holds at least `n` samples (the bagger flushes on its own)."""
    def samples() -> bag.Bag | None:
        return bag.read(path) if path.exists() and path.stat().st_size > 0 else None

    async with asyncio.timeout(timeout):
        while True:
            got = await asyncio.to_thread(samples)
            if got is not None and len(got.samples) >= n:
                return got
            await asyncio.sleep(0.1)


class TestBagger:
    async def test_records_every_sample_and_survives_a_kill(self, bus: Bus, proc_env: dict[str, str], tmp_path: Path) -> None:
        """Valid and malformed samples are all recorded; after SIGKILL and a restart the bag holds both runs'."""
        alive = bus.alive(keys.alive(bagger.PROCESS))
        proc = _start_bagger(tmp_path, proc_env)
        try:
            await alive.wait_for(bool, 20)
            for rel in (keys.CLOCK, keys.odom("robot1")):  # the bagger's `**` subscription matches them
                await wait_matching(bus, rel)
            bus.put_raw(keys.CLOCK, _clock(1.0))
            bus.put_raw(keys.odom("robot1"), _odom(0.98))
            bus.put_raw(keys.odom("robot1"), b"\xff garbage")
            first = await _bagged(tmp_path / "bus.mcap", 3)
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
            await alive.wait_for(lambda t: not t, 20)
            proc = _start_bagger(tmp_path, proc_env)
            await alive.wait_for(bool, 20)
            await wait_matching(bus, keys.CLOCK)  # the killed bagger's subscription went with its token
            bus.put_raw(keys.CLOCK, _clock(2.0))
            await _bagged(tmp_path / "bus.mcap", 4)
        finally:
            code = stop_group(proc)
        assert code == 0
        got = bag.read(tmp_path / "bus.mcap")
        assert got.complete and got.namespace == bus.namespace
        assert [(s.key, s.payload) for s in first.samples] == [
            (keys.CLOCK, _clock(1.0)), (keys.odom("robot1"), _odom(0.98)), (keys.odom("robot1"), b"\xff garbage"),
        ]  # fmt: skip
        assert [(s.key, s.payload, s.stamp) for s in got.samples] == [
            *((s.key, s.payload, s.stamp) for s in first.samples), (keys.CLOCK, _clock(2.0), 2.0),
        ]  # fmt: skip
        assert not (tmp_path / "bus.mcap.crashed").exists()
