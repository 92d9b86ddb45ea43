"""A service with bad credentials fails clearly: started against the real secure router (TLS,
mutual TLS, user / password) with a wrong password or a certificate of another CA, it logs that
the router refuses the session and why to look, and exits 2; with its genuine file it joins; with
no router at all it says it waits, keeps waiting and stops cleanly on SIGTERM.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from conftest import ROOT, free_port, stop_group, wait_port
from test_security_bus import port_of, start_secure_router

from bus_schema.runtime import EXIT_REFUSED
from deploy.secure.certs import make_certs
from deploy.secure.configs import SIM_ROUTER, Topology, Written, write_deployment

SERVICE = "item_assessment"  # a sim-host service that needs nothing but the bus
BOUND = 60.0  # [s] wall: a hang detector, far above the ~3 s a refusal takes on a loaded machine


@pytest.fixture(scope="module")
def secure(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Topology, Written, Path]]:
    out = tmp_path_factory.mktemp("credentials")
    sim = f"tls/127.0.0.1:{free_port()}"
    topology = Topology(
        robots=("robot1",), cert_dir=out / "certs", namespace=f"cred{uuid.uuid4().hex[:8]}", sim_listen=sim,
        sim_endpoint=sim, robot_endpoints={"robot1": f"tls/127.0.0.1:{free_port()}"},
    )  # fmt: skip
    make_certs(topology.cert_dir, servers=topology.routers, clients=topology.client_identities)
    written = write_deployment(topology, out)
    router = start_secure_router(written.routers[SIM_ROUTER])
    try:
        wait_port(port_of(sim), timeout=60)
        yield topology, written, out
    finally:
        stop_group(router)


def start(config: Path, endpoint: str, namespace: str, log: Path) -> subprocess.Popen[bytes]:
    env = dict(os.environ, AURO_ZENOH_CONFIG=str(config), AURO_ZENOH_CONNECT=endpoint, AURO_NAMESPACE=namespace,
               PYTHONUNBUFFERED="1")  # fmt: skip
    with log.open("wb") as out:  # the child has its own copy of the descriptor
        return subprocess.Popen([sys.executable, "-m", f"services.{SERVICE}"], cwd=ROOT, env=env, stdout=out, stderr=out,
                                start_new_session=True)  # fmt: skip


def wait_line(proc: subprocess.Popen[bytes], log: Path, text: str, timeout: float = BOUND) -> str:
    """Poll `log` until it holds `text` (or the process exits); returns the log."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        content = log.read_text(errors="replace")
        if text in content or proc.poll() is not None:
            return content
        time.sleep(0.1)
    return log.read_text(errors="replace")


class TestBadCredentials:
    def run_refused(self, secure: tuple[Topology, Written, Path], config: Path, tmp_path: Path) -> str:
        topology, _, _ = secure
        log = tmp_path / "service.log"
        proc = start(config, topology.sim_endpoint, topology.namespace, log)
        try:
            code = proc.wait(BOUND)
        finally:
            stop_group(proc)
        text = log.read_text(errors="replace")
        assert code == EXIT_REFUSED, text
        assert "refuses the session" in text and topology.sim_endpoint in text and str(config) in text, text
        assert "transport/auth/usrpwd" in text and "transport/link/tls" in text
        return text

    def test_the_genuine_file_joins(self, secure: tuple[Topology, Written, Path], tmp_path: Path) -> None:
        """Control: the unchanged client file reaches the router and serves, then stops with 0."""
        topology, written, _ = secure
        log = tmp_path / "service.log"
        proc = start(written.clients[SERVICE], topology.sim_endpoint, topology.namespace, log)
        try:
            text = wait_line(proc, log, "serving svc/item_assessment")
            assert "serving svc/item_assessment" in text, text
        finally:
            assert stop_group(proc) == 0
        assert "refuses" not in log.read_text(errors="replace")

    def test_a_wrong_password_exits_2_saying_why(self, secure: tuple[Topology, Written, Path], tmp_path: Path) -> None:
        """The right user with a wrong password: logged as refused, exit 2."""
        _, written, _ = secure
        genuine = written.clients[SERVICE].read_text()
        password = next(line.split(":", 1)[1] for line in written.passwords.read_text().splitlines()
                        if line.startswith(f"{SERVICE}:"))  # fmt: skip
        assert password in genuine
        bad = tmp_path / "wrong-password.json5"
        bad.write_text(genuine.replace(password, "not-the-password"))
        self.run_refused(secure, bad, tmp_path)

    def test_a_certificate_of_another_ca_exits_2_saying_why(
        self, secure: tuple[Topology, Written, Path], tmp_path: Path
    ) -> None:
        """The right password with a certificate named like the service but signed by another CA."""
        topology, written, _ = secure
        forged = make_certs(tmp_path / "forged", servers=(), clients=(SERVICE,)).pair(SERVICE)
        cert, key = topology.cert(SERVICE)
        genuine = written.clients[SERVICE].read_text()
        assert str(cert) in genuine and str(key) in genuine
        bad = tmp_path / "foreign-cert.json5"
        bad.write_text(genuine.replace(str(cert), str(forged.certificate)).replace(str(key), str(forged.private_key)))
        self.run_refused(secure, bad, tmp_path)

    def test_without_a_router_it_waits_and_stops_cleanly(
        self, secure: tuple[Topology, Written, Path], tmp_path: Path
    ) -> None:
        """No router listens: not a refusal. It says it waits, and SIGTERM ends it with 0."""
        topology, written, _ = secure
        nowhere = f"tls/127.0.0.1:{free_port()}"
        log = tmp_path / "service.log"
        proc = start(written.clients[SERVICE], nowhere, topology.namespace, log)
        try:
            text = wait_line(proc, log, "waiting for one")
            assert f"no router listens at {nowhere} yet; waiting for one" in text, text
            assert proc.poll() is None, text
            os.killpg(proc.pid, signal.SIGTERM)
            assert proc.wait(BOUND) == 0
        finally:
            stop_group(proc)
        assert "refuses" not in log.read_text(errors="replace")
