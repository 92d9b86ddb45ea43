"""`python -m deploy.compose NAME -- MODULE ARGS... [-- MODULE ARGS...]`: several services in one
process, like a ROS 2 component container (Nav2's `use_composition`).

Each `MODULE ARGS...` is a service's own command line without `python -m`: the same module, the
same flags, the same keys and messages. Its `main(argv)` parses and checks its flags as it would
alone, then hands its coroutine to `bus_schema.runtime.run`, which here only collects it. All of
them then run on one event loop over one zenoh session, so a sample from one to another is a
local delivery (no router hop, no socket, no other thread). Each keeps its own Bus and its own
liveliness token `alive/{process}`; the process also holds `alive/NAME` once all have started.
One that fails stops them all, and the runner restarts the process as a whole.

`auro up --compose` groups the Procfile's services this way (see `groups`); one process per
service stays the default.
"""

from __future__ import annotations

import contextlib
import importlib
import sys
from collections.abc import Callable, Sequence

from bus_schema import runtime
from deploy.procfile import ProcSpec

# The groups `auro up --compose` runs: every robot's controller, pose and nav planner in one
# process per robot (they exchange pose, goals, feedback and status at up to 50 Hz), and the
# light services (item assessment, random goal, logger) in one. The simulator, the world model
# and the recorder stay on their own: each is busy enough to want a core's share of its own.
ROBOT_GROUP = ("controller", "pose", "nav_planner")
SERVICES_GROUP = ("item_assessment", "random_goal", "logger")
SERVICES_GROUP_NAME = "services"


class ComposeError(ValueError):
    """A composition command line that cannot run."""


def split_commands(argv: Sequence[str]) -> tuple[str, list[list[str]]]:
    """(NAME, [[module, args...], ...]) from `NAME -- MODULE ARGS... -- MODULE ARGS...`."""
    if not argv or argv[0] == "--":
        raise ComposeError("usage: python -m deploy.compose NAME -- MODULE ARGS... [-- MODULE ARGS...]")
    name, rest = argv[0], list(argv[1:])
    if not rest or rest[0] != "--":
        raise ComposeError(f"expected `--` after the name {name!r}, then one service command per `--`")
    commands: list[list[str]] = [[]]
    for token in rest[1:]:
        if token == "--":
            commands.append([])
        else:
            commands[-1].append(token)
    if any(not command for command in commands):
        raise ComposeError("an empty service command (two `--` in a row, or one at the end)")
    return name, commands


def entry_point(module: str) -> Callable[[list[str] | None], int]:
    """The `main(argv)` that `python -m module` runs."""
    try:
        package = importlib.import_module(module)
        target = importlib.import_module(f"{module}.__main__") if hasattr(package, "__path__") else package
    except ImportError as exc:
        raise ComposeError(f"cannot import {module}: {exc}") from None
    main = getattr(target, "main", None)
    if not callable(main):
        raise ComposeError(f"{target.__name__} has no main(argv) to compose")
    return main  # type: ignore[no-any-return]


def collect(commands: Sequence[Sequence[str]]) -> list[runtime.Part]:
    """Every command's service, through its own `main(argv)` (flags checked as when alone)."""
    parts: list[runtime.Part] = []
    for module, *args in commands:
        main = entry_point(module)
        with runtime.collecting() as collected:
            try:
                code = main(list(args))
            except SystemExit as exc:  # argparse refused a flag (its message is printed)
                raise ComposeError(f"{module}: bad arguments (exit {exc.code})") from None
        if code != 0 or len(collected) != 1:
            raise ComposeError(f"{module} did not hand one service to bus_schema.runtime.run (exit {code})")
        parts.append(collected[0])
    names = [p.process for p in parts]
    if len(set(names)) != len(names):
        raise ComposeError(f"two services with one name in {names}")
    if any(p.settings != parts[0].settings for p in parts):
        raise ComposeError("the services' zenoh settings differ; composed services share one session")
    return parts


def groups(specs: Sequence[ProcSpec], robots: Sequence[str]) -> list[ProcSpec]:
    """The runner's processes for `auro up --compose`: ROBOT_GROUP per robot (named after the
    robot) and SERVICES_GROUP in one (named SERVICES_GROUP_NAME); every other spec, and a group
    of which only one member is in `specs`, runs on its own as before."""
    by_name = {s.name: s for s in specs}
    wanted = [(robot, [f"{kind}-{robot}" for kind in ROBOT_GROUP]) for robot in robots]
    wanted.append((SERVICES_GROUP_NAME, list(SERVICES_GROUP)))
    grouped: set[str] = set()
    out: list[ProcSpec] = []
    for name, members in wanted:
        present = [by_name[m] for m in members if m in by_name and by_name[m].module is not None]
        if len(present) < 2:
            continue
        argv: list[str] = [sys.executable, "-m", "deploy.compose", name]
        for spec in present:
            argv += ["--", *spec.argv[2:]]
            grouped.add(spec.name)
        out.append(ProcSpec(name, tuple(argv)))
    return [s for s in specs if s.name not in grouped] + out


def main(argv: list[str] | None = None) -> int:
    try:
        name, commands = split_commands(sys.argv[1:] if argv is None else argv)
        parts = collect(commands)
    except ComposeError as exc:
        print(f"deploy.compose: {exc}", file=sys.stderr)  # noqa: T201
        return 2
    runtime.setup_logging(name)
    with contextlib.suppress(KeyboardInterrupt):
        return runtime.run_loop(runtime.serve_composed(name, parts))
    return 130


if __name__ == "__main__":
    sys.exit(main())
