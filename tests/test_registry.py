"""The bus registry: every key of `bus_schema.keys` is in it with a message type, QoS derives from
it, the README's bus table is generated from it, and `bus_schema` imports nothing of ours above it."""

from __future__ import annotations

import ast
import inspect
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh
from pydantic import BaseModel, TypeAdapter, ValidationError

from bus_schema import keys, registry
from bus_schema.bus import Bus
from bus_schema.messages import EStop, Message, RobotId, Twist
from bus_schema.registry import Kind

ROOT = Path(__file__).resolve().parent.parent
_NOT_KEYS = {"DEFAULT_NAMESPACE"}
_NOT_BUILDERS = {"absolute", "relative", "must_arrive", "tick_output"}


def _constants() -> dict[str, str]:
    return {
        name: value
        for name, value in vars(keys).items()
        if name.isupper() and isinstance(value, str) and name not in _NOT_KEYS and not name.startswith("ALL")
    }


def _patterns() -> dict[str, str]:
    return {name: value for name, value in vars(keys).items() if name.startswith("ALL") and isinstance(value, str)}


def _builders() -> dict[str, Callable[[str], str]]:
    return {
        name: fn
        for name, fn in vars(keys).items()
        if inspect.isfunction(fn) and fn.__module__ == keys.__name__ and not name.startswith("_") and name not in _NOT_BUILDERS
    }


class TestCoverage:
    def test_keys_module_is_introspected(self) -> None:
        """The introspection finds the keys it must (so the coverage tests below are not vacuous)."""
        assert {"CLOCK", "ITEM_LOG", "WORLD_ITEMS", "SIM_ITEM_LOG_HISTORY"} <= set(_constants())
        assert {"cmd_vel", "fleet_state", "nav_goal", "pace", "alive"} <= set(_builders())

    @pytest.mark.parametrize("name", sorted(_constants()))
    def test_every_key_constant_has_an_entry(self, name: str) -> None:
        """Each key constant of bus_schema.keys is a registry key."""
        entry = registry.lookup(_constants()[name])
        assert entry is not None, f"keys.{name} = {_constants()[name]!r} has no entry in bus_schema.registry"
        assert entry.key == _constants()[name]

    @pytest.mark.parametrize("name", sorted(_builders()))
    def test_every_key_builder_has_an_entry(self, name: str) -> None:
        """Each key builder's keys fall under one registry entry."""
        built = _builders()[name]("robot1")
        assert registry.lookup(built) is not None, f"keys.{name}('robot1') = {built!r} has no entry in bus_schema.registry"

    @pytest.mark.parametrize("name", sorted(_patterns()))
    def test_every_subscription_pattern_matches_entries(self, name: str) -> None:
        """A subscription pattern of bus_schema.keys matches at least one registry entry."""
        assert registry.matching(_patterns()[name]), f"keys.{name} matches no registry entry"

    @pytest.mark.parametrize("entry", [e for e in registry.ENTRIES if e.kind is not Kind.TOKEN], ids=lambda e: e.key)
    def test_every_topic_and_queryable_has_a_message_type(self, entry: registry.Entry) -> None:
        """Topics carry a bus Message; queryables name a request and a reply Message."""
        assert entry.message is not None and issubclass(entry.message, Message), entry.key
        if entry.kind is Kind.QUERYABLE:
            assert entry.reply is not None and issubclass(entry.reply, Message), entry.key
        else:
            assert entry.reply is None
        assert entry.description and entry.publishers and entry.readers

    def test_tokens_carry_no_message(self) -> None:
        """Liveliness tokens have no payload type."""
        assert all(e.message is None for e in registry.ENTRIES if e.kind is Kind.TOKEN)

    def test_each_key_appears_once_and_is_a_valid_key_expression(self) -> None:
        """Keys are unique, and each pattern is a zenoh key expression."""
        assert len({e.key for e in registry.ENTRIES}) == len(registry.ENTRIES)
        for entry in registry.ENTRIES:
            zenoh.KeyExpr(keys.absolute(entry.pattern))

    def test_robot_placeholder_is_a_robot_id(self) -> None:
        """`{robot}` matches exactly the ids `messages.RobotId` accepts."""
        adapter = TypeAdapter(RobotId)
        for name in ("robot1", "robot12", "robot0", "robot", "sim", "robot123", "Robot1"):
            try:
                adapter.validate_python(name)
                valid = True
            except ValidationError:
                valid = False
            assert (registry.lookup(f"{name}/odom") is not None) == valid, name

    def test_fixed_keys_win_over_templates(self) -> None:
        """`world/items` is the world model's, not a robot named `world`."""
        entry = registry.lookup(keys.WORLD_ITEMS)
        assert entry is not None and entry.key == keys.WORLD_ITEMS and not entry.per_robot
        robot = registry.lookup(keys.items("robot2"))
        assert robot is not None and robot.key == "{robot}/items" and robot.per_robot


