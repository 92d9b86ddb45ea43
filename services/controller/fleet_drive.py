"""The fleet strategy's hands: the navigation goal in flight (sent clamped into the arena with
keep-outs around the cheaper items a holding robot must not drive over, cancelled, timed out,
re-sent when the belief shows a hazard its keep-outs miss) and the FleetState heartbeat. It
decides nothing: `FleetStrategy` tells it what to send and what to publish."""

from __future__ import annotations

import logging
import math

import numpy as np

from bus_schema import keys, world
from bus_schema.messages import Colour, FleetState, KeepOut, NavGoal, NavState
from services.controller.belief import Belief
from services.controller.fleet_plan import HOME_GOAL_X
from services.controller.fleet_types import STATE_LIST_MAX, FleetParams, Goal, GoalKind
from services.controller.strategy import Action, CancelGoal, GoalResponse, Log, NavResult, Publish, SendGoal, StrategyContext


class Driver:
    """The goal in flight (`goal`) and the newest FleetState published."""

    def __init__(self, ctx: StrategyContext, params: FleetParams, belief: Belief) -> None:
        self.ctx, self.params, self.belief = ctx, params, belief
        self.goal: Goal | None = None
        self.last_keep_out_check = -math.inf
        self.last_state_pub = -math.inf
        self.published: tuple[object, ...] = ()

    def send(
        self, now: float, kind: GoalKind, x: float, y: float, actions: list[Action], *, holding: Colour | None, skip: int,
        yaw: float | None = None, tolerance: float | None = None, expected: float | None = None,
    ) -> None:  # fmt: skip
        """Send a goal to (x, y) [m], clamped into the arena, keeping out of the hazards of
        holding `holding` (all but item `skip`)."""
        p = self.params
        m = p.arena_margin
        (x0, x1), (y0, y1) = world.INTERIOR_X, world.INTERIOR_Y
        x, y = min(max(x, x0 + m), x1 - m), min(max(y, y0 + m), y1 - m)
        goal = NavGoal(
            goal_id=self.ctx.new_goal_id(kind.value), x=x, y=y, yaw=yaw,
            xy_tolerance=p.goal_tolerance if tolerance is None else tolerance, yaw_tolerance=p.yaw_tolerance,
            behaviour=kind.value, keep_out=self.keep_out(holding, skip),
        )  # fmt: skip
        self.goal = Goal(goal, kind, now, expected=p.goal_expected if expected is None else expected)
        self.last_keep_out_check = now
        actions.append(SendGoal(goal))

    def cancel(self, actions: list[Action]) -> None:
        if self.goal is not None:
            actions.append(CancelGoal(self.goal.goal.goal_id))
            self.goal = None

    def ended(self, now: float, events: tuple[object, ...], actions: list[Action]) -> tuple[Goal, NavState] | None:
        """The goal in flight and how it ended, when it was refused, finished or timed out (it is
        then no longer in flight)."""
        g = self.goal
        if g is None:
            return None
        gid = g.goal.goal_id
        for event in events:
            if isinstance(event, GoalResponse) and event.goal_id == gid:
                if event.accepted:
                    g.accepted = True
                else:
                    actions.append(Log(f"goal {gid} refused: {event.reason}", logging.WARNING))
                    self.goal = None
                    return g, NavState.ABORTED
            elif isinstance(event, NavResult) and event.goal_id == gid:
                self.goal = None
                if event.state is not NavState.SUCCEEDED:
                    actions.append(Log(f"{g.kind} goal {event.state.value} ({event.reason.value}) {event.detail}"))
                return g, event.state
        limit = g.expected * self.params.leg_timeout_factor + self.params.leg_timeout_slack
        if now - g.sent_at > limit:
            actions.append(Log(f"{g.kind} goal exceeded {limit:.0f} s: cancelling"))
            self.cancel(actions)
            return g, NavState.ABORTED
        return None

    # --- keep-outs around cheaper items while holding ------------------------------------------

    def keep_out(self, holding: Colour | None, skip: int) -> list[KeepOut]:
        p = self.params
        hazards = self.belief.hazards(holding, skip)
        if len(hazards) > p.keep_out_max:
            x, y, _ = self.belief.history.latest() or (0.0, 0.0, 0.0)
            hazards = sorted(hazards, key=lambda h: math.hypot(h[0] - x, h[1] - y))[: p.keep_out_max]
        return [KeepOut(x=hx, y=hy, radius=p.keep_out_radius) for hx, hy in hazards]

    def check_keep_out(self, now: float, holding: Colour | None, skip: int, actions: list[Action]) -> None:
        """Re-send the running goal when the belief shows a hazard near its plan that its
        keep-outs miss (an item seen only after the goal was sent)."""
        g, plan, p = self.goal, self.belief.plan_msg, self.params
        if g is None or holding is None or now - self.last_keep_out_check < p.keep_out_period:
            return
        self.last_keep_out_check = now
        if plan is None or plan.goal_id != g.goal.goal_id or len(plan.points) < 2:
            return
        path = np.asarray(plan.points, dtype=np.float64)
        known = [(k.x, k.y) for k in g.goal.keep_out]
        for hx, hy in self.belief.hazards(holding, skip):
            if any(math.hypot(hx - kx, hy - ky) < p.keep_out_known for kx, ky in known):
                continue
            if float(np.min(np.hypot(path[:, 0] - hx, path[:, 1] - hy))) < p.keep_out_radius + p.keep_out_margin:
                actions.append(Log(f"holding {holding.value}: keeping out of a newly seen item at ({hx:.2f}, {hy:.2f})"))
                old = g.goal
                self.send(now, g.kind, old.x, old.y, actions, holding=holding, skip=skip, yaw=old.yaw,
                          tolerance=old.xy_tolerance, expected=g.expected)  # fmt: skip
                if self.goal is not None:
                    self.goal.sent_at = g.sent_at
                return

    # --- publishing ----------------------------------------------------------------------------

    def publish(
        self, now: float, actions: list[Action], *, want: list[int], claimed: list[int], task: str, holding: Colour | None,
        lane_y: float | None,
    ) -> None:  # fmt: skip
        """Publish this robot's FleetState when it changed, else every `state_period`; its goal is
        the home lane's drop point while going home (`lane_y`), else the goal in flight."""
        n = STATE_LIST_MAX
        g = self.goal.goal if self.goal is not None else None
        gx, gy = (g.x, g.y) if g is not None else (None, None)
        if lane_y is not None:
            gx, gy = HOME_GOAL_X, lane_y
        content = (tuple(want[:n]), tuple(claimed[:n]), task, gx, gy, holding)
        if content == self.published and now - self.last_state_pub < self.params.state_period:
            return
        self.published = content
        self.last_state_pub = now
        actions.append(
            Publish(
                keys.fleet_state(self.ctx.robot),
                FleetState(
                    stamp=now, robot_id=self.ctx.robot, want=want[:n], claimed=claimed[:n], task=task,
                    goal_x=gx, goal_y=gy, holding=holding,
                ),
            )
        )  # fmt: skip
