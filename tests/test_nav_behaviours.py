"""The nav planner's behaviours (spin, back-up, drive-on-heading, wait, clear-costmap) and the
behaviour trees that compose them, without a bus: each behaviour on a kinematic unicycle, the
trees' control nodes on scripted leaves, and the navigator closed loop (tests/test_nav_control.py)."""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
import py_trees
import pytest
from py_trees.common import Status as TreeStatus
from test_nav_control import KinematicSim

from bus_schema import world
from bus_schema.messages import NavReason, NavState, ParamSet
from bus_schema.params import ParamServer
from services.nav import behaviours as bh
from services.nav import tree as bt
from services.nav.controller import CollisionChecker, ControllerParams, arc
from services.nav.costmap import LETHAL, Costmap
from services.nav.geometry import Pose2, wrap
from services.nav.navigator import BehaviourGoal, GoalSpec, Navigator, NavigatorParams
from services.nav_planner import params as nav_params

DT = 0.05
HOME_WALL = -3.975  # the home wall's face [m]
REAR = 0.197  # the body's rear behind its origin [m]
WALLED = [  # a box round (-2, 0) that only the lidar sees
    world.Box(-2.0, 0.55, 0.6, 0.05, 0.0, 0.5, world.WHITE, "n"),
    world.Box(-2.0, -0.55, 0.6, 0.05, 0.0, 0.5, world.WHITE, "s"),
    world.Box(-2.55, 0.0, 0.05, 0.6, 0.0, 0.5, world.WHITE, "w"),
    world.Box(-1.45, 0.0, 0.05, 0.6, 0.0, 0.5, world.WHITE, "e"),
]


@pytest.fixture
def ctx() -> bh.Context:
    costmap = Costmap(world.occupancy_grid())
    return bh.Context(costmap, CollisionChecker(costmap), ControllerParams())


def run(b: bh.Behaviour, ctx: bh.Context, pose: Pose2, limit: float = 60.0) -> tuple[bh.Outcome, Pose2, float]:
    """Step `b` on a unicycle at 20 Hz until it ends: its last outcome, the pose and the sim time [s]."""
    t = 0.0
    b.start(ctx, t, pose)
    while t < limit:
        out = b.step(ctx, t, pose)
        if out.status is not bh.Status.RUNNING:
            return out, pose, t
        x, y, th = arc(pose, out.command.linear, out.command.angular, np.array([DT]))[0]
        pose = (float(x), float(y), wrap(float(th)))
        t = round(t + DT, 6)
    raise AssertionError(f"{b.name} still running after {limit} s")


