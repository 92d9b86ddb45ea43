"""A zenoh router that runs one config file as written: TLS, authentication and access control.

Unlike `python -m deploy.router`, which always listens on tcp/127.0.0.1:PORT, this takes its
listen and connect endpoints from the file, so a router can listen on `tls/...` and link to the
sim host's router. The endpoints still pass `bus_schema.zconfig`'s loopback check (lifted by
AURO_ZENOH_ALLOW_REMOTE=1 on a real multi-host deployment) and multicast scouting is forced off.

    python -m deploy.secure.router --zenoh-config /tmp/auro-secure/router-sim.json5
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import zenoh

from bus_schema.runtime import setup_logging
from bus_schema.zconfig import ConfigError, ZenohSettings, build_config
from deploy.router import serve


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
    parser.add_argument("--zenoh-config", type=Path, required=True, help="the router's JSON5 config")
    args = parser.parse_args(argv)
    log = setup_logging("router")
    try:
        settings = settings_for(args.zenoh_config, os.environ.get("AURO_ZENOH_ALLOW_REMOTE", "") == "1")
        config = build_config(settings)
    except ConfigError as exc:
        parser.error(str(exc))
    where = f"{', '.join(settings.listen)}, linked to {', '.join(settings.connect) or 'nothing'}"
    return serve(config, where, log)

if __name__ == "__main__":
    sys.exit(main())
