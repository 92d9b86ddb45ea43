"""The whole parameters file (like nav2_params.yaml), `auro params` and `auro param get|set`.

The file's schema is assembled here from each service's own section model; `auro up --params
FILE` validates all of it before anything starts, writes the effective values to OUT/params.yaml
and hands that file to every process, which loads its own section with the same model.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml
import zenoh
from pydantic import BaseModel, Field, ValidationError, create_model

from bus_schema import params as bp
from bus_schema.bus import Bus, QueryError, QueryTimeout
from bus_schema.messages import ParamGet, ParamReply, ParamSet
from bus_schema.zconfig import DEFAULT_PORT, ConfigError, mission_client, port
from deploy.argtypes import positive_wall_seconds
from deploy.runner import port_listening
from services.controller import params as controller_params
from services.nav_planner import params as nav_params
from services.pose import params as pose_params
from services.random_goal import params as goal_params
from services.world_model import params as world_model_params

ParamsError = bp.ParamsError
PARAMS_ENV = bp.PARAMS_ENV
EXIT_USAGE = 2
TIMEOUT = 3.0  # [wall s] for a param get/set reply
CONNECT_TIMEOUT = 5.0  # [wall s]
HEADER = """auro parameters: one section per service, one group per component, like nav2_params.yaml.
Each value: [unit] inclusive range, `live` when `auro param set` may change it while a mission runs.
Run with `auro up --params FILE`; a missing key keeps its default. Every robot's process of a
service reads the same section (nav_planner-robot1, nav_planner-robot2, ...).
controller: every strategy's numbers (fleet, fleet_plan and oracle for `--strategy fleet|oracle`,
seed for `--strategy seed`), read once when the strategy is built, so none is live.
Deliberately not parameters: the simulator's world (arena, obstacles, items and their rules,
robot limits, sensors) is the fixed contract of DESIGN.md section 2, which every service relies
on; the mission's own choices are `auro up` flags (--robots, --duration, --seed, --strategy,
--no-obstacles, --odom-noise, --camera), and so is pacing (--speed, --lockstep; the simulator's
--lag and --stall-timeout under `python -m simulator`)."""

# section name -> (its model, a check that builds the service's dataclasses: ValueError when
# values contradict each other, e.g. min_distance > max_distance)
SECTIONS: dict[str, tuple[type[BaseModel], Callable[[BaseModel], object]]] = {
    controller_params.SECTION: (controller_params.Section, controller_params.tuning),
    nav_params.SECTION: (nav_params.Section, nav_params.navigator_params),
    pose_params.SECTION: (pose_params.Section, pose_params.localiser_params),
    goal_params.SECTION: (goal_params.Section, goal_params.goal_params),
    world_model_params.SECTION: (world_model_params.Section, world_model_params.check),
}
_fields: dict[str, Any] = {name: (model, Field(default_factory=model)) for name, (model, _) in SECTIONS.items()}
ParamsFile: type[BaseModel] = create_model("ParamsFile", __config__=bp.SECTION_CONFIG, **_fields)


def defaults() -> dict[str, BaseModel]:
    return {name: model() for name, (model, _) in SECTIONS.items()}


def load(path: Path) -> dict[str, BaseModel]:
    """Every section of the file at `path`, validated; ParamsError naming each bad key in full."""
    try:
        whole = ParamsFile.model_validate(bp.read_file(path))
    except ValidationError as exc:
        raise bp.ParamsError(f"{path}: {bp.describe_errors(exc)}") from None
    sections = {name: bp.group(whole, name) for name in SECTIONS}
    for name, (_, check) in SECTIONS.items():
        try:
            check(sections[name])
        except ValueError as exc:
            raise bp.ParamsError(f"{path}: {name}: {exc}") from None
    return sections


def render(sections: dict[str, BaseModel]) -> str:
    return bp.render(sections, HEADER)


def write_effective(out: Path, source: Path | None) -> Path:
    """Write OUT/params.yaml: the values a mission runs with (the file's, or the defaults)."""
    sections = defaults() if source is None else load(source)
    path = out / "params.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(render(sections), encoding="utf-8")
    return path


# --- auro params / auro param ----------------------------------------------------------------------


def cmd_params(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    if args.check is not None:
        try:
            load(args.check)
        except bp.ParamsError as exc:
            sys.stderr.write(f"auro params: {exc}\n")
            return EXIT_USAGE
        sys.stdout.write(f"{args.check}: valid\n")
        return 0
    sys.stdout.write(render(defaults()))
    return 0


def _print(reply: ParamReply) -> None:
    for p in reply.params:
        live = "live" if p.live else "fixed"
        lo = "" if p.minimum is None else f"{p.minimum:g}"
        hi = "" if p.maximum is None else f"{p.maximum:g}"
        value = yaml.safe_dump(p.value, default_flow_style=True).strip().removesuffix("...").strip()
        sys.stdout.write(f"{reply.process} {p.name}: {value}  [{p.unit}] {lo}..{hi} {live}: {p.description}\n")


def cmd_param(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    request: ParamGet | ParamSet
    try:
        if args.action == "get":
            if args.value is not None:
                return _refuse(f"param get takes no VALUE, got {args.value!r}")
            request = ParamGet(name=args.name)
        else:
            if args.name is None or args.value is None:
                return _refuse("param set needs PROCESS NAME VALUE")
            try:
                value = yaml.safe_load(args.value)  # YAML scalars, as in the file: 0.2, 3, true
            except yaml.YAMLError:
                return _refuse(f"VALUE {args.value!r} is not a YAML scalar")
            request = ParamSet(name=args.name, value=value)
    except ValidationError as exc:
        return _refuse(f"{args.process} {args.name!r} {args.value!r}: {bp.describe_errors(exc)}")
    if not port_listening(args.port):
        return _fail(f"no router listens on 127.0.0.1:{args.port}; is `auro up` running?")
    key = bp.get_key(args.process) if args.action == "get" else bp.set_key(args.process)

    async def run() -> ParamReply:
        async with Bus.open(mission_client(args.port, connect_timeout=CONNECT_TIMEOUT)) as bus:
            return await bus.query(key, request, ParamReply, args.timeout)

    try:
        reply = asyncio.run(run())
    except QueryTimeout:
        return _fail(f"{args.process}: no reply on {key} within {args.timeout:g} s (is the process alive? see `auro topics`)")
    except QueryError as exc:
        return _fail(f"{key}: error reply {exc.code}: {exc.detail}")
    except (zenoh.ZError, ConfigError) as exc:
        return _fail(str(exc))
    if not reply.accepted:
        return _fail(f"{reply.process or args.process}: refused: {reply.reason}")
    _print(reply)
    return 0


def _refuse(why: str) -> int:
    sys.stderr.write(f"auro param: {why}\n")
    return EXIT_USAGE


def _fail(why: str) -> int:
    sys.stderr.write(f"auro param: {why}\n")
    return 1


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("params", help="print the default parameters file (every service's tunables)")
    p.add_argument("--check", type=Path, metavar="FILE", help="validate FILE instead (exit 2 naming each bad key)")
    p.set_defaults(func=cmd_params, subparser=p)

    p = sub.add_parser("param", help="read or change one parameter of a running process (get|set PROCESS NAME [VALUE])")
    p.add_argument("action", choices=("get", "set"))
    p.add_argument("process", metavar="PROCESS", help="process name, e.g. nav_planner-robot1 or random_goal")
    p.add_argument("name", metavar="NAME", nargs="?", help="group.field, e.g. controller.max_linear (get: all if omitted)")
    p.add_argument("value", metavar="VALUE", nargs="?", help="new value (set), a YAML scalar: 0.2, 3, true")
    p.add_argument("--port", type=port, default=DEFAULT_PORT, help="router port on 127.0.0.1 (default %(default)s)")
    p.add_argument("--timeout", type=positive_wall_seconds, default=TIMEOUT,
                   help="wall seconds to wait for the reply (default %(default)s)")  # fmt: skip
    p.set_defaults(func=cmd_param, subparser=p)