class TestDelivery:
    MUST_ARRIVE = frozenset({
        "clock", "pace/{participant}", "estop", "sim/estop", "item_holders", "item_log", "sim/mission",
        "{robot}/state", "{robot}/nav/status", "{robot}/fleet/state",
    })  # fmt: skip

    def test_must_arrive_keys_are_todays(self) -> None:
        """The registry keeps the must-arrive set that the suffix rule gave."""
        assert {e.key for e in registry.topics() if e.must_arrive} == self.MUST_ARRIVE

    def test_must_arrive_follows_the_registry_not_the_name(self) -> None:
        """keys.must_arrive is the registry's delivery; an unregistered key ending in `state` does not block."""
        assert keys.must_arrive(keys.nav_status("robot3"))
        assert keys.must_arrive(keys.pace("nav_planner-robot2"))
        assert not keys.must_arrive(keys.odom("robot1"))
        assert not keys.must_arrive("robot1/other_state")
        assert not keys.must_arrive("sim/state")

    def test_tick_outputs(self) -> None:
        """Keys and patterns published at paced loops' ticks are the nav planner's, world model's and fleet's."""
        assert {e.key for e in registry.ENTRIES if e.tick_output} == {
            "{robot}/nav/feedback", "{robot}/nav/status", "{robot}/nav/plan", "world/items", "world/coverage",
            "{robot}/fleet/state",
        }  # fmt: skip
        assert keys.tick_output(keys.ALL_FLEET_STATES) and keys.tick_output(keys.ALL_PLANS)
        assert keys.tick_output(keys.WORLD_COVERAGE)
        assert not keys.tick_output(keys.ALL_POSES) and not keys.tick_output(keys.ITEM_HOLDERS)
        assert not keys.tick_output(keys.SIM_TRUTH)

    async def test_publishers_take_their_congestion_control_from_the_registry(self, bus: Bus) -> None:
        """On a real session, a must-arrive key's publisher blocks and a stream's drops."""
        bus.publish(keys.ESTOP, EStop(engaged=False, source="test"))
        bus.publish(keys.cmd_vel("robot1"), Twist(stamp=0.0, linear_x=0.0, angular_z=0.0))
        assert bus._publishers[keys.ESTOP].congestion_control == zenoh.CongestionControl.BLOCK
        assert bus._publishers[keys.cmd_vel("robot1")].congestion_control == zenoh.CongestionControl.DROP


class TestDerived:
    def test_readme_bus_table_is_the_registrys(self) -> None:
        """The README's bus table is exactly `registry.markdown_table()` (regenerate: python -m bus_schema.registry)."""
        text = (ROOT / "README.md").read_text(encoding="utf-8")
        start = text.index("| key (under `auro/`) |")
        end = text.index("<!-- end of bus table -->", start)
        assert text[start:end].strip() == registry.markdown_table()

    def test_table_lists_every_entry(self) -> None:
        """One row per entry, fleet keys included."""
        table = registry.markdown_table()
        for key in ("world/items", "world/coverage", "{robot}/fleet/state"):
            assert f"| `{key}` |" in table
        assert len(table.splitlines()) == len(registry.ENTRIES) + 2

    def test_instances_expand_robots_and_participants(self) -> None:
        """Per-robot keys expand per robot; pace keys per paced participant; tokens of any process not at all."""
        robots = ["robot1", "robot2"]
        assert registry.instances(registry.BY_KEY["{robot}/odom"], robots) == ["robot1/odom", "robot2/odom"]
        pace = registry.instances(registry.BY_KEY["pace/{participant}"], robots)
        assert "pace/controller-robot2" in pace and "pace/world_model" in pace and "pace/pose-robot1" in pace
        assert registry.instances(registry.BY_KEY["alive/{process}"], robots) == []
        params = registry.instances(registry.BY_KEY["{process}/param/get"], robots)  # each process that serves it
        assert params == [
            "controller-robot1/param/get", "nav_planner-robot1/param/get", "pose-robot1/param/get",
            "controller-robot2/param/get", "nav_planner-robot2/param/get", "pose-robot2/param/get", "random_goal/param/get",
            "world_model/param/get",
        ]  # fmt: skip


def _imports(path: Path) -> set[str]:
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module.split(".")[0])
    return found


def test_bus_schema_imports_nothing_of_ours_above_it() -> None:
    """bus_schema (the registry included) never imports simulator, services or deploy."""
    for path in sorted((ROOT / "bus_schema").glob("*.py")):
        assert not _imports(path) & {"simulator", "services", "deploy", "benchmarks"}, path.name


def test_message_types_are_models() -> None:
    """Every message type in the registry is a frozen pydantic model."""
    for entry in registry.ENTRIES:
        for t in (entry.message, entry.reply):
            if t is not None:
                assert issubclass(t, BaseModel) and t.model_config.get("frozen"), t
