"""zconfig: multicast scouting is always off, endpoints stay on loopback, flags beat env."""

from __future__ import annotations

import argparse
import asyncio
import json
from pathlib import Path

import pytest
import zenoh

from bus_schema import keys
from bus_schema.bus import Bus
from bus_schema.messages import Clock
from bus_schema.zconfig import (
    DEFAULT_ROUTER,
    ConfigError,
    ZenohSettings,
    add_zenoh_args,
    build_config,
    router_settings,
    settings_from_args,
)

ZENOH_DIR = Path(__file__).resolve().parent.parent / "deploy" / "zenoh"


def parse(argv: list[str], env: dict[str, str]) -> ZenohSettings:
    parser = argparse.ArgumentParser()
    add_zenoh_args(parser)
    return settings_from_args(parser.parse_args(argv), env)


def get(config: object, key: str) -> object:
    return json.loads(config.get_json(key))  # type: ignore[attr-defined]


class TestScouting:
    @pytest.mark.parametrize("settings", [ZenohSettings(), router_settings(7447), ZenohSettings(mode="peer")])
    def test_multicast_scouting_is_off_in_every_mode(self, settings: ZenohSettings) -> None:
        """build_config turns multicast scouting off for client, router and peer."""
        assert get(build_config(settings), "scouting/multicast/enabled") is False

    def test_a_config_file_cannot_turn_multicast_back_on(self, tmp_path: Path) -> None:
        """Even a file enabling multicast scouting ends up with it off."""
        path = tmp_path / "z.json5"
        path.write_text('{ scouting: { multicast: { enabled: true } } }')
        assert get(build_config(ZenohSettings(config_file=path)), "scouting/multicast/enabled") is False


class TestLoopback:
    def test_defaults_connect_to_the_loopback_router(self) -> None:
        """With no flags and no env, a client connects to tcp/127.0.0.1:7447 and listens nowhere."""
        config = build_config(parse([], {}))
        assert get(config, "mode") == "client"
        assert get(config, "connect/endpoints") == [DEFAULT_ROUTER]
        assert get(config, "listen/endpoints") == []

    @pytest.mark.parametrize("endpoint", ["tcp/10.0.0.5:7447", "tcp/0.0.0.0:7447", "udp/192.168.1.2:7447", "tcp/a.com:7447"])
    def test_remote_endpoints_are_refused(self, endpoint: str) -> None:
        """An endpoint off loopback is refused with a message naming it."""
        with pytest.raises(ConfigError, match="not on loopback"):
            ZenohSettings(connect=(endpoint,))
        with pytest.raises(ConfigError, match="not on loopback"):
            ZenohSettings(listen=(endpoint,))

    def test_remote_endpoints_need_explicit_permission(self) -> None:
        """AURO_ZENOH_ALLOW_REMOTE=1 allows a multi-host endpoint."""
        env = {"AURO_ZENOH_CONNECT": "tcp/10.0.0.5:7447", "AURO_ZENOH_ALLOW_REMOTE": "1"}
        assert parse([], env).connect == ("tcp/10.0.0.5:7447",)
        with pytest.raises(ConfigError):
            parse([], {"AURO_ZENOH_CONNECT": "tcp/10.0.0.5:7447"})

    def test_router_listens_on_loopback(self) -> None:
        """The router's config listens on 127.0.0.1 at the given port."""
        assert get(build_config(router_settings(7555)), "listen/endpoints") == ["tcp/127.0.0.1:7555"]


class TestFlagsAndEnv:
    def test_env_overrides_defaults(self) -> None:
        """AURO_ZENOH_CONNECT and AURO_NAMESPACE replace the defaults."""
        s = parse([], {"AURO_ZENOH_CONNECT": "tcp/127.0.0.1:9000", "AURO_NAMESPACE": "ns1"})
        assert s.connect == ("tcp/127.0.0.1:9000",)
        assert s.namespace == "ns1"

    def test_flags_override_env(self) -> None:
        """--connect and --namespace win over the environment."""
        env = {"AURO_ZENOH_CONNECT": "tcp/127.0.0.1:9000", "AURO_NAMESPACE": "ns1", "AURO_ZENOH_MODE": "peer"}
        s = parse(["--connect", "tcp/127.0.0.1:9001,tcp/127.0.0.1:9002", "--namespace", "ns2", "--mode", "client"], env)
        assert s.connect == ("tcp/127.0.0.1:9001", "tcp/127.0.0.1:9002")
        assert s.namespace == "ns2"
        assert s.mode == "client"

    def test_missing_config_file_is_refused(self, tmp_path: Path) -> None:
        """A --zenoh-config that does not exist is refused."""
        with pytest.raises(ConfigError, match="does not exist"):
            parse(["--zenoh-config", str(tmp_path / "nope.json5")], {})

    @pytest.mark.parametrize("namespace", ["a/b", "*", "", "a b"])
    def test_namespace_must_be_one_chunk(self, namespace: str) -> None:
        """A namespace with separators or wildcards is refused."""
        with pytest.raises(ConfigError, match="namespace"):
            ZenohSettings(namespace=namespace)

    def test_unknown_mode_is_refused(self) -> None:
        """Only client, peer and router are modes."""
        with pytest.raises(ConfigError, match="mode"):
            ZenohSettings(mode="broker")


class TestDeployConfigFiles:
    @pytest.mark.parametrize("name", ["router.json5", "client.json5"])
    def test_shipped_files_keep_scouting_off_and_loopback(self, name: str) -> None:
        """deploy/zenoh files parse, disable multicast and name only loopback endpoints."""
        config = zenoh.Config.from_file(str(ZENOH_DIR / name))
        assert get(config, "scouting/multicast/enabled") is False
        endpoints = get(config, "listen/endpoints") if name == "router.json5" else get(config, "connect/endpoints")
        assert endpoints == ["tcp/127.0.0.1:7447"]

    async def test_client_file_opens_a_working_session(self, router_port: int, namespace: str, bus: Bus) -> None:
        """A session built from client.json5 (connect pointed at the test router) exchanges messages."""
        settings = ZenohSettings(config_file=ZENOH_DIR / "client.json5", namespace=namespace).with_port(router_port)
        sub = bus.latest(keys.CLOCK, Clock)
        async with Bus.open(settings) as other:
            async with asyncio.timeout(10):
                while sub.value is None:
                    other.publish(keys.CLOCK, Clock(stamp=1.5))
                    try:
                        await sub.next(0.2)
                    except TimeoutError:
                        continue
        assert sub.value is not None and sub.value.stamp == 1.5
