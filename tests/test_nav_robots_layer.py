"""The costmap layer of the other robots (issue 16 item 6): the pure layer and its costmap merge,
the planner steering around a robot that only the bus shows, the service's choice of which plans
count, and end to end: a real nav planner plans around a robot announced on the bus that the
simulator does not have (so its lidar cannot see it)."""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from test_nav_integration import Stack

from bus_schema import keys, world
from bus_schema.bus import Bus
from bus_schema.messages import NavGoal, NavPlan, NavState, NavStatus, RobotPose
from bus_schema.stamped import StampedHistory
from services.nav.costmap import INSCRIBED, LETHAL, Costmap
from services.nav.planner import Planner
from services.nav.robots_layer import OtherRobot, RobotsLayer, RobotsLayerParams, plan_ahead
from services.nav_planner.service import NavPlannerService

START = (-3.5, 0.0)  # robot1's start in a one-robot mission
GOAL = (-1.0, 0.0)  # straight ahead of it: the static plan runs along y = 0
PHANTOM = (-2.25, 0.0)  # another robot halfway, on that line


def _costmap() -> Costmap:
    return Costmap(world.occupancy_grid(True))


def _cost(cm: Costmap, x: float, y: float) -> int:
    r, c = cm.cell_of(x, y)
    return int(cm.cost[r, c])


