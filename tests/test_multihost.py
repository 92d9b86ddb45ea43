"""A secure mission across network namespaces: the sim host and each robot host in a namespace of
its own, joined by veth pairs this test makes, each running `auro up --secure --host H`. The same
seed runs in lock step on loopback (in a namespace of its own too, so nothing else on this machine
is reached); the two must write the same log.csv and truth.jsonl. While the mission runs, a
process with robot1's credentials, inside robot1's namespace, tries to drive robot2 (publish
`robot2/cmd_vel`) and to serve robot2's NavigateToPose goals (`robot2/nav/goal`): neither reaches
the sim host or robot2's host.

Needs root (`ip netns`); without it the test fails with ip's own error. The namespaces and veths
carry a per-run suffix and are deleted in a `finally`.

The probe processes are this file run as a script: `python tests/test_multihost.py send|observe|query`.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from conftest import ROOT, stop_group

ROBOTS = 2
SEED = 5
DURATION = 10.0  # [sim s]
SIM_ADDR = "10.200.1.1"
SIM_ENDPOINT = f"tls/{SIM_ADDR}:7447"
ROBOT_PORT = 7448  # each robot host's own router, on its namespace's loopback
MARKER = b"acl-probe-robot1"
# Controls on keys robot1's controller may send (the ACL grants registry keys only): its FSM state,
# which only the recorder reads, marked so that the observer tells them from the real states, and
# its own param/get, which the real controller serves too.
CONTROL = b"acl-probe-control"
CONTROL_KEY = "auro/robot1/state"
CONTROL_QUERY = "auro/controller-robot1/param/get"
MISSION_TIMEOUT = 240.0  # [s] wall, generous on a loaded 2-core machine
PROBE_TIMEOUT = 120.0  # [s] wall


def ip(*args: str) -> None:
    """Run `ip ARGS`; a failure (no permission, no iproute2) fails the test with ip's message."""
    done = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30, check=False)
    if done.returncode != 0:
        pytest.fail(f"`ip {' '.join(args)}` failed ({done.returncode}): {done.stderr.strip()}")


@pytest.fixture
def namespaces() -> Iterator[dict[str, str]]:
    """sim, robot1, robot2 and loop namespaces; robots reach the sim namespace over veth pairs."""
    tag = uuid.uuid4().hex[:6]
    names = {host: f"auro-{tag}-{host}" for host in ("sim", "robot1", "robot2", "loop")}
    made: list[str] = []
    try:
        for ns in names.values():
            ip("netns", "add", ns)
            made.append(ns)
            ip("-n", ns, "link", "set", "lo", "up")
        for i in range(1, ROBOTS + 1):
            robot_ns = names[f"robot{i}"]
            sim_if, robot_if = f"s{i}{tag}", f"r{i}{tag}"  # created inside the namespaces: never in the root one
            ip("-n", names["sim"], "link", "add", sim_if, "type", "veth", "peer", "name", robot_if, "netns", robot_ns)
            ip("-n", names["sim"], "addr", "add", f"10.200.{i}.1/24", "dev", sim_if)
            ip("-n", robot_ns, "addr", "add", f"10.200.{i}.2/24", "dev", robot_if)
            ip("-n", names["sim"], "link", "set", sim_if, "up")
            ip("-n", robot_ns, "link", "set", robot_if, "up")
            if i != 1:  # the sim router listens on robot1's link address: route to it through this link
                ip("-n", robot_ns, "route", "add", "10.200.1.0/24", "via", f"10.200.{i}.1")
        yield names
    finally:
        for ns in made:  # deleting a namespace deletes the veths in it
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30, check=False)