class TestBehaviours:
    @pytest.mark.parametrize("angle", [1.57, -1.57, 3.5])
    def test_spin_turns_by_its_angle(self, ctx: bh.Context, angle: float) -> None:
        """In the open a spin turns in place by its angle, either way and beyond half a turn."""
        start = (0.0, 0.0, 0.3)
        out, pose, _ = run(bh.Spin(angle), ctx, start)
        assert out.status is bh.Status.SUCCESS, out
        assert abs(wrap(pose[2] - start[2] - angle)) < bh.SPIN_TOLERANCE + 0.01
        assert math.dist(pose[:2], start[:2]) < 1e-9

    def test_spin_fails_at_once_when_its_sweep_is_blocked(self, ctx: bh.Context) -> None:
        """Beside the home wall, where the rear would swing into it, a spin fails without moving."""
        pose = (HOME_WALL + 0.20, 0.0, math.pi / 2)
        assert not ctx.checker.rotation_free(pose, 1.57) and not ctx.checker.rotation_free(pose, -1.57)
        b = bh.Spin(1.57)
        b.start(ctx, 0.0, pose)
        out = b.step(ctx, 0.0, pose)
        assert out.status is bh.Status.FAILURE and "blocked" in out.detail
        assert (out.command.linear, out.command.angular) == (0.0, 0.0)

    def test_spin_either_way_turns_the_other_way_when_one_is_blocked(self, ctx: bh.Context) -> None:
        """The navigation tree's spin turns the free way when the asked one is blocked."""
        pose = (HOME_WALL + 0.25, 0.0, math.pi / 2)
        free = [a for a in (1.57, -1.57) if ctx.checker.rotation_free(pose, a)]
        assert len(free) == 1, free  # the precondition: exactly one way is free
        out, end, _ = run(bh.Spin(-free[0], either_way=True), ctx, pose)
        assert out.status is bh.Status.SUCCESS
        assert abs(wrap(end[2] - pose[2] - free[0])) < 0.06

    def test_spin_fails_when_its_time_allowance_runs_out(self, ctx: bh.Context) -> None:
        """A spin slower than its time allowance fails, saying so."""
        out, pose, t = run(bh.Spin(3.0, time_allowance=0.5), ctx, (0.0, 0.0, 0.0))
        assert out.status is bh.Status.FAILURE and out.timed_out and "time allowance" in out.detail
        assert 0.5 < t < 0.6 and abs(pose[2]) < 3.0

    def test_backup_drives_back_by_its_distance(self, ctx: bh.Context) -> None:
        """Nav2's default tree's back-up: 0.30 m straight back at 0.05 m/s, about 6 s."""
        start = (0.0, 0.0, 0.5)
        out, pose, t = run(bh.BackUp(0.30, 0.05), ctx, start)
        assert out.status is bh.Status.SUCCESS
        back = -((pose[0] - start[0]) * math.cos(0.5) + (pose[1] - start[1]) * math.sin(0.5))
        assert 0.299 <= back <= 0.31 and abs(pose[2] - 0.5) < 1e-9
        assert 5.9 <= t <= 6.1

    def test_backup_fails_at_once_with_a_wall_behind(self, ctx: bh.Context) -> None:
        """With the rear 0.03 m from the home wall a back-up fails before moving."""
        pose = (HOME_WALL + REAR + 0.03, 0.0, 0.0)
        b = bh.BackUp(0.30, 0.05)
        b.start(ctx, 0.0, pose)
        out = b.step(ctx, 0.0, pose)
        assert out.status is bh.Status.FAILURE and "behind" in out.detail
        assert out.command.linear == 0.0

    def test_backup_needs_its_whole_stretch_free(self, ctx: bh.Context) -> None:
        """With the wall 0.25 m behind the rear, a 0.30 m back-up fails at once and a 0.10 m one succeeds."""
        pose = (HOME_WALL + REAR + 0.25, 0.0, 0.0)
        out, end, _ = run(bh.BackUp(0.30, 0.05), ctx, pose)
        assert out.status is bh.Status.FAILURE and end == pose
        out, end, _ = run(bh.BackUp(0.10, 0.05), ctx, pose)
        assert out.status is bh.Status.SUCCESS and ctx.checker.pose_free(end)
        assert 0.099 <= pose[0] - end[0] <= 0.11

    def test_backup_stops_and_fails_when_something_appears_behind(self, ctx: bh.Context) -> None:
        """An obstacle the lidar shows 0.05 m behind the rear mid-way stops the back-up, which fails."""
        b = bh.BackUp(0.30, 0.05)
        pose: Pose2 = (0.0, 0.0, 0.0)
        b.start(ctx, 0.0, pose)
        for k in range(20):  # 1 s: 0.05 m
            out = b.step(ctx, k * DT, pose)
            assert out.status is bh.Status.RUNNING and out.command.linear == -0.05
            pose = (pose[0] - 0.05 * DT, 0.0, 0.0)
        ctx.checker.set_scan_points(np.array([[pose[0] - REAR - 0.05, 0.0]]))
        out = b.step(ctx, 1.0, pose)
        assert out.status is bh.Status.FAILURE and "blocked" in out.detail and out.command.linear == 0.0

    def test_drive_on_heading_drives_ahead_and_refuses_a_wall(self, ctx: bh.Context) -> None:
        """Drive-on-heading goes 0.15 m ahead in the open; facing the home wall up close it fails."""
        out, pose, _ = run(bh.DriveOnHeading(0.15, 0.025), ctx, (0.0, 0.0, 0.0))
        assert out.status is bh.Status.SUCCESS and 0.149 <= pose[0] <= 0.16
        facing = (HOME_WALL + 0.2, 0.0, math.pi)
        out, end, _ = run(bh.DriveOnHeading(0.3, 0.1), ctx, facing)
        assert out.status is bh.Status.FAILURE and "ahead" in out.detail
        assert ctx.checker.pose_free(end)

    def test_wait_stands_still_for_its_duration(self, ctx: bh.Context) -> None:
        """A wait commands (0, 0) and succeeds after its duration."""
        out, pose, t = run(bh.Wait(5.0), ctx, (0.0, 0.0, 0.0))
        assert out.status is bh.Status.SUCCESS and t == pytest.approx(5.0) and pose == (0.0, 0.0, 0.0)

    def test_clear_costmap_forgets_the_obstacle_layer(self, ctx: bh.Context) -> None:
        """Clear-costmap drops the obstacle layer's marks at once and keeps the static map."""
        ctx.costmap.obstacles[60, 60] = True
        ctx.costmap._recompute()
        static = int(np.count_nonzero(ctx.costmap.static_lethal))
        b = bh.ClearCostmap()
        b.start(ctx, 0.0, (0.0, 0.0, 0.0))
        assert b.step(ctx, 0.0, (0.0, 0.0, 0.0)).status is bh.Status.SUCCESS
        assert ctx.costmap.cost[60, 60] != LETHAL and not ctx.costmap.obstacles.any()
        assert int(np.count_nonzero(ctx.costmap.static_lethal)) == static > 0


