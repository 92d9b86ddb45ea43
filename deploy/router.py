"""The zenoh router process: router mode on tcp/127.0.0.1:7447 (port overridable), no scouting."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path

import zenoh

from bus_schema.runtime import setup_logging
from bus_schema.zconfig import DEFAULT_PORT, ConfigError, build_config, router_settings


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
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        session = zenoh.open(config)
    except zenoh.ZError as exc:
        log.error("cannot start the router on port %d: %s", args.port, exc)
        return 2
    log.info("router listening on tcp/127.0.0.1:%d", args.port)
    # Poll: a signal delivered to one of zenoh's threads would not wake a bare wait().
    while not stop.wait(0.2):
        pass
    closer = threading.Thread(target=session.close, daemon=True)
    closer.start()
    closer.join(5.0)  # never hang the shutdown on a stuck link
    logging.getLogger("auro.router").info("router stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
