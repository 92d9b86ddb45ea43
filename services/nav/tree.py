"""Behaviour trees over py_trees, built from a plain description (nested dicts, lists and names, as
JSON or YAML hold them), so a tree can live in the parameters like Nav2's BT XML files.

A description is a node: a leaf's name (`"navigate"`, `"spin"`, `"backup"`, `"drive_on_heading"`,
`"wait"`, `"clear_costmap"`), a leaf with its own values (`{"spin": {"angle": 3.14}}`; without them
the nav planner's parameters), or a control node: `{"recovery": {"retries": 6, "children": [a, b]}}`
(Nav2's RecoveryNode: tick `a`; when it fails run `b` and tick `a` again, at most `retries` times;
without `retries` the navigator's `max_recoveries`), `{"round_robin": [...]}` (Nav2's RoundRobin:
the next child each time, on to the one after it when one fails), `{"sequence": [...]}` and
`{"fallback": [...]}` (py_trees' Sequence with memory and Selector). The default is Nav2's
navigate_to_pose_w_replanning_and_recovery.xml, with GoalUpdated left out (a new goal here
replaces the tree) and the 1 Hz ComputePathToPose and FollowPath one `navigate` leaf (replanning
depends on what the follower sees: a blocked path replans at once).
"""

from __future__ import annotations

import json
import math
import typing
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass

import py_trees
from py_trees.common import Status

NAV2_DEFAULT = "nav2_default"
# Nav2's default tree, its recoveries in RoundRobin order: clear the costmaps, spin, wait, back up.
TREES: dict[str, object] = {
    NAV2_DEFAULT: {"recovery": {"children": ["navigate", {"round_robin": ["clear_costmap", "spin", "wait", "backup"]}]}},
    # For a robot that must not reverse (a held item behind it, a narrow corridor behind).
    "no_backup": {"recovery": {"children": ["navigate", {"round_robin": ["clear_costmap", "spin", "wait"]}]}},
    # Fail at the first failure, as Nav2's navigate_w_replanning_only_if_path_becomes_invalid without recoveries.
    "no_recovery": "navigate",
}
CUSTOM = "custom"  # the name of the parameters' own tree (behaviour_trees.custom)
MAX_RETRIES = 100

# Each leaf's values: name -> (lowest, highest) [SI units]; every one is optional.
LEAF_ARGS: dict[str, dict[str, tuple[float, float]]] = {
    "navigate": {},
    "spin": {"angle": (-4 * math.pi, 4 * math.pi), "time_allowance": (0.1, 600.0)},
    "backup": {"distance": (0.01, 5.0), "speed": (0.01, 0.26), "time_allowance": (0.1, 600.0)},
    "drive_on_heading": {"distance": (0.01, 5.0), "speed": (0.01, 0.26), "time_allowance": (0.1, 600.0)},
    "wait": {"duration": (0.0, 600.0)},
    "clear_costmap": {},
}
CONTROLS = ("recovery", "round_robin", "sequence", "fallback")


class TreeError(ValueError):
    """A tree description that cannot be built; the message names the node (`recovery.children[1]`)."""


def validate(description: object, where: str = "tree") -> None:
    """Raise TreeError naming the first bad node of `description`; a tree needs a `navigate` leaf."""
    _check(description, where)
    if "navigate" not in leaves(description):
        raise TreeError(f"{where}: a navigation tree needs a 'navigate' leaf")


def leaves(description: object) -> list[str]:
    """The leaf names of a valid description, in order."""
    if isinstance(description, str):
        return [description]
    assert isinstance(description, dict)
    (kind, body), = description.items()
    if kind in LEAF_ARGS:
        return [kind]
    children = body["children"] if kind == "recovery" else body
    return [leaf for child in children for leaf in leaves(child)]


