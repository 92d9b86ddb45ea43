"""Parameters, like Nav2's params file: one YAML file holds a section per service, each service
validates its own section with pydantic and serves `{process}/param/get` and `{process}/param/set`.

A section is a pydantic model of groups (`navigator`, `controller`, ...), each group a model
built from a service's own frozen dataclass (`group_model`): its defaults are the dataclass's,
so a file of the defaults runs exactly as no file. Every parameter states its unit, range and a
one-line description, and whether it is *live*: only a parameter the service reads at each use
may change while it runs (`ParamServer.set` refuses the others). This module knows no service.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import typing
from collections.abc import Callable, Coroutine, Mapping
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, create_model

from bus_schema.messages import ParamGet, ParamInfo, ParamReply, ParamSet

if typing.TYPE_CHECKING:
    import asyncio

    from bus_schema.bus import Bus

M = TypeVar("M", bound=BaseModel)
T = TypeVar("T")

# Strict: a float takes an int (1 for 1.0), nothing else converts ("0.5", true for 1, 1.0 for an int).
SECTION_CONFIG = ConfigDict(strict=True, extra="forbid", frozen=True)
MAX_FILE_BYTES = 1_000_000
STR_MAX = 256  # longest str parameter (ParamInfo.value)


class ParamsError(ValueError):
    """A params file that cannot be used; the message names every bad key in full."""


@dataclasses.dataclass(frozen=True)
class Spec:
    """One parameter's unit (`-` when it has none), inclusive range, description and liveness."""

    unit: str
    ge: float | None
    le: float | None
    description: str
    live: bool = False


def spec(unit: str, ge: float | None, le: float | None, description: str, *, live: bool = False) -> Spec:
    return Spec(unit or "-", ge, le, description, live)


def group_model(name: str, dc: type[Any], specs: Mapping[str, Spec]) -> type[BaseModel]:
    """A pydantic model of the scalar fields `specs` names in the dataclass `dc`, with its defaults."""
    hints = typing.get_type_hints(dc)
    by_name = {f.name: f for f in dataclasses.fields(dc)}
    fields: dict[str, Any] = {}
    for field_name, s in specs.items():
        f = by_name.get(field_name)
        if f is None:
            raise KeyError(f"{dc.__name__} has no field {field_name!r}")
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            raise KeyError(f"{dc.__name__}.{field_name} has no default")
        typ = hints[field_name]
        if typ not in (float, int, bool, str):
            raise TypeError(f"{dc.__name__}.{field_name}: only float, int, bool and str parameters, not {typ}")
        extra: dict[str, Any] = {"unit": s.unit, "live": s.live}
        constraints: dict[str, Any] = {} if typ is bool else {"ge": s.ge, "le": s.le}
        if typ is str:  # a name or a short description (a behaviour tree): ParamInfo's value holds 256 characters
            constraints = {"max_length": STR_MAX}
        if typ is float:
            constraints["allow_inf_nan"] = False
        fields[field_name] = (typ, Field(default, description=s.description, json_schema_extra=extra, **constraints))
    model: type[BaseModel] = create_model(name, __config__=SECTION_CONFIG, **fields)
    return model


def section_model(name: str, groups: Mapping[str, type[BaseModel]]) -> type[BaseModel]:
    """A service's section: one field per group, each defaulting to its group's defaults."""
    fields: dict[str, Any] = {g: (model, Field(default_factory=model)) for g, model in groups.items()}
    model: type[BaseModel] = create_model(name, __config__=SECTION_CONFIG, **fields)
    return model


def group(section: BaseModel, name: str) -> BaseModel:
    value = getattr(section, name)
    assert isinstance(value, BaseModel)
    return value


def apply(base: T, group_values: BaseModel, **nested: Any) -> T:
    """`base` (a dataclass instance) with the group's values and the `nested` fields replaced."""
    return dataclasses.replace(base, **dict(group_values), **nested)  # type: ignore[type-var]


# --- describing and rendering -------------------------------------------------------------------


def infos(section: BaseModel) -> list[ParamInfo]:
    """Every parameter of a section instance, with its dotted name `group.field` and current value."""
    out = []
    for g in type(section).model_fields:
        values = getattr(section, g)
        assert isinstance(values, BaseModel), f"{type(section).__name__}.{g} is not a group"
        for name, info in type(values).model_fields.items():
            extra = info.json_schema_extra if isinstance(info.json_schema_extra, dict) else {}
            ge = next((c.ge for c in info.metadata if hasattr(c, "ge")), None)
            le = next((c.le for c in info.metadata if hasattr(c, "le")), None)
            out.append(
                ParamInfo(
                    name=f"{g}.{name}", value=getattr(values, name), unit=str(extra.get("unit", "-")),
                    minimum=None if ge is None else float(ge), maximum=None if le is None else float(le),
                    live=bool(extra.get("live", False)), description=info.description or "",
                )
            )  # fmt: skip
    return out


def _scalar(value: object) -> str:
    text: str = yaml.safe_dump(value, default_flow_style=True).strip()
    return text.removesuffix("\n...").removesuffix("...").strip()


def _range(p: ParamInfo) -> str:
    if isinstance(p.value, bool):
        return "true|false"
    if isinstance(p.value, str):
        return "text"
    lo = "" if p.minimum is None else f"{p.minimum:g}"
    hi = "" if p.maximum is None else f"{p.maximum:g}"
    return f"{lo}..{hi}"