class Scripted(py_trees.behaviour.Behaviour):
    """A leaf that ends with the next of its scripted statuses each time it runs, and logs its starts."""

    def __init__(self, name: str, script: list[TreeStatus], log: list[str]) -> None:
        super().__init__(name)
        self.script = script
        self.log = log

    def initialise(self) -> None:
        self.log.append(self.name)

    def update(self) -> TreeStatus:
        return self.script.pop(0) if self.script else TreeStatus.FAILURE


def scripted(
    description: object, scripts: dict[str, list[TreeStatus]], retries: int = 6
) -> tuple[py_trees.behaviour.Behaviour, list[str]]:
    log: list[str] = []

    def leaf(name: str, values: Mapping[str, float]) -> py_trees.behaviour.Behaviour:
        return Scripted(name, scripts.setdefault(name, []), log)

    return bt.build(description, leaf, retries), log


S, F, R = TreeStatus.SUCCESS, TreeStatus.FAILURE, TreeStatus.RUNNING


class TestTrees:
    def test_the_default_tree_recovers_in_nav2s_order_and_aborts_after_six(self) -> None:
        """Nav2's default tree: navigate, then clear, spin, wait, back up in turn, and FAILURE at the
        7th failure of navigate (number_of_retries 6)."""
        root, log = scripted(bt.TREES[bt.NAV2_DEFAULT], {n: [S] * 9 for n in bt.LEAF_ARGS if n != "navigate"})
        for _ in range(20):
            root.tick_once()
            if root.status is not TreeStatus.RUNNING:
                break
        assert root.status is TreeStatus.FAILURE
        assert log == ["navigate", "clear_costmap", "navigate", "spin", "navigate", "wait", "navigate", "backup",
                       "navigate", "clear_costmap", "navigate", "spin", "navigate"]  # fmt: skip

    def test_round_robin_hands_a_failed_recovery_to_the_next_and_a_running_one_holds(self) -> None:
        """A blocked spin hands over to wait in the same tick; a running wait holds the tree RUNNING;
        navigate succeeding ends the tree with SUCCESS."""
        root, log = scripted(bt.TREES[bt.NAV2_DEFAULT], {"navigate": [F, F, S], "clear_costmap": [S], "spin": [F],
                                                          "wait": [R, S]})  # fmt: skip
        root.tick_once()  # a recovery that succeeds goes back to navigate in the same tick
        assert root.status is TreeStatus.RUNNING and log == ["navigate", "clear_costmap", "navigate", "spin", "wait"]
        root.tick_once()
        assert root.status is TreeStatus.SUCCESS and log[5:] == ["navigate"]

    def test_a_recovery_tree_fails_when_a_whole_round_fails(self) -> None:
        """When every recovery of the round fails the tree fails without retrying navigate."""
        root, log = scripted(bt.TREES["no_backup"], {n: [F] for n in bt.LEAF_ARGS})
        root.tick_once()
        assert root.status is TreeStatus.FAILURE
        assert log == ["navigate", "clear_costmap", "spin", "wait"]

    def test_a_description_s_own_retries_win(self) -> None:
        """`retries` in the description bounds the recoveries, whatever the navigator's default."""
        description = {"recovery": {"retries": 2, "children": ["navigate", "wait"]}}
        root, log = scripted(description, {"wait": [S] * 5})
        root.tick_once()
        assert root.status is TreeStatus.FAILURE and log.count("wait") == 2

    @pytest.mark.parametrize(("description", "message"), [
        ({"recovery": {"children": ["navigate", {"round_robin": ["spinn"]}]}},
         "tree.recovery.children[1].round_robin[0]: unknown node 'spinn'"),
        ({"recovery": {"children": ["navigate"]}}, "tree.recovery.children: must be a list of two nodes"),
        ({"recovery": {"retries": -1, "children": ["navigate", "wait"]}}, "tree.recovery.retries: must be an integer"),
        ({"sequence": ["navigate", {"backup": {"distance": 9.0}}]}, "tree.sequence[1].backup.distance: must be within"),
        ({"sequence": ["navigate", {"spin": {"speed": 1.0}}]}, "tree.sequence[1].spin: unknown value 'speed'"),
        ({"fallback": []}, "tree.fallback: must be a non-empty list"),
        ({"round_robin": ["spin", "wait"]}, "tree: a navigation tree needs a 'navigate' leaf"),
        (["navigate"], "tree: a node is a leaf's name or a mapping of one node kind"),
    ])  # fmt: skip
    def test_a_bad_description_is_refused_naming_the_node(self, description: object, message: str) -> None:
        """A malformed tree is refused with TreeError naming the node and what is wrong."""
        with pytest.raises(bt.TreeError) as exc:
            bt.validate(description)
        assert message in str(exc.value)

    def test_the_parameters_choose_a_tree_per_behaviour(self) -> None:
        """by_behaviour maps tags to trees; every other tag gets the default; `custom` is a JSON tree."""
        params = bt.TreeParams(by_behaviour="SEARCH=no_backup, HOME=custom",
                               custom='{"recovery": {"retries": 1, "children": ["navigate", "wait"]}}')  # fmt: skip
        assert bt.choose(params, "SEARCH") == ("no_backup", bt.TREES["no_backup"])
        assert bt.choose(params, "HOME") == ("custom", {"recovery": {"retries": 1, "children": ["navigate", "wait"]}})
        assert bt.choose(params, "ITEM")[0] == bt.NAV2_DEFAULT
        assert bt.choose(params, "")[0] == bt.NAV2_DEFAULT

    @pytest.mark.parametrize(("name", "value", "message"), [
        ("behaviour_trees.default", "nope", "nav_planner.behaviour_trees.default: unknown tree 'nope'"),
        ("behaviour_trees.by_behaviour", "SEARCH=nope", "behaviour_trees.by_behaviour[SEARCH]: unknown tree 'nope'"),
        ("behaviour_trees.by_behaviour", "SEARCH", "behaviour_trees.by_behaviour: 'SEARCH' is not TAG=tree"),
        ("behaviour_trees.custom", "{not json", "behaviour_trees.custom: not JSON"),
        ("behaviour_trees.custom", '{"sequence": ["wait"]}', "behaviour_trees.custom: a navigation tree needs a 'navigate'"),
    ])  # fmt: skip
    def test_a_bad_tree_parameter_is_refused_live(self, name: str, value: str, message: str) -> None:
        """param/set of a tree that does not exist or a malformed one is refused, the message naming it."""
        server = ParamServer(nav_params.SECTION, nav_params.Section())
        server.watch(lambda section: nav_params.live_update(NavigatorParams(), section) and None)
        reply = server.set(ParamSet(name=name, value=value))
        assert not reply.accepted and message in reply.reason, reply.reason
        assert server.current == nav_params.Section()

    def test_a_good_tree_parameter_reaches_the_navigator(self) -> None:
        """A live set of by_behaviour changes which tree the next goal gets."""
        section = nav_params.Section.model_validate({"behaviour_trees": {"by_behaviour": "SEARCH=no_recovery"}})
        assert nav_params.tree_problem(section) is None
        params = nav_params.navigator_params(section)
        assert bt.choose(params.trees, "SEARCH")[0] == "no_recovery"


