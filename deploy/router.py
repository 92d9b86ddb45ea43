"""The zenoh router process: router mode on tcp/127.0.0.1:7447 (port overridable), no scouting."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
from pathlib import Path

import zenoh

from bus_schema.runtime import setup_logging
from bus_schema.zconfig import DEFAULT_PORT, ConfigError, build_config, router_settings

CLOSE_TIMEOUT = 5.0  # [s] wall


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="auro-router", description=__doc__)
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help="TCP port on 127.0.0.1 (default %(default)s)")
    parser.add_argument("--zenoh-config", type=Path, help="JSON5 config with what differs from the defaults (TLS, auth, ACL)")
    args = parser.parse_args(argv)
    log = setup_logging("router")
    if not 1 <= args.port <= 65535:
        parser.error(f"--port must be 1..65535, got {args.port}")
    try:
        config = build_config(router_settings(args.port, args.zenoh_config))
    except ConfigError as exc:
        parser.error(str(exc))
    return serve(config, f"tcp/127.0.0.1:{args.port}", log)


def serve(config: zenoh.Config, where: str, log: logging.Logger) -> int:
    """Run a router session for `config` until SIGINT / SIGTERM; returns the exit code.

    Shared by this router and deploy.secure.router (which starts from a config file).
    """
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        session = zenoh.open(config)
    except zenoh.ZError as exc:
        log.error("cannot start the router on %s: %s", where, exc)
        return 2
    log.info("router listening on %s", where)
    # Poll: a signal delivered to one of zenoh's threads would not wake a bare wait().
    while not stop.wait(0.2):
        pass
    # Closing waits on the links' peers; bounded so that a stuck peer cannot keep the router up.
    closer = threading.Thread(target=session.close, name="close", daemon=True)
    closer.start()
    closer.join(CLOSE_TIMEOUT)
    if closer.is_alive():
        log.warning("session did not close within %.0f s; exiting anyway", CLOSE_TIMEOUT)
        logging.shutdown()
        os._exit(0)
    log.info("router stopped")
    return 0

if __name__ == "__main__":
    sys.exit(main())
