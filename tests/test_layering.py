"""The tree's layering: libraries import no bus, the simulator and the services never import each
other, and nothing that `auro` loads for a subcommand imports `deploy.cli` back (no cycle)."""

from __future__ import annotations

import argparse
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LIBRARIES = ("services/mapping", "services/nav")
BUS_MODULES = {"zenoh", "asyncio", "rerun", "bus_schema.bus", "bus_schema.clock", "bus_schema.runtime"}


def imported(path: Path) -> set[str]:
    """Every absolute module name `path` imports (`from a.b import c` gives a.b and a.b.c)."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found.update(f"{node.module}.{alias.name}" for alias in node.names)
    return found


def under(names: set[str], package: str) -> set[str]:
    """The names that are `package` or lie inside it."""
    return {n for n in names if n == package or n.startswith(package + ".")}


def sources(*parts: str) -> list[Path]:
    paths: list[Path] = []
    for part in parts:
        path = ROOT / part
        paths.extend(sorted(path.rglob("*.py")) if path.is_dir() else [path])
    assert paths, parts
    return paths


class TestLayering:
    @pytest.mark.parametrize("library", LIBRARIES)
    def test_libraries_import_no_bus(self, library: str) -> None:
        """The algorithm libraries import neither zenoh, asyncio, rerun nor the bus."""
        for path in sources(library):
            names = imported(path)
            bus = {n for n in BUS_MODULES if under(names, n)}
            assert not bus, f"{path.relative_to(ROOT)} imports {sorted(bus)}"

    def test_services_never_import_the_simulator(self) -> None:
        """No module under services/ imports simulator."""
        for path in sources("services"):
            assert not under(imported(path), "simulator"), path.relative_to(ROOT)

    def test_simulator_never_imports_services(self) -> None:
        """No module under simulator/ imports services."""
        for path in sources("simulator"):
            assert not under(imported(path), "services"), path.relative_to(ROOT)

    def test_bench_and_chaos_never_import_the_cli(self) -> None:
        """No module under deploy/bench/ nor deploy/chaos.py imports deploy.cli, which imports
        them (their shared helpers live in argtypes, outputs and up_args)."""
        for path in sources("deploy/bench", "deploy/chaos.py"):
            assert not under(imported(path), "deploy.cli"), path.relative_to(ROOT)

    def test_the_up_flags_parse_as_auro_up_does(self) -> None:
        """`auro up`'s parser is up_args' flags: the same flags with the same defaults."""
        from deploy import cli, up_args  # noqa: PLC0415

        alone = argparse.ArgumentParser()
        up_args.add_arguments(alone)
        up = vars(cli.build_parser().parse_args(["up"]))
        assert {k: up[k] for k in vars(alone.parse_args([]))} == vars(alone.parse_args([]))
