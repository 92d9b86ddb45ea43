"""Procfile parsing and expansion: `name: command` lines with `{placeholder}` fields.

An entry whose name holds `{robot}` is a template expanded once per robot; `python` at the
head of a command becomes the runner's own interpreter, so services run in the same venv.
"""

from __future__ import annotations

import importlib.util
import re
import shlex
import string
import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

DEFAULT_PROCFILE = Path(__file__).resolve().parent / "Procfile"

PLACEHOLDERS = frozenset(
    {"robot", "robots", "seed", "duration", "speed", "camera", "strategy", "out", "obstacles_flag", "sim_extra"}
)
_NAME = re.compile(r"^[A-Za-z0-9_\-{}]+$")
_EXPANDED_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")


class ProcfileError(ValueError):
    """A Procfile line that cannot be used; the message names the file and line."""


@dataclass(frozen=True)
class Entry:
    """One Procfile line before expansion."""

    name: str
    command: str
    line: int

    @property
    def per_robot(self) -> bool:
        return "{robot}" in self.name


@dataclass(frozen=True)
class ProcSpec:
    """One process to run: its name (liveliness token and log file) and its argv."""

    name: str
    argv: tuple[str, ...]

    @property
    def module(self) -> str | None:
        """The module of a `python -m module` command, else None."""
        if len(self.argv) >= 3 and self.argv[0] == sys.executable and self.argv[1] == "-m":
            return self.argv[2]
        return None


def _fields(text: str) -> set[str]:
    return {field for _, field, _, _ in string.Formatter().parse(text) if field is not None}


def parse(text: str, source: str = "Procfile") -> list[Entry]:
    """Parse Procfile text; comments (#) and blank lines are skipped."""
    entries: list[Entry] = []
    seen: set[str] = set()
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        name, sep, command = line.partition(":")
        name, command = name.strip(), command.strip()
        where = f"{source}:{number}"
        if not sep or not name or not command:
            raise ProcfileError(f"{where}: expected `name: command`, got {raw!r}")
        if not _NAME.match(name):
            raise ProcfileError(f"{where}: process name {name!r} may hold only letters, digits, _ - and {{robot}}")
        try:
            used = _fields(name) | _fields(command)
        except ValueError as exc:
            raise ProcfileError(f"{where}: bad placeholder syntax: {exc}") from None
        unknown = used - PLACEHOLDERS
        if unknown:
            raise ProcfileError(f"{where}: unknown placeholder(s) {', '.join(sorted(unknown))}")
        if _fields(name) - {"robot"}:
            raise ProcfileError(f"{where}: a process name may only use the {{robot}} placeholder")
        if "robot" in _fields(command) and "{robot}" not in name:
            raise ProcfileError(f"{where}: {name!r} uses {{robot}} in its command but not in its name")
        if name in seen:
            raise ProcfileError(f"{where}: duplicate process name {name!r}")
        seen.add(name)
        entries.append(Entry(name, command, number))
    if not entries:
        raise ProcfileError(f"{source}: no processes")
    return entries


def load(path: Path) -> list[Entry]:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ProcfileError(f"cannot read Procfile {path}: {exc.strerror}") from None
    return parse(text, str(path))


def expand(entries: Iterable[Entry], params: Mapping[str, str], robots: Sequence[str]) -> list[ProcSpec]:
    """Fill the placeholders (robot-scoped entries once per robot) and split into argv."""
    missing = PLACEHOLDERS - {"robot"} - set(params)
    if missing:
        raise ProcfileError(f"no value for placeholder(s) {', '.join(sorted(missing))}")
    specs: list[ProcSpec] = []
    for entry in entries:
        for robot in robots if entry.per_robot else [None]:
            values = {**params, "robot": robot or ""}
            name = entry.name.format(**values)
            if not _EXPANDED_NAME.match(name):
                raise ProcfileError(f"line {entry.line}: expanded name {name!r} is not a plain key chunk")
            try:
                argv = shlex.split(entry.command.format(**values))
            except ValueError as exc:
                raise ProcfileError(f"line {entry.line}: {exc}") from None
            if argv[0] == "python":
                argv[0] = sys.executable
            specs.append(ProcSpec(name, tuple(argv)))
    return specs


def module_available(module: str) -> bool:
    """Whether `python -m module` can find the module (its parent packages get imported)."""
    try:
        spec = importlib.util.find_spec(module)
        if spec is not None and spec.submodule_search_locations is not None:
            # A package runs through its __main__ module.
            spec = importlib.util.find_spec(f"{module}.__main__")
    except (ImportError, ValueError):
        return False
    return spec is not None


def split_available(specs: Iterable[ProcSpec]) -> tuple[list[ProcSpec], list[ProcSpec]]:
    """(runnable, missing): specs whose `-m` module cannot be found are missing."""
    runnable: list[ProcSpec] = []
    missing: list[ProcSpec] = []
    for spec in specs:
        module = spec.module
        (missing if module is not None and not module_available(module) else runnable).append(spec)
    return runnable, missing