def in_ns(ns: str, argv: list[str], log: Path, env: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
    with log.open("wb") as sink:
        return subprocess.Popen(
            ["ip", "netns", "exec", ns, *argv], cwd=ROOT, env=env, start_new_session=True, stdout=sink, stderr=subprocess.STDOUT
        )


def auro_up(*extra: str) -> list[str]:
    mission = ["--robots", str(ROBOTS), "--duration", f"{DURATION:g}", "--seed", str(SEED), "--lockstep"]
    return [str(ROOT / ".venv" / "bin" / "auro"), "up", *mission, *extra]


def wait_file(path: Path, timeout: float, procs: list[subprocess.Popen[bytes]]) -> None:
    deadline = time.monotonic() + timeout
    while not path.is_file():
        assert all(p.poll() is None for p in procs), f"a launch ended before {path} appeared"
        assert time.monotonic() < deadline, f"{path} did not appear within {timeout:g} s"
        time.sleep(0.2)


def wait(proc: subprocess.Popen[bytes], timeout: float) -> int:
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        return stop_group(proc)


@pytest.mark.slow
def test_namespace_mission_matches_loopback_and_robot1_cannot_drive_robot2(
    namespaces: dict[str, str], tmp_path: Path
) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("AURO_")} | {"PYTHONUNBUFFERED": "1"}
    outs = {host: tmp_path / host for host in ("sim", "robot1", "robot2", "loop")}
    creds = outs["sim"] / "secure"
    procs: dict[str, subprocess.Popen[bytes]] = {}
    probe_out: dict[str, dict[str, int]] = {}
    try:
        procs["loop"] = in_ns(namespaces["loop"], auro_up("--out", str(outs["loop"])), tmp_path / "loop.log", env)
        procs["sim"] = in_ns(
            namespaces["sim"],
            auro_up("--secure", "--host", "sim", "--connect", SIM_ENDPOINT, "--out", str(outs["sim"])),
            tmp_path / "sim.log",
            env,
        )
        wait_file(creds / "credentials.json", 120, [procs["sim"]])
        for i in range(1, ROBOTS + 1):
            host = f"robot{i}"
            procs[host] = in_ns(
                namespaces[host],
                auro_up("--secure", "--host", host, "--connect", SIM_ENDPOINT, "--port", str(ROBOT_PORT),
                        "--secure-dir", str(creds), "--out", str(outs[host])),
                tmp_path / f"{host}.log",
                env,
            )
        wait_file(outs["robot1"] / "secure" / "client-controller-robot1.json5", 120, [procs["robot1"]])
        wait_file(outs["robot2"] / "secure" / "client-controller-robot2.json5", 120, [procs["robot2"]])
        script = [sys.executable, str(Path(__file__).resolve())]
        sender = in_ns(
            namespaces["robot1"],
            [*script, "send", "--config", str(outs["robot1"] / "secure" / "client-controller-robot1.json5"),
             "--connect", f"tls/127.0.0.1:{ROBOT_PORT}"],
            tmp_path / "probe-send.log",
            env,
        )  # fmt: skip
        procs["probe-send"] = sender
        probes = {
            "observe": in_ns(
                namespaces["sim"],
                [*script, "observe", "--config", str(creds / "client-viewer.json5"), "--connect", SIM_ENDPOINT],
                tmp_path / "probe-observe.log",
                env,
            ),
            "query": in_ns(
                namespaces["robot2"],
                [*script, "query", "--config", str(outs["robot2"] / "secure" / "client-controller-robot2.json5"),
                 "--connect", f"tls/127.0.0.1:{ROBOT_PORT}"],
                tmp_path / "probe-query.log",
                env,
            ),
        }
        procs |= {f"probe-{k}": p for k, p in probes.items()}
        for name, proc in probes.items():
            code = wait(proc, PROBE_TIMEOUT)
            text = (tmp_path / f"probe-{name}.log").read_text(errors="replace")
            assert code == 0, text[-3000:]
            probe_out[name] = json.loads(text.strip().splitlines()[-1])
        stop_group(sender)
        codes = {host: wait(procs[host], MISSION_TIMEOUT) for host in ("loop", "sim", "robot1", "robot2")}
    finally:
        for proc in procs.values():
            stop_group(proc)
    logs = {p.stem: p.read_text(errors="replace")[-3000:] for p in tmp_path.glob("*.log")}
    assert codes == {"loop": 0, "sim": 0, "robot1": 0, "robot2": 0}, (codes, logs)

    # The ACL: robot1's credentials reach the sim host (controls arrive) but never drive robot2.
    observed = probe_out["observe"]
    assert observed["controls"] >= 5, observed
    assert observed["forbidden"] == 0, observed
    queried = probe_out["query"]
    assert queried["control_replies"] >= 1, queried
    assert queried["goal_replies_from_robot1"] == 0, queried
    assert queried["goal_replies"] >= 1, queried  # robot2's own planner answered (BAD_REQUEST)

    # The same mission as on loopback, exactly (lock step across hosts).
    summaries = {h: json.loads((outs[h] / "summary.json").read_text()) for h in ("loop", "sim")}
    assert summaries["sim"]["score"] == summaries["loop"]["score"]
    assert summaries["sim"]["sim_seconds"] >= DURATION - 0.01
    for name in ("log.csv", "truth.jsonl"):
        ours, theirs = (outs["sim"] / name).read_text(), (outs["loop"] / name).read_text()
        assert ours and ours == theirs, f"{name} differs from the loopback run's"
    truth = [json.loads(line) for line in (outs["sim"] / "truth.jsonl").read_text().splitlines()]
    assert len(truth) > 10
    # Both robot hosts stood in for the simulator with their watcher, and nothing restarted.
    for host in ("robot1", "robot2"):
        summary = json.loads((outs[host] / "summary.json").read_text())
        assert summary["exit_reason"] == "completed", summary
        assert not any(summary["restarts"].values()), summary["restarts"]
    assert not any(summaries["sim"]["restarts"].values()), summaries["sim"]["restarts"]


