"""Test certificates for the secure deployment, made with the `openssl` command-line tool.

One private CA signs every certificate: routers get server certificates whose subject
alternative names cover 127.0.0.1 and localhost (rustls checks the name of the host it dials),
and every identity that joins by mutual TLS gets a client certificate whose common name is what
zenoh's `access_control` subjects match in `cert_common_names`. Keys are EC P-256 in PKCS#8,
which rustls reads. These are for tests and trials: generate them into a temporary directory,
never commit them; a real deployment signs with its own CA and real host names.

    python -m deploy.secure.certs --out /tmp/auro-certs --server router-sim --client nav_planner-robot1
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

DEFAULT_HOSTS = ("127.0.0.1", "localhost")
DEFAULT_DAYS = 2  # test material: short-lived on purpose


class CertError(RuntimeError):
    """openssl is missing or refused to make a certificate."""


@dataclass(frozen=True)
class CertPair:
    """A certificate and its private key, both PEM files."""

    certificate: Path
    private_key: Path


@dataclass(frozen=True)
class CertSet:
    """Everything `make_certs` wrote: the CA certificate and one pair per name."""

    ca_certificate: Path
    servers: dict[str, CertPair]
    clients: dict[str, CertPair]

    def pair(self, name: str) -> CertPair:
        """The pair made for `name`, server or client."""
        if name in self.servers:
            return self.servers[name]
        return self.clients[name]


def _openssl() -> str:
    found = shutil.which("openssl")
    if found is None:
        raise CertError("the openssl command is not on PATH")
    return found


def _run(args: Sequence[str], cwd: Path) -> None:
    proc = subprocess.run([_openssl(), *args], cwd=cwd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise CertError(f"openssl {args[0]} failed: {proc.stderr.strip()}")


def _key(path: Path, cwd: Path) -> None:
    _run(["genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out", str(path)], cwd)
    path.chmod(0o600)


def _check_name(name: str) -> None:
    # The name becomes a file name and an X.509 common name: keep it to one plain word.
    if not name or not all(c.isalnum() or c in "-_." for c in name):
        raise CertError(f"certificate name {name!r} must be letters, digits, '-', '_' or '.'")


def _sign(
    out: Path,
    name: str,
    extensions: str,
    ca: CertPair,
    days: int,
) -> CertPair:
    _check_name(name)
    pair = CertPair(out / f"{name}.pem", out / f"{name}-key.pem")
    csr = out / f"{name}.csr"
    ext = out / f"{name}.ext"
    _key(pair.private_key, out)
    _run(["req", "-new", "-key", str(pair.private_key), "-subj", f"/CN={name}/O=auro", "-out", str(csr)], out)
    ext.write_text(extensions)
    sign = [
        "x509", "-req", "-in", str(csr), "-CA", str(ca.certificate), "-CAkey", str(ca.private_key),
        "-CAcreateserial", "-days", str(days), "-sha256", "-extfile", str(ext), "-out", str(pair.certificate),
    ]  # fmt: skip
    _run(sign, out)
    csr.unlink()
    ext.unlink()
    return pair


def _san(hosts: Iterable[str]) -> str:
    entries = []
    for host in hosts:
        is_ip = host.replace(".", "").isdigit() or ":" in host
        entries.append(f"IP:{host}" if is_ip else f"DNS:{host}")
    return ",".join(entries)


def make_certs(
    out: Path,
    servers: Iterable[str] = ("router",),
    clients: Iterable[str] = (),
    hosts: Iterable[str] = DEFAULT_HOSTS,
    days: int = DEFAULT_DAYS,
) -> CertSet:
    """Write a CA and server / client certificates into `out` (created, mode 0700).

    servers: router names; each certificate covers `hosts` and may also act as a TLS client
        (router-to-router links present the same certificate on both sides).
    clients: identities for mutual TLS; the certificate's common name is the identity.
    """
    out.mkdir(parents=True, exist_ok=True)
    out.chmod(0o700)
    ca = CertPair(out / "ca.pem", out / "ca-key.pem")
    _key(ca.private_key, out)
    self_sign = [
        "req", "-x509", "-new", "-key", str(ca.private_key), "-subj", "/CN=auro test CA/O=auro",
        "-days", str(days), "-sha256", "-addext", "basicConstraints=critical,CA:TRUE",
        "-addext", "keyUsage=critical,keyCertSign,cRLSign", "-out", str(ca.certificate),
    ]  # fmt: skip
    _run(self_sign, out)
    server_ext = (
        "basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\n"
        f"extendedKeyUsage=serverAuth,clientAuth\nsubjectAltName={_san(hosts)}\n"
    )
    client_ext = "basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=clientAuth\n"
    made_servers = {name: _sign(out, name, server_ext, ca, days) for name in servers}
    made_clients = {name: _sign(out, name, client_ext, ca, days) for name in clients}
    (out / "ca.srl").unlink(missing_ok=True)
    return CertSet(ca.certificate, made_servers, made_clients)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m deploy.secure.certs", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, required=True, help="directory to write into (created, mode 0700)")
    parser.add_argument("--server", action="append", default=[], help="router certificate name (repeatable)")
    parser.add_argument("--client", action="append", default=[], help="client identity for mutual TLS (repeatable)")
    parser.add_argument("--host", action="append", help="name or IP the server certificates cover (default 127.0.0.1, localhost)")
    parser.add_argument("--days", type=int, default=DEFAULT_DAYS, help="validity in days (default %(default)s)")
    args = parser.parse_args(argv)
    if args.days < 1:
        parser.error(f"--days must be at least 1, got {args.days}")
    if not args.server and not args.client:
        parser.error("name at least one --server or --client")
    try:
        made = make_certs(args.out, args.server, args.client, args.host or DEFAULT_HOSTS, args.days)
    except CertError as exc:
        sys.stderr.write(f"{exc}\n")
        return 1
    sys.stdout.write(f"CA {made.ca_certificate}\n")
    for name in (*made.servers, *made.clients):
        pair = made.pair(name)
        sys.stdout.write(f"{name} {pair.certificate} {pair.private_key}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