def walled_sim(trees: bt.TreeParams | None = None, behaviour: str = "") -> KinematicSim:
    params = NavigatorParams(trees=trees or bt.TreeParams())
    sim = KinematicSim(nav=Navigator(Costmap(world.occupancy_grid()), params=params), extra=list(WALLED))
    assert sim.goal(GoalSpec("walled", -2.0, 0.0, None, 0.1, behaviour=behaviour))
    return sim


def recoveries(notes: list[str]) -> list[str]:
    """The behaviours the tree started as recoveries, in order ("recovery 3/6: wait (...)" -> wait)."""
    return [n.split(": ", 1)[1].split(" ", 1)[0] for n in notes if n.startswith("recovery ") and "/" in n.split(":")[0]]


class TestNavigatorTrees:
    def test_an_enclosed_goal_runs_the_default_recoveries_and_aborts_after_six(self) -> None:
        """Walled in by boxes only the lidar sees, the robot recovers in Nav2's order (a blocked one
        handing over to the next), six times, then the goal ends ABORTED FAILED_TO_MAKE_PROGRESS."""
        sim = walled_sim()
        final = sim.run(300.0)
        assert final is not None and (final.state, final.reason) == (NavState.ABORTED, NavReason.FAILED_TO_MAKE_PROGRESS)
        numbered = [n for n in sim.notes if n.startswith("recovery ") and "/6:" in n]
        assert [n.split(":")[0] for n in numbered][:1] == ["recovery 1/6"]
        assert numbered[-1].startswith("recovery 6/6")
        # Round robin: each recovery started is the one after the previous, a failed one included
        # (it hands over to the next in the same tick).
        started = recoveries(sim.notes)
        cycle = ["clear_costmap", "spin", "wait", "backup"]
        assert len(started) >= 6 and started == [cycle[i % 4] for i in range(len(started))]
        assert "6 recoveries did not help" in final.detail and "nav2_default" in final.detail
        assert sim.min_clearance > 0.0

    def test_a_search_goal_gets_its_own_tree(self) -> None:
        """With SEARCH mapped to no_backup a search goal never backs up and a goal of another tag
        runs the default tree; with no_recovery it aborts at its first failure."""
        trees = bt.TreeParams(by_behaviour="SEARCH=no_backup,EXPLORE=no_recovery")
        sim = walled_sim(trees, "SEARCH")
        assert sim.nav.active is not None and sim.nav.active.tree_name == "no_backup"
        final = sim.run(300.0)
        assert final is not None and final.state is NavState.ABORTED
        assert "backup" not in recoveries(sim.notes) and len(recoveries(sim.notes)) >= 6
        assert walled_sim(trees, "ITEM").nav.active.tree_name == bt.NAV2_DEFAULT  # type: ignore[union-attr]
        sim = walled_sim(trees, "EXPLORE")
        final = sim.run(300.0)
        assert final is not None and final.reason is NavReason.FAILED_TO_MAKE_PROGRESS
        assert recoveries(sim.notes) == [] and "no_recovery" in final.detail

    def test_an_open_goal_needs_no_recovery(self) -> None:
        """A plain goal in the open succeeds through the tree's navigate leaf alone."""
        sim = KinematicSim()
        sim.goal(GoalSpec("open", -1.0, 0.5, 0.0, 0.1))
        final = sim.run()
        assert final is not None and final.state is NavState.SUCCEEDED
        assert sim.recoveries == 0 and math.dist(sim.pose[:2], (-1.0, 0.5)) < 0.1