class TestLayer:
    def test_a_footprint_is_inscribed_within_two_radii_inflated_beyond_and_never_lethal(self) -> None:
        cm = _costmap()
        layer = RobotsLayer(cm).costs([OtherRobot("robot2", *PHANTOM)])
        assert layer.max() == INSCRIBED and not (layer == LETHAL).any()
        reach = 0.22 + cm.params.inscribed_radius
        res = cm.resolution
        rows, cols = np.nonzero(layer)
        cx = cm.origin[0] + (cols + 0.5) * res
        cy = cm.origin[1] + (rows + 0.5) * res
        d = np.hypot(cx - PHANTOM[0], cy - PHANTOM[1])
        assert d.max() <= 0.22 + cm.params.inflation_radius + 1e-9  # nothing beyond the inflation radius
        inside = np.hypot(cx - PHANTOM[0], cy - PHANTOM[1]) < reach - res
        assert (layer[rows[inside], cols[inside]] == INSCRIBED).all()
        # Outside the inscribed zone the cost falls with the distance.
        ring = [_layer_at(cm, layer, PHANTOM[0] + dx, PHANTOM[1]) for dx in (0.5, 0.6, 0.7)]
        assert INSCRIBED > ring[0] > ring[1] > ring[2] > 0, ring

    def test_the_merge_keeps_clearance_and_equals_a_full_recompute(self) -> None:
        cm = _costmap()
        clearance = cm.clearance.copy()
        layer = RobotsLayer(cm)
        rng = np.random.default_rng(7)
        for _ in range(20):
            others = [OtherRobot(f"robot{i}", float(rng.uniform(-3.5, 3.5)), float(rng.uniform(-2.5, 2.5))) for i in (2, 3)]
            cm.set_robots(layer.costs(others))
            full = cm._costs(cm.clearance, cm.lethal, cm._keep_out_mask, cm.robots)
            assert np.array_equal(cm.cost, full)
        assert np.array_equal(cm.clearance, clearance)
        version = cm.version
        cm.set_robots(cm.robots.copy())  # the same layer: nothing to do
        assert cm.version == version
        cm.set_robots(np.zeros_like(cm.robots))
        assert np.array_equal(cm.cost, _costmap().cost)

    def test_the_plan_band_covers_the_stretch_ahead_falling_to_zero(self) -> None:
        cm = _costmap()
        p = RobotsLayerParams(plan_horizon=1.0, plan_cost=120)
        plan = np.column_stack([np.linspace(-3.0, 1.0, 81), np.full(81, -1.8)])  # west to east along y = -1.8
        layer = RobotsLayer(cm, p).costs([OtherRobot("robot2", -2.0, -1.8, plan)])
        ahead = [_layer_at(cm, layer, -2.0 + s, -1.8) for s in (0.8, 0.9, 0.95)]
        assert ahead[0] > ahead[1] > ahead[2] > 0, ahead
        assert _layer_at(cm, layer, -2.0 + 1.5, -1.8) == 0  # past the horizon and two body radii (and the footprint)
        behind = _layer_at(cm, layer, -2.0 - 0.8, -1.8)  # the stretch already driven: only the footprint's tail
        assert behind == _layer_at(cm, RobotsLayer(cm, p).costs([OtherRobot("robot2", -2.0, -1.8)]), -2.8, -1.8)
        assert _layer_at(cm, layer, -1.2, -1.8 + 0.5) == 0  # beyond two body radii of the stretch
        stale = RobotsLayer(cm, p).costs([OtherRobot("robot2", -2.0, -1.0, plan)])  # 0.8 m off its plan
        assert np.array_equal(stale, RobotsLayer(cm, p).costs([OtherRobot("robot2", -2.0, -1.0)]))

    def test_the_band_equals_every_cell_of_its_window_against_every_point(self) -> None:
        """The band's per-point squares give the values of the plain rule (each cell of the window
        round the stretch: the largest weight of the points closer than `reach`), edges of the map
        included."""
        cm = _costmap()
        layer = RobotsLayer(cm)
        rng = np.random.default_rng(3)
        reach = 0.44
        for _ in range(60):
            x, y = rng.uniform(-4.7, 3.9), rng.uniform(-3.6, 3.6)
            heading, length = rng.uniform(-math.pi, math.pi), rng.uniform(0.1, 1.5)
            s = np.arange(0.0, length, cm.resolution)
            pts = np.column_stack([x + np.cos(heading) * s, y + np.sin(heading) * s])
            weights = 120.0 * (1.0 - s / 1.5)
            out = np.zeros((cm.height, cm.width), dtype=np.uint8)
            layer._stamp_band(out, pts, reach, weights)
            rows, cols = np.mgrid[0 : cm.height, 0 : cm.width]
            cx = cm.origin[0] + (cols + 0.5) * cm.resolution
            cy = cm.origin[1] + (rows + 0.5) * cm.resolution
            d = np.hypot(cx[..., None] - pts[:, 0], cy[..., None] - pts[:, 1])
            expected = np.where(d < reach, weights, 0.0).max(axis=2).astype(np.uint8)
            assert np.array_equal(out, expected)

    def test_the_band_decides_pairs_at_the_reach_itself_as_the_plain_rule(self) -> None:
        """Points on cell centres and a reach of whole cells put many cell centres at the reach
        itself, where squared distances and `hypot` may round apart: the band must decide them as
        `hypot(dx, dy) < reach` does."""
        cm = _costmap()
        layer = RobotsLayer(cm)
        rows, cols = np.mgrid[0 : cm.height, 0 : cm.width]
        cx = cm.origin[0] + (cols + 0.5) * cm.resolution
        cy = cm.origin[1] + (rows + 0.5) * cm.resolution
        for reach_cells, (row, col) in ((5, (40, 50)), (8, (70, 90)), (3, (0, 0))):
            reach = reach_cells * cm.resolution
            pts = np.asarray([cm.centre_of(row, col + k) for k in range(6)])
            weights = np.linspace(120.0, 20.0, len(pts))
            out = np.zeros((cm.height, cm.width), dtype=np.uint8)
            layer._stamp_band(out, pts, reach, weights)
            d = np.hypot(cx[..., None] - pts[:, 0], cy[..., None] - pts[:, 1])
            expected = np.where(d < reach, weights, 0.0).max(axis=2).astype(np.uint8)
            assert np.isclose(d, reach, rtol=1e-9, atol=0.0).any()  # the case this test is about
            assert np.array_equal(out, expected)

    def test_plan_ahead(self) -> None:
        plan = np.asarray([(0.0, 0.0), (1.0, 0.0), (1.0, 1.0)])
        pts, s = plan_ahead(plan, (0.5, 0.0), horizon=1.0, max_offset=0.5, step=0.25)
        assert np.allclose(s, [0.0, 0.25, 0.5, 0.75, 1.0])
        assert np.allclose(pts[-1], (1.0, 0.5))  # round the corner
        assert len(plan_ahead(plan, (0.5, 2.0), horizon=1.0, max_offset=0.5, step=0.25)[0]) == 0
        assert len(plan_ahead(None, (0.5, 0.0), horizon=1.0, max_offset=0.5, step=0.25)[0]) == 0

    def test_disabled_draws_nothing(self) -> None:
        cm = _costmap()
        layer = RobotsLayer(cm, RobotsLayerParams(enabled=False)).costs([OtherRobot("robot2", *PHANTOM)])
        assert not layer.any()


def _layer_at(cm: Costmap, layer: np.ndarray, x: float, y: float) -> int:
    r, c = cm.cell_of(x, y)
    return int(layer[r, c])


class TestPlanner:
    def test_a_plan_goes_round_another_robot_in_its_way(self) -> None:
        cm = _costmap()
        planner = Planner(cm)
        straight = planner.plan(START, GOAL, 0.25)
        assert straight.ok
        assert np.hypot(*(straight.points - PHANTOM).T).min() < 0.05  # the precondition: right through it
        cm.set_robots(RobotsLayer(cm).costs([OtherRobot("robot2", *PHANTOM)]))
        around = planner.plan(START, GOAL, 0.25)
        assert around.ok
        assert np.hypot(*(around.points - PHANTOM).T).min() > 0.22 + cm.params.inscribed_radius - cm.resolution

    def test_a_robot_inside_anothers_zone_can_still_plan_out(self) -> None:
        cm = _costmap()
        cm.set_robots(RobotsLayer(cm).costs([OtherRobot("robot2", START[0] + 0.3, START[1])]))
        assert _cost(cm, *START) == INSCRIBED
        plan = Planner(cm).plan(START, (-3.5, -1.5), 0.25)
        assert plan.ok, plan.detail


