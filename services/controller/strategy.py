"""What a controller strategy sees and does: input snapshots in, actions out, no bus.

The service (services.controller.service) owns the plumbing: it subscribes to detections, pose
and item holders, runs queries and navigation goals, and on every 100 Hz tick of sim time hands
the strategy a `Snapshot` holding the newest inputs plus the `Event`s (query replies, goal
answers, final navigation statuses) that completed since the previous tick. The strategy answers
with `Action`s for the service to carry out. A strategy is therefore a pure, synchronous state
machine that unit tests drive on a fake clock; replacing the decision logic (seed, fleet,
oracle) means writing another `Strategy`, not another service.
"""

from __future__ import annotations

import importlib
import importlib.util
import itertools
import logging
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import ClassVar, TypeVar

from pydantic import BaseModel

from bus_schema import world
from bus_schema.messages import (
    ItemAssessmentReply,
    ItemAssessmentRequest,
    ItemList,
    NavFeedback,
    NavGoal,
    NavReason,
    NavState,
    RandomGoalReply,
    RandomGoalRequest,
    RobotPose,
)

T = TypeVar("T")

# --- events: what completed since the previous step ---------------------------------------


@dataclass(frozen=True)
class AssessmentResult:
    """The answer to QueryAssessment `request_id`: a reply, or `error` (e.g. NO_REPLY)."""

    request_id: int
    reply: ItemAssessmentReply | None = None
    error: str | None = None


@dataclass(frozen=True)
class RandomGoalResult:
    """The answer to QueryRandomGoal `request_id`: a reply, or `error`."""

    request_id: int
    reply: RandomGoalReply | None = None
    error: str | None = None


@dataclass(frozen=True)
class GoalResponse:
    """The navigator's answer to SendGoal; `accepted` is False with `reason` on refusal or when
    no navigator answered (`timed_out`)."""

    goal_id: str
    accepted: bool
    reason: str = ""
    timed_out: bool = False


@dataclass(frozen=True)
class NavResult:
    """A final navigation status: SUCCEEDED, ABORTED or CANCELED."""

    goal_id: str
    state: NavState
    reason: NavReason = NavReason.NONE
    detail: str = ""


@dataclass(frozen=True)
class CancelResult:
    goal_id: str
    canceled: bool
    reason: str = ""


Event = AssessmentResult | RandomGoalResult | GoalResponse | NavResult | CancelResult


@dataclass(frozen=True)
class Snapshot:
    """Everything a strategy may read at one step.

    now: sim time [s]; pose / items: newest map pose and detections (None before the first);
    holding: whether item_holders lists this robot as holding (None before the first message);
    feedback: newest navigation feedback of the goal in flight; events: completions since the
    last step; extras: newest message per key of the inputs the strategy declared.
    """

    now: float
    pose: RobotPose | None = None
    items: ItemList | None = None
    holding: bool | None = None
    feedback: NavFeedback | None = None
    events: tuple[Event, ...] = ()
    extras: Mapping[str, Mapping[str, BaseModel]] = field(default_factory=dict)


# --- actions: what the service carries out ---------------------------------------------------


@dataclass(frozen=True)
class QueryAssessment:
    request_id: int
    request: ItemAssessmentRequest


@dataclass(frozen=True)
class QueryRandomGoal:
    request_id: int
    request: RandomGoalRequest


@dataclass(frozen=True)
class SendGoal:
    goal: NavGoal


@dataclass(frozen=True)
class CancelGoal:
    goal_id: str


@dataclass(frozen=True)
class Transition:
    """The FSM moved from `previous` to `state`; published on `{robot}/state`."""

    previous: str
    state: str
    reason: str


@dataclass(frozen=True)
class Log:
    message: str
    level: int = logging.INFO


@dataclass(frozen=True)
class Publish:
    """Publish `message` on the relative key `key` (for strategies that talk to each other)."""

    key: str
    message: BaseModel


Action = QueryAssessment | QueryRandomGoal | SendGoal | CancelGoal | Transition | Log | Publish


# --- the strategy interface ------------------------------------------------------------------


class StrategyContext:
    """What a strategy knows about itself and the mission: robot id, fleet size, camera focal
    length [px], the sim time [s] after which robots go home for good (the report's 300 s), the
    navigation time [s] after which a goal is cancelled (the report's 30 s), unique ids, and
    `tuning`: the strategies' parameter dataclasses as the params file set them (the controller
    section's `fleet`, `seed`, ... groups; services/controller/params.py), at most one per type."""

    def __init__(
        self,
        robot: str,
        *,
        robots: int = 1,
        nonce: str = "0",
        focal_length: float = world.FOCAL_LENGTH,
        return_time: float = 300.0,
        nav_timeout: float = 30.0,
        tuning: Sequence[object] = (),
    ) -> None:
        self.robot = robot
        self.robots = robots
        self.nonce = nonce
        self.focal_length = focal_length
        self.return_time = return_time
        self.nav_timeout = nav_timeout
        self.tuning = tuple(tuning)
        self._ids = itertools.count(1)
        self._requests = itertools.count(1)

    def tuned(self, kind: type[T]) -> T:
        """The `kind` parameters (a dataclass, e.g. FleetParams) from `tuning`, else its defaults."""
        for t in self.tuning:
            if isinstance(t, kind):
                return t
        return kind()

    def new_goal_id(self, tag: str = "") -> str:
        suffix = f"-{tag.lower()}" if tag else ""
        return f"{self.robot}-{self.nonce}-{next(self._ids)}{suffix}"[:64]

    def new_request_id(self) -> int:
        return next(self._requests)


class Strategy(ABC):
    """Decision logic of one robot's controller.

    `extra_inputs` maps a name to (relative key or pattern, message type): the service keeps the
    newest message per key for each and passes them in `Snapshot.extras[name]`.
    """

    name: ClassVar[str]
    extra_inputs: ClassVar[Mapping[str, tuple[str, type[BaseModel]]]] = {}

    def __init__(self, ctx: StrategyContext) -> None:
        self.ctx = ctx

    @property
    @abstractmethod
    def state(self) -> str:
        """The current FSM state's name."""

    @abstractmethod
    def step(self, snap: Snapshot) -> list[Action]:
        """Advance by one tick; returns what the service must do."""


# Strategy name -> module defining `STRATEGY`, a Strategy subclass. Modules load on demand so a
# strategy that is not installed yet is simply not offered.
STRATEGY_MODULES: dict[str, str] = {
    "seed": "services.controller.seed",
    "fleet": "services.controller.fleet",
    "oracle": "services.controller.oracle",
}


def available_strategies() -> list[str]:
    return [name for name, module in STRATEGY_MODULES.items() if importlib.util.find_spec(module) is not None]


def load_strategy(name: str) -> type[Strategy]:
    """The Strategy class registered as `name`; raises KeyError when unknown or missing."""
    if name not in available_strategies():
        raise KeyError(f"unknown strategy {name!r}; available: {', '.join(available_strategies())}")
    cls = importlib.import_module(STRATEGY_MODULES[name]).STRATEGY
    if not (isinstance(cls, type) and issubclass(cls, Strategy)):
        raise KeyError(f"{STRATEGY_MODULES[name]}.STRATEGY is not a Strategy")
    return cls
