"""A zenoh router that runs one config file as written: TLS, authentication and access control.

Unlike `python -m deploy.router`, which always listens on tcp/127.0.0.1:PORT, this takes its
listen and connect endpoints from the file, so a router can listen on `tls/...` and link to the
sim host's router. The endpoints still pass `bus_schema.zconfig`'s loopback check (lifted by
AURO_ZENOH_ALLOW_REMOTE=1 on a real multi-host deployment) and multicast scouting is forced off.

    python -m deploy.secure.router --zenoh-config /tmp/auro-secure/router-sim.json5

`--zenoh-config` repeated runs several routers in one process (`auro up --secure` runs the sim
router and every robot router of a one-machine deployment this way), each its own session.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
from pathlib import Path

import zenoh

from bus_schema.runtime import setup_logging
from bus_schema.zconfig import ConfigError, ZenohSettings, build_config
from deploy.router import CLOSE_TIMEOUT, serve


def _endpoints(config: zenoh.Config, key: str) -> tuple[str, ...]:
    value = json.loads(config.get_json(key))
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise ConfigError(f"{key} must be a list of endpoints, got {value!r}")
    return tuple(value)


def settings_for(config_file: Path, allow_remote: bool = False) -> ZenohSettings:
    """Router settings holding the file's own endpoints, so that they are checked, not replaced."""
    if not config_file.is_file():
        raise ConfigError(f"zenoh config file {config_file} does not exist")
    try:
        config = zenoh.Config.from_file(str(config_file))
    except zenoh.ZError as exc:
        raise ConfigError(f"{config_file}: {exc}") from exc
    listen = _endpoints(config, "listen/endpoints")
    if not listen:
        raise ConfigError(f"{config_file} lists no listen/endpoints")
    return ZenohSettings(
        mode="router",
        connect=_endpoints(config, "connect/endpoints"),
        listen=listen,
        config_file=config_file,
        allow_remote=allow_remote,
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m deploy.secure.router", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--zenoh-config", type=Path, action="append", required=True, help="a router's JSON5 config (repeat for several)"
    )
    args = parser.parse_args(argv)
    log = setup_logging("router")
    configs: list[tuple[zenoh.Config, str]] = []
    for path in args.zenoh_config:
        try:
            settings = settings_for(path, os.environ.get("AURO_ZENOH_ALLOW_REMOTE", "") == "1")
            where = f"{', '.join(settings.listen)}, linked to {', '.join(settings.connect) or 'nothing'}"
            configs.append((build_config(settings), where))
        except ConfigError as exc:
            parser.error(f"--zenoh-config {path}: {exc}")
    if len(configs) == 1:
        return serve(*configs[0], log)
    return serve_many(configs, log)


def serve_many(configs: list[tuple[zenoh.Config, str]], log: logging.Logger) -> int:
    """Run one router session per config until SIGINT / SIGTERM (as deploy.router.serve does)."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    sessions: list[zenoh.Session] = []
    for config, where in configs:
        try:
            sessions.append(zenoh.open(config))
        except zenoh.ZError as exc:
            log.error("cannot start the router on %s: %s", where, exc)
            return 2  # the process ends: the sessions already open go with it
        log.info("router listening on %s", where)
    while not stop.wait(0.2):
        pass
    closers = [threading.Thread(target=s.close, name="close", daemon=True) for s in sessions]
    for closer in closers:
        closer.start()
    for closer in closers:
        closer.join(CLOSE_TIMEOUT)
    if any(closer.is_alive() for closer in closers):
        log.warning("a session did not close within %.0f s; exiting anyway", CLOSE_TIMEOUT)
        logging.shutdown()
        os._exit(0)
    log.info("routers stopped")
    return 0

if __name__ == "__main__":
    sys.exit(main())