class TestBehaviourGoals:
    def test_a_spin_goal_turns_the_robot_and_succeeds(self) -> None:
        """A behaviour goal runs its behaviour alone: ACTIVE, the turn, SUCCEEDED."""
        sim = KinematicSim(pose=(-2.0, 0.0, 0.0))
        ok, _, events = sim.nav.accept_behaviour(BehaviourGoal("s1", "spin", (("angle", -1.57),)), 0.0)
        assert ok and [e.state for e in events] == [NavState.ACTIVE]
        final = sim.run(20.0)
        assert final is not None and final.state is NavState.SUCCEEDED and final.goal_id == "s1"
        assert abs(wrap(sim.pose[2] + 1.57)) < 0.06

    def test_a_backup_goal_backs_up_with_the_navigators_values(self) -> None:
        """A back-up goal without values backs up Nav2's default tree's 0.30 m."""
        sim = KinematicSim(pose=(-2.0, 0.0, 0.0))
        assert sim.nav.accept_behaviour(BehaviourGoal("b1", "backup"), 0.0)[0]
        final = sim.run(20.0)
        assert final is not None and final.state is NavState.SUCCEEDED
        assert -2.31 <= sim.pose[0] <= -2.299

    def test_a_blocked_backup_goal_aborts_without_moving(self) -> None:
        """Against the home wall a back-up goal ends ABORTED FAILED_TO_MAKE_PROGRESS with the reason."""
        sim = KinematicSim(pose=(HOME_WALL + REAR + 0.03, 0.0, 0.0))
        assert sim.nav.accept_behaviour(BehaviourGoal("b2", "backup"), 0.0)[0]
        final = sim.run(5.0)
        assert final is not None and (final.state, final.reason) == (NavState.ABORTED, NavReason.FAILED_TO_MAKE_PROGRESS)
        assert "behind" in final.detail and sim.pose[0] == HOME_WALL + REAR + 0.03

    def test_behaviour_goals_wait_for_navigation_and_yield_to_it(self) -> None:
        """A behaviour goal is refused while a navigation goal is active; a navigation goal
        preempts a behaviour goal; a behaviour goal preempts an earlier one."""
        sim = KinematicSim()
        assert sim.goal(GoalSpec("g", -1.0, 0.0, None))
        ok, reason, _ = sim.nav.accept_behaviour(BehaviourGoal("w", "wait"), 0.0)
        assert not ok and "navigation goal g is active" in reason
        assert sim.nav.cancel("g")[0]
        assert sim.nav.accept_behaviour(BehaviourGoal("w1", "wait"), 0.0)[0]
        ok, _, events = sim.nav.accept_behaviour(BehaviourGoal("w2", "wait"), 0.0)
        assert ok and [(e.goal_id, e.state, e.reason) for e in events] == [
            ("w1", NavState.CANCELED, NavReason.PREEMPTED), ("w2", NavState.ACTIVE, NavReason.NONE)]
        ok, _, events = sim.nav.accept(GoalSpec("g2", -1.0, 0.0, None), 0.0)
        assert ok and (events[0].goal_id, events[0].reason) == ("w2", NavReason.PREEMPTED)
        assert sim.nav.task is None

    def test_the_estop_aborts_a_behaviour_goal(self) -> None:
        """An engaged e-stop stops a running spin and ends it ABORTED ESTOP."""
        sim = KinematicSim(pose=(-2.0, 0.0, 0.0))
        assert sim.nav.accept_behaviour(BehaviourGoal("s", "spin", (("angle", 3.0),)), 0.0)[0]
        for _ in range(5):
            assert sim.tick() is None
        sim.estop = True
        final = sim.tick()
        assert final is not None and (final.state, final.reason) == (NavState.ABORTED, NavReason.ESTOP)
        assert sim.nav.last_command.angular == 0.0

    @pytest.mark.parametrize(("goal", "message"), [
        (BehaviourGoal("x", "dance"), "unknown behaviour 'dance'"),
        (BehaviourGoal("x", "spin", (("time_allowance", 0.01),)), "request.spin.time_allowance: must be within 0.1..600"),
        (BehaviourGoal("x", "wait", (("angle", 1.0),)), "request.wait: unknown value 'angle'"),
    ])  # fmt: skip
    def test_bad_behaviour_goals_are_refused_with_a_reason(self, goal: BehaviourGoal, message: str) -> None:
        """An unknown behaviour or a value out of its range is refused, the reason naming it."""
        nav = Navigator(Costmap(world.occupancy_grid()))
        ok, reason, events = nav.accept_behaviour(goal, 0.0)
        assert not ok and message in reason and events == []