def _number(value: object, where: str, lo: float, hi: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise TreeError(f"{where}: must be a finite number, got {value!r}")
    if not lo <= value <= hi:
        raise TreeError(f"{where}: must be within {lo:g}..{hi:g}, got {value!r}")
    return float(value)


def _check(node: object, where: str) -> None:
    if isinstance(node, str):
        if node not in LEAF_ARGS:
            raise TreeError(f"{where}: unknown node {node!r}; known leaves: {', '.join(LEAF_ARGS)}")
        return
    if not isinstance(node, dict) or len(node) != 1:
        raise TreeError(f"{where}: a node is a leaf's name or a mapping of one node kind, got {node!r}")
    (kind, body), = node.items()
    at = f"{where}.{kind}"
    if kind in LEAF_ARGS:
        if not isinstance(body, dict):
            raise TreeError(f"{at}: a leaf's values are a mapping, got {body!r}")
        allowed = LEAF_ARGS[kind]
        for arg, value in body.items():
            if arg not in allowed:
                known = ", ".join(allowed) or "none"
                raise TreeError(f"{at}: unknown value {arg!r}; known: {known}")
            _number(value, f"{at}.{arg}", *allowed[arg])
        return
    if kind not in CONTROLS:
        raise TreeError(f"{where}: unknown node {kind!r}; known: {', '.join([*LEAF_ARGS, *CONTROLS])}")
    if kind == "recovery":
        if not isinstance(body, dict):
            raise TreeError(f"{at}: must be a mapping with children (and retries), got {body!r}")
        extra = set(body) - {"children", "retries"}
        if extra:
            raise TreeError(f"{at}: unknown key {sorted(extra)[0]!r}; known: children, retries")
        if "retries" in body:
            retries = body["retries"]
            if isinstance(retries, bool) or not isinstance(retries, int) or not 0 <= retries <= MAX_RETRIES:
                raise TreeError(f"{at}.retries: must be an integer within 0..{MAX_RETRIES}, got {retries!r}")
        children = body.get("children")
        if not isinstance(children, list) or len(children) != 2:
            raise TreeError(f"{at}.children: must be a list of two nodes (the task, its recovery), got {children!r}")
        for i, child in enumerate(children):
            _check(child, f"{at}.children[{i}]")
        return
    if not isinstance(body, list) or not body:
        raise TreeError(f"{at}: must be a non-empty list of nodes, got {body!r}")
    for i, child in enumerate(body):
        _check(child, f"{at}[{i}]")


def parse(text: str, where: str = "tree") -> object:
    """A tree description from JSON text (a parameter's value), validated."""
    try:
        description: object = json.loads(text)
    except json.JSONDecodeError as exc:
        raise TreeError(f"{where}: not JSON: {exc}") from None
    validate(description, where)
    return description


@dataclass(frozen=True)
class TreeParams:
    """Which tree a goal runs: `by_behaviour` maps NavGoal.behaviour tags to tree names
    (`"SEARCH=no_backup,HOME=nav2_default"`), every other tag gets `default`; `custom` is a tree
    description in JSON, named `custom`."""

    default: str = NAV2_DEFAULT
    by_behaviour: str = ""
    custom: str = ""


def mapping(text: str, where: str = "by_behaviour") -> dict[str, str]:
    """`TAG=tree,TAG=tree` as a dict; TreeError for a malformed entry."""
    out: dict[str, str] = {}
    for entry in (e.strip() for e in text.split(",")):
        if not entry:
            continue
        tag, sep, name = (s.strip() for s in entry.partition("="))
        if not sep or not tag or not name:
            raise TreeError(f"{where}: {entry!r} is not TAG=tree")
        out[tag] = name
    return out


def trees(params: TreeParams) -> dict[str, object]:
    """The named trees `params` can choose from: the built-in ones and `custom` when set."""
    named = dict(TREES)
    if params.custom.strip():
        named[CUSTOM] = parse(params.custom, "behaviour_trees.custom")
    return named


def check_params(params: TreeParams) -> None:
    """TreeError naming the parameter when `params` picks a tree that does not exist or is malformed."""
    named = trees(params)
    choices = {"behaviour_trees.default": params.default}
    for tag, name in mapping(params.by_behaviour, "behaviour_trees.by_behaviour").items():
        choices[f"behaviour_trees.by_behaviour[{tag}]"] = name
    for where, name in choices.items():
        if name not in named:
            raise TreeError(f"{where}: unknown tree {name!r}; known: {', '.join(named)}")


def choose(params: TreeParams, behaviour: str) -> tuple[str, object]:
    """The tree (name, description) for a goal tagged `behaviour` (NavGoal.behaviour)."""
    named = trees(params)
    name = mapping(params.by_behaviour).get(behaviour, params.default)
    return name, named[name]


# --- building -------------------------------------------------------------------------------------

LeafFactory = Callable[[str, Mapping[str, float]], py_trees.behaviour.Behaviour]


class RecoveryNode(py_trees.composites.Composite):
    """Nav2's RecoveryNode: tick the first child; when it fails tick the second (the recovery) and,
    when that succeeds, the first again, at most `retries` times. `on_recovery(n)` is called as
    recovery n (1-based) of `retries` starts."""

    def __init__(self, name: str, children: list[py_trees.behaviour.Behaviour], retries: int,
                 on_recovery: Callable[[int, int], None] | None = None) -> None:  # fmt: skip
        super().__init__(name, children)
        self.retries = retries
        self.done = 0  # recoveries started
        self.on_recovery = on_recovery
        self._index = 0

    def tick(self) -> Iterator[py_trees.behaviour.Behaviour]:
        if self.status != Status.RUNNING:
            self.done, self._index = 0, 0
            for child in self.children:
                if child.status != Status.INVALID:
                    child.stop(Status.INVALID)
            self.initialise()
        while True:
            child = self.children[self._index]
            self.current_child = child
            yield from child.tick()
            if child.status == Status.RUNNING:
                self.status = Status.RUNNING
                yield self
                return
            if self._index == 0:
                if child.status == Status.SUCCESS or self.done >= self.retries:
                    self.stop(child.status)
                    yield self
                    return
                self.done += 1
                self._index = 1
                if self.on_recovery is not None:
                    self.on_recovery(self.done, self.retries)
                continue
            if child.status != Status.SUCCESS:  # the recovery itself failed
                self.stop(Status.FAILURE)
                yield self
                return
            self._index = 0


class RoundRobin(py_trees.composites.Composite):
    """Nav2's RoundRobin: each tick goes on with the child after the last one that ended; a failed
    child hands over to the next at once, and only a whole round of failures fails."""

    def __init__(self, name: str, children: list[py_trees.behaviour.Behaviour]) -> None:
        super().__init__(name, children)
        self._index = 0  # kept across runs: the next recovery is the next child

    def tick(self) -> Iterator[py_trees.behaviour.Behaviour]:
        if self.status != Status.RUNNING:
            self.initialise()
        failed = 0
        while True:
            child = self.children[self._index]
            self.current_child = child
            yield from child.tick()
            if child.status == Status.RUNNING:
                self.status = Status.RUNNING
                yield self
                return
            self._index = (self._index + 1) % len(self.children)
            if child.status == Status.SUCCESS:
                self.stop(Status.SUCCESS)
                yield self
                return
            failed += 1
            if failed >= len(self.children):
                self.stop(Status.FAILURE)
                yield self
                return


def build(description: object, leaf: LeafFactory, default_retries: int,
          on_recovery: Callable[[int, int], None] | None = None) -> py_trees.behaviour.Behaviour:  # fmt: skip
    """The py_trees tree of a valid `description`; `leaf(name, values)` makes each leaf."""
    validate(description)
    return _build(description, leaf, default_retries, on_recovery, "tree")


def _build(node: object, leaf: LeafFactory, retries: int, on_recovery: Callable[[int, int], None] | None,
           where: str) -> py_trees.behaviour.Behaviour:  # fmt: skip
    if isinstance(node, str):
        return leaf(node, {})
    assert isinstance(node, dict)
    (kind, body), = node.items()
    if kind in LEAF_ARGS:
        return leaf(kind, {k: float(v) for k, v in body.items()})
    if kind == "recovery":
        kids = [_build(c, leaf, retries, on_recovery, f"{where}.{kind}") for c in body["children"]]
        return RecoveryNode(f"{where}.recovery", kids, int(body.get("retries", retries)), on_recovery)
    kids = [_build(c, leaf, retries, on_recovery, f"{where}.{kind}") for c in typing.cast(list[object], body)]
    if kind == "round_robin":
        return RoundRobin(f"{where}.round_robin", kids)
    if kind == "sequence":
        return py_trees.composites.Sequence(f"{where}.sequence", memory=True, children=kids)
    return py_trees.composites.Selector(f"{where}.fallback", memory=False, children=kids)
