"""One helper that turns command-line flags and environment into a zenoh config.

Defaults are loopback: client mode connecting to the router on tcp/127.0.0.1:7447. Multicast
scouting is always turned off, whatever a config file says, and endpoints must be on loopback
unless remote endpoints are explicitly allowed (multi-host deployment).
"""

from __future__ import annotations

import argparse
import json
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from bus_schema.keys import DEFAULT_NAMESPACE

DEFAULT_PORT = 7447
DEFAULT_ROUTER = f"tcp/127.0.0.1:{DEFAULT_PORT}"
MODES = ("client", "peer", "router")
_LOOPBACK = re.compile(r"^(tcp|udp|tls|quic|ws)/(127\.\d+\.\d+\.\d+|localhost|\[::1\]):\d+$")


class ConfigError(ValueError):
    """A zenoh setting that cannot be used."""


@dataclass(frozen=True)
class ZenohSettings:
    mode: str = "client"
    connect: tuple[str, ...] = (DEFAULT_ROUTER,)
    listen: tuple[str, ...] = ()
    config_file: Path | None = None
    namespace: str = DEFAULT_NAMESPACE
    allow_remote: bool = False
    extra: Mapping[str, object] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"zenoh mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if not re.match(r"^[A-Za-z0-9_\-]+$", self.namespace):
            raise ConfigError(f"namespace {self.namespace!r} must be one plain key chunk")
        if not self.allow_remote:
            for endpoint in (*self.connect, *self.listen):
                if not _LOOPBACK.match(endpoint):
                    raise ConfigError(
                        f"endpoint {endpoint!r} is not on loopback (127.0.0.1); "
                        "set AURO_ZENOH_ALLOW_REMOTE=1 for a multi-host deployment"
                    )
        if self.config_file is not None and not self.config_file.is_file():
            raise ConfigError(f"zenoh config file {self.config_file} does not exist")

    def with_port(self, port: int) -> ZenohSettings:
        """The same settings connecting to a router on 127.0.0.1:`port`."""
        return ZenohSettings(
            mode=self.mode,
            connect=(f"tcp/127.0.0.1:{port}",),
            listen=self.listen,
            config_file=self.config_file,
            namespace=self.namespace,
            allow_remote=self.allow_remote,
            extra=self.extra,
        )


def env_namespace(env: Mapping[str, str] | None = None) -> str:
    """The key namespace of the mission this process belongs to (AURO_NAMESPACE, else the default)."""
    return (os.environ if env is None else env).get("AURO_NAMESPACE", DEFAULT_NAMESPACE)


def mission_client(port: int, namespace: str | None = None, connect_timeout: float | None = None) -> ZenohSettings:
    """A tool's client session to the router of a mission on 127.0.0.1:`port`, in `namespace`
    (default: `env_namespace()`). With `connect_timeout` [s] opening fails after that long
    instead of waiting for the router without end, as a service does."""
    extra: dict[str, object] = {}
    if connect_timeout is not None:
        extra = {"connect/timeout_ms": int(connect_timeout * 1000), "connect/exit_on_failure": True}
    return ZenohSettings(
        connect=(f"tcp/127.0.0.1:{port}",), namespace=env_namespace() if namespace is None else namespace, extra=extra
    )


def router_settings(port: int = DEFAULT_PORT, config_file: Path | None = None) -> ZenohSettings:
    return ZenohSettings(mode="router", connect=(), listen=(f"tcp/127.0.0.1:{port}",), config_file=config_file)


def _split(value: str) -> tuple[str, ...]:
    return tuple(v.strip() for v in value.split(",") if v.strip())


def add_zenoh_args(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("zenoh")
    group.add_argument(
        "--connect", help=f"comma-separated endpoints to connect to (default {DEFAULT_ROUTER}; env AURO_ZENOH_CONNECT)"
    )
    group.add_argument("--listen", help="comma-separated endpoints to listen on (env AURO_ZENOH_LISTEN)")
    group.add_argument("--mode", choices=MODES, help="zenoh mode (default client; env AURO_ZENOH_MODE)")
    group.add_argument("--zenoh-config", type=Path, help="zenoh JSON5 config file to start from (env AURO_ZENOH_CONFIG)")
    group.add_argument("--namespace", help=f"key prefix (default {DEFAULT_NAMESPACE}; env AURO_NAMESPACE)")


def settings_from_args(args: argparse.Namespace, env: Mapping[str, str] | None = None) -> ZenohSettings:
    """Flags win over environment, environment over defaults."""
    env = os.environ if env is None else env
    connect = args.connect or env.get("AURO_ZENOH_CONNECT")
    listen = args.listen or env.get("AURO_ZENOH_LISTEN")
    config_file = args.zenoh_config or (Path(env["AURO_ZENOH_CONFIG"]) if env.get("AURO_ZENOH_CONFIG") else None)
    return ZenohSettings(
        mode=args.mode or env.get("AURO_ZENOH_MODE", "client"),
        # A config file's own endpoints win over the loopback default.
        connect=_split(connect) if connect else (() if config_file else (DEFAULT_ROUTER,)),
        listen=_split(listen) if listen else (),
        config_file=config_file,
        namespace=args.namespace or env.get("AURO_NAMESPACE", DEFAULT_NAMESPACE),
        allow_remote=env.get("AURO_ZENOH_ALLOW_REMOTE", "") == "1",
    )


def port(text: str) -> int:
    """A TCP port number, 1..65535 (an argparse type)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a TCP port number, got {text!r}") from None
    if not 1 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"must be 1..65535, got {value}")
    return value


def settings_or_refuse(parser: argparse.ArgumentParser, args: argparse.Namespace) -> ZenohSettings:
    """`settings_from_args` for a command's `parse_args`: a bad zenoh flag or variable is refused
    by `parser` (exit 2, with the message that says which)."""
    try:
        return settings_from_args(args)
    except ValueError as exc:
        parser.error(str(exc))


def build_config(settings: ZenohSettings) -> zenoh.Config:
    """A zenoh.Config for `settings`, multicast scouting forced off."""
    config = zenoh.Config.from_file(str(settings.config_file)) if settings.config_file else zenoh.Config()
    config.insert_json5("mode", json.dumps(settings.mode))
    if settings.connect:
        config.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    if settings.listen:
        config.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
    elif settings.mode != "router":
        config.insert_json5("listen/endpoints", "[]")
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false" if settings.mode == "client" else "true")
    if settings.mode == "client":
        # Keep retrying a router that restarts instead of giving up on the session.
        config.insert_json5("connect/timeout_ms", "-1")
        config.insert_json5("connect/exit_on_failure", "false")
        config.insert_json5("connect/retry", '{"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}')
    for key, value in settings.extra.items():
        config.insert_json5(key, json.dumps(value))
    return config