@dataclass
class _Env:
    key: str
    msg: object


@dataclass
class _FakeLatest:
    """What StampedHistory reads of a subscription: the samples so far and its update hooks."""

    on_update: list = field(default_factory=list)  # type: ignore[type-arg]

    def by_key(self) -> dict[str, object]:
        return {}

    def put(self, key: str, msg: object) -> None:
        for hook in self.on_update:
            hook(_Env(key, msg))


class TestWhichPlansCount:
    """The service's `_other_robots`: a plan counts while the goal it was made for is ACTIVE, and
    other loops' outputs count only when stamped before the tick."""

    @pytest.fixture
    def service(self):  # type: ignore[no-untyped-def]
        svc = NavPlannerService.__new__(NavPlannerService)  # no bus: only the layer's inputs
        svc.robot = "robot1"
        svc.robots_layer = RobotsLayer(_costmap())
        subs = (_FakeLatest(), _FakeLatest(), _FakeLatest())
        svc.others = tuple(StampedHistory(s, strict=strict) for s, strict in zip(subs, (False, True, True), strict=True))  # type: ignore[arg-type]
        svc.subs = subs
        return svc

    def test_plans_of_active_goals_only_and_strictly_before_the_tick(self, service) -> None:  # type: ignore[no-untyped-def]
        poses, plans, statuses = service.subs
        pose = RobotPose(stamp=1.0, x=-2.0, y=0.0, yaw=0.0)
        poses.put("robot2/pose_10hz", pose)
        poses.put("robot1/pose_10hz", pose)  # its own: never a layer input
        plan = NavPlan(stamp=1.0, goal_id="g1", points=[(-2.0, 0.0), (-1.0, 0.0)])
        plans.put("robot2/nav/plan", plan)
        statuses.put("robot2/nav/status", NavStatus(stamp=1.0, goal_id="g1", state=NavState.ACTIVE))
        at_1 = service._other_robots(1.0)
        assert [(n, p is None) for n, _, p in at_1] == [("robot2", True)]  # stamped at the tick: not yet
        at_105 = service._other_robots(1.05)
        assert [(n, p) for n, _, p in at_105] == [("robot2", plan)]
        statuses.put("robot2/nav/status", NavStatus(stamp=1.1, goal_id="g1", state=NavState.SUCCEEDED))
        assert service._other_robots(1.15)[0][2] is None  # its goal ended
        statuses.put("robot2/nav/status", NavStatus(stamp=1.2, goal_id="g2", state=NavState.ACTIVE))
        assert service._other_robots(1.25)[0][2] is None  # a new goal: g1's plan is void
        assert service._other_robots(2.5) == []  # no pose for over pose_max_age (1 s)


@pytest.mark.slow
async def test_a_real_planner_plans_round_a_robot_only_the_bus_shows(bus: Bus, proc_env: dict[str, str], tmp_path: Path) -> None:
    """A one-robot mission (real router, simulator, pose service and nav planner). `robot2` does not
    exist in the simulator, so robot1's lidar cannot see it, but its 10 Hz pose is on the bus, on
    robot1's straight route: robot1's plan goes round it (by two body radii), and robot1 reaches the
    goal without contact. The phantom's pose is stamped 0 and kept alive by a long pose_max_age."""
    params = tmp_path / "params.yaml"
    params.write_text("nav_planner:\n  robots_layer:\n    pose_max_age: 60.0\n", encoding="utf-8")
    stack = Stack(bus, dict(proc_env, AURO_PARAMS=str(params)), tmp_path, 1)
    announcer: asyncio.Task[None] | None = None
    try:
        await stack.start()
        phantom = RobotPose(stamp=0.0, x=PHANTOM[0], y=PHANTOM[1], yaw=math.pi / 2)

        async def announce() -> None:  # the same pose again and again: one sample lost under load changes nothing
            while True:
                bus.publish(keys.pose_10hz("robot2"), phantom)
                await asyncio.sleep(0.1)

        announcer = asyncio.create_task(announce())
        await asyncio.sleep(1.0)  # the planner drains it at its next ticks
        goal = NavGoal(goal_id="past-phantom", x=GOAL[0], y=GOAL[1], yaw=None, xy_tolerance=0.15, time_limit=60.0)
        assert (await stack.goal("robot1", goal)).accepted
        env = await stack.plans["robot1"].recv(60)
        assert env.msg.goal_id == "past-phantom"
        pts = np.asarray(env.msg.points)
        closest = float(np.hypot(*(pts - PHANTOM).T).min())
        print(f"[robots-layer] robot1's plan passes {closest:.3f} m from the phantom's centre")
        assert closest > 0.22 + 0.22 - 0.05, closest
        final = await stack.final("robot1", "past-phantom", 120)
        assert final.state is NavState.SUCCEEDED, final
        assert stack.watch["robot1"].collisions == 0
    finally:
        if announcer is not None:
            announcer.cancel()
        codes = stack.stop()
    assert all(c in (0, -15) for c in codes), codes