# --- probe processes (run inside the namespaces) ---------------------------------------------------


def _session(args: argparse.Namespace) -> Any:
    import zenoh  # noqa: PLC0415

    from bus_schema.zconfig import ZenohSettings, build_config  # noqa: PLC0415

    settings = ZenohSettings(connect=(args.connect,), config_file=Path(args.config), allow_remote=True)
    return zenoh.open(build_config(settings))


def _send(args: argparse.Namespace) -> int:
    """Robot1's controller's credentials: serve robot2/nav/goal (forbidden) then its own param/get
    (allowed); then over and over publish a control, a forbidden robot2/cmd_vel, a control, until stopped."""
    session = _session(args)
    forbidden_goal = session.declare_queryable("auro/robot2/nav/goal", lambda q: q.reply(q.key_expr, MARKER))
    control_q = session.declare_queryable(CONTROL_QUERY, lambda q: q.reply(q.key_expr, CONTROL))
    twist = json.dumps({"stamp": 0.0, "linear_x": 0.5, "angular_z": 0.0, "probe": MARKER.decode()}).encode()
    deadline = time.monotonic() + PROBE_TIMEOUT
    i = 0
    while time.monotonic() < deadline:
        session.put(CONTROL_KEY, json.dumps({"i": i, "probe": CONTROL.decode()}).encode())
        session.put("auro/robot2/cmd_vel", twist)
        i += 1
        session.put(CONTROL_KEY, json.dumps({"i": i, "probe": CONTROL.decode()}).encode())
        i += 1
        time.sleep(0.2)
    del forbidden_goal, control_q
    return 0


def _observe(args: argparse.Namespace) -> int:
    """The sim host's viewer: count controls and marked robot2/cmd_vel samples; stop after 10 controls."""
    session = _session(args)
    counts = {"controls": 0, "forbidden": 0, "cmd_vel": 0}
    enough = threading.Event()

    def on_control(sample: object) -> None:
        if CONTROL not in sample.payload.to_bytes():  # type: ignore[attr-defined]
            return  # the real controller's state
        counts["controls"] += 1
        if counts["controls"] >= 10:
            enough.set()

    def on_cmd_vel(sample: object) -> None:
        counts["cmd_vel"] += 1
        if MARKER in sample.payload.to_bytes():  # type: ignore[attr-defined]
            counts["forbidden"] += 1

    subs = [session.declare_subscriber(CONTROL_KEY, on_control),
            session.declare_subscriber("auro/robot2/cmd_vel", on_cmd_vel)]  # fmt: skip
    enough.wait(PROBE_TIMEOUT - 10)
    time.sleep(1.0)  # the forbidden samples sent between the last controls would be here by now
    print(json.dumps(counts), flush=True)
    del subs
    return 0


def _query(args: argparse.Namespace) -> int:
    """Robot2's controller: wait for the control queryable, then ask robot2/nav/goal (a bad request)."""
    import zenoh  # noqa: PLC0415

    session = _session(args)
    result = {"control_replies": 0, "goal_replies": 0, "goal_replies_from_robot1": 0}
    deadline = time.monotonic() + PROBE_TIMEOUT - 10
    while not result["control_replies"] and time.monotonic() < deadline:
        for reply in session.get(CONTROL_QUERY, timeout=1.0):
            result["control_replies"] += reply.ok is not None
    # The forbidden queryable was declared before the control one on the same link: were it let
    # through, it would be known here by now. Ask until robot2's own planner (up by now or soon) answers.
    while not result["goal_replies"] and time.monotonic() < deadline:
        for reply in session.get("auro/robot2/nav/goal", payload=b"not a goal", target=zenoh.QueryTarget.ALL, timeout=2.0):
            result["goal_replies"] += 1
            sample = reply.ok if reply.ok is not None else reply.err
            if sample is not None and MARKER in sample.payload.to_bytes():
                result["goal_replies_from_robot1"] += 1
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("mode", choices=("send", "observe", "query"))
    parser.add_argument("--config", required=True)
    parser.add_argument("--connect", required=True)
    parsed = parser.parse_args()
    sys.exit({"send": _send, "observe": _observe, "query": _query}[parsed.mode](parsed))