def render(sections: Mapping[str, BaseModel], header: str = "") -> str:
    """The YAML text of `sections`, each value followed by a comment: [unit] range, live, description.

    The values are YAML scalars (`yaml.safe_dump`), so `yaml.safe_load` gives them back exactly."""
    lines = [f"# {h}".rstrip() for h in header.splitlines()]
    for name, section in sections.items():
        lines.append(f"{name}:")
        current = ""
        for p in infos(section):
            g, field = p.name.split(".", 1)
            if g != current:
                lines.append(f"  {g}:")
                current = g
            live = ", live" if p.live else ""
            lines.append(f"    {field}: {_scalar(p.value)}  # [{p.unit}] {_range(p)}{live}: {p.description}")
    return "\n".join(lines) + "\n"


# --- loading -------------------------------------------------------------------------------------


def read_file(path: Path) -> dict[str, Any]:
    """The mapping a params file holds (yaml.safe_load); ParamsError when it is not one."""
    try:
        if path.stat().st_size > MAX_FILE_BYTES:
            raise ParamsError(f"{path}: larger than {MAX_FILE_BYTES} bytes")
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ParamsError(f"{path}: {exc.strerror or exc}") from None
    except yaml.YAMLError as exc:
        raise ParamsError(f"{path}: not YAML: {exc}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ParamsError(f"{path}: must be a mapping of service sections, got {type(data).__name__}")
    return data


def describe_errors(exc: ValidationError, prefix: str = "") -> str:
    """One line per error, each naming the key in full (`nav_planner.navigator.replan_period`)."""
    lines = []
    for err in exc.errors():
        key = ".".join([prefix, *(str(p) for p in err["loc"])] if prefix else [str(p) for p in err["loc"]])
        what = "unknown key" if err["type"] == "extra_forbidden" else err["msg"]
        lines.append(f"{key}: {what} (got {err['input']!r})")
    return "; ".join(lines)


def validate_section(model: type[M], data: object, section: str) -> M:
    try:
        return model.model_validate({} if data is None else data)
    except ValidationError as exc:
        raise ParamsError(describe_errors(exc, section)) from None


def load_section(path: Path | None, section: str, model: type[M]) -> M:
    """The section `section` of the file at `path` (the defaults without a file or a section)."""
    if path is None:
        return model()
    return validate_section(model, read_file(path).get(section), section)


def section_or_refuse(parser: argparse.ArgumentParser, path: Path | None, section: str, model: type[M]) -> M:
    """`load_section` for a service's `parse_args`: a bad file or section is refused by the
    argparse `parser` (exit 2, the message names the key)."""
    try:
        return load_section(path, section, model)
    except ParamsError as exc:
        parser.error(f"--params {exc}")


PARAMS_ENV = "AURO_PARAMS"  # `auro up` points every process at OUT/params.yaml through it


def add_params_arg(parser: Any) -> None:
    """`--params FILE` on a service's argparse parser; its default is $AURO_PARAMS, else the built-in values."""
    parser.add_argument("--params", type=Path, default=os.environ.get(PARAMS_ENV) or None,
                        help=f"parameters file (see `auro params`); default: ${PARAMS_ENV}, else the built-in values")


# --- serving --------------------------------------------------------------------------------------


def get_key(process: str) -> str:
    """`{process}/param/get` (registry: bus_schema/registry.py)."""
    return f"{process}/param/get"


def set_key(process: str) -> str:
    return f"{process}/param/set"


class ParamServer:
    """The current values of one process's section, served on the bus. Watchers (the service's
    own) get every accepted new section; one that raises ValueError refuses the set."""

    def __init__(self, section: str, current: BaseModel) -> None:
        self.section = section
        self.current = current
        self.process = ""
        self._watchers: list[Callable[[BaseModel], None]] = []

    def watch(self, fn: Callable[[BaseModel], None]) -> None:
        self._watchers.append(fn)

    def _reply(self, params: list[ParamInfo], reason: str = "") -> ParamReply:
        return ParamReply(process=self.process, accepted=not reason, reason=reason[:1024], params=params)

    def _find(self, name: str) -> ParamInfo | None:
        return next((p for p in infos(self.current) if p.name == name), None)

    def _unknown(self, name: str) -> ParamReply:
        known = ", ".join(p.name for p in infos(self.current))
        return self._reply([], f"unknown parameter {name!r} of {self.section}; known: {known}")

    def get(self, request: ParamGet) -> ParamReply:
        if request.name is None:
            return self._reply(infos(self.current))
        found = self._find(request.name)
        return self._unknown(request.name) if found is None else self._reply([found])

    def set(self, request: ParamSet) -> ParamReply:
        found = self._find(request.name)
        if found is None:
            return self._unknown(request.name)
        full = f"{self.section}.{request.name}"
        if not found.live:
            return self._reply([found], f"{full} is not live: it is read once at start; set it in the params file")
        g, field = request.name.split(".", 1)
        data = self.current.model_dump()
        data[g][field] = request.value
        try:
            new = type(self.current).model_validate(data)
        except ValidationError as exc:
            return self._reply([found], describe_errors(exc, self.section))
        try:
            for fn in self._watchers:
                fn(new)
        except ValueError as exc:
            for fn in self._watchers:  # back to the values every watcher accepted
                fn(self.current)
            return self._reply([found], f"{full}: {exc}")
        self.current = new
        changed = self._find(request.name)
        assert changed is not None
        return self._reply([changed])

    def serve(self, bus: Bus, process: str) -> None:
        self.process = process
        bus.serve(get_key(process), ParamGet, self.get)
        bus.serve(set_key(process), ParamSet, self.set)


def serving(
    server: ParamServer, process: str, main: Callable[[Bus, asyncio.Event], Coroutine[Any, Any, None]]
) -> Callable[[Bus, asyncio.Event], Coroutine[Any, Any, None]]:
    """`main` that first serves the process's parameters on its own bus (composed or not)."""

    async def with_params(bus: Bus, stop: asyncio.Event) -> None:
        server.serve(bus, process)
        await main(bus, stop)

    return with_params
