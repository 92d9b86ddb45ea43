"""The cmd_vel chain after the navigator: the velocity smoother and the collision monitor (issue 16
item 3), as pure modules, and their parameters."""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml

from bus_schema import params as bp
from bus_schema import world
from bus_schema.messages import ParamSet
from services.nav.collision_monitor import Action, CollisionMonitor, MonitorParams, scan_points, zone
from services.nav.smoother import SmootherParams, VelocitySmoother
from services.nav_planner import params as nav_params

DT = 1.0 / world.NAV_CONTROL_RATE
FRONT = world.BODY_OFFSET_X + world.BODY_SIZE[0] / 2  # the body's front face, robot frame [m]
BACK = world.BODY_OFFSET_X - world.BODY_SIZE[0] / 2
SIDE = world.BODY_SIZE[1] / 2


def run(smoother: VelocitySmoother, commands: list[tuple[float, float]]) -> list[tuple[float, float]]:
    return [smoother.step(v, w, DT) for v, w in commands]


class TestSmoother:
    def test_defaults_are_the_robots_limits_and_nav2s_accelerations(self) -> None:
        """Velocity bounds are the robot's; accelerations are Nav2's velocity_smoother defaults."""
        p = SmootherParams()
        assert (p.max_linear, p.max_angular) == (world.MAX_LINEAR, world.MAX_ANGULAR)
        assert (p.max_linear_accel, p.max_linear_decel, p.max_angular_accel, p.max_angular_decel) == (2.5, 2.5, 3.2, 3.2)
        assert (p.linear_deadband, p.angular_deadband, p.max_linear_jerk) == (0.0, 0.0, 0.0)

    def test_acceleration_is_bounded_per_tick(self) -> None:
        """From rest, each tick's change is at most accel x dt per axis, until the target is reached."""
        out = run(VelocitySmoother(), [(0.26, 1.5)] * 10)
        prev = (0.0, 0.0)
        for v, w in out:
            assert v - prev[0] <= 2.5 * DT + 1e-12
            assert w - prev[1] <= 3.2 * DT + 1e-12
            prev = (v, w)
        assert out[0] == pytest.approx((2.5 * DT, 3.2 * DT))
        assert out[-1] == pytest.approx((0.26, 1.5))

    def test_velocity_is_clamped(self) -> None:
        """A command beyond the robot's limits is sent at the limit."""
        smoother = VelocitySmoother(SmootherParams(max_linear_accel=20.0, max_angular_accel=50.0))
        out = run(smoother, [(1.0, -5.0)] * 5)
        assert out[-1] == pytest.approx((world.MAX_LINEAR, -world.MAX_ANGULAR))

    def test_deceleration_and_reversal_use_the_decel_bound(self) -> None:
        """Slowing down, and crossing zero to reverse, change by at most decel x dt per tick."""
        smoother = VelocitySmoother(SmootherParams(max_linear_decel=1.0))
        smoother.reset(0.2, 0.0)
        out = run(smoother, [(-0.2, 0.0)] * 3)
        assert [v for v, _ in out] == pytest.approx([0.15, 0.10, 0.05])

    def test_a_stop_goes_out_at_once(self) -> None:
        """(0, 0) (e-stop, hold, aborted goal) reaches the wheels in the same tick and resets the ramp."""
        smoother = VelocitySmoother()
        run(smoother, [(0.26, 1.0)] * 10)
        assert smoother.step(0.0, 0.0, DT) == (0.0, 0.0)
        assert smoother.step(0.26, 0.0, DT) == pytest.approx((2.5 * DT, 0.0))

    def test_jerk_bounds_the_change_of_acceleration(self) -> None:
        """With a jerk bound, acceleration builds by at most jerk x dt per tick, eases off ahead of
        the target (within a tick's discretisation) and the velocity never passes it."""
        smoother = VelocitySmoother(SmootherParams(max_linear_jerk=10.0))
        out = [0.0] + [v for v, _ in run(smoother, [(0.26, 0.1)] * 30)]
        accels = np.concatenate([[0.0], np.diff(out) / DT])
        jerks = np.diff(accels) / DT
        assert jerks[0] == pytest.approx(10.0)
        assert np.all(jerks <= 10.0 + 1e-9)
        assert np.all(jerks >= -1.25 * 10.0)
        assert np.all(accels <= 2.5 + 1e-9)
        assert max(out) <= 0.26 + 1e-12
        assert out[-1] == pytest.approx(0.26)

    def test_deadband_zeroes_small_outputs(self) -> None:
        """An output under the deadband is sent as 0; above it, unchanged."""
        smoother = VelocitySmoother(SmootherParams(linear_deadband=0.05, angular_deadband=0.1))
        assert smoother.step(0.03, 0.05, DT) == (0.0, 0.0)
        assert smoother.step(0.2, 0.5, DT) == pytest.approx((0.03 + 2.5 * DT, 0.05 + 3.2 * DT))

    def test_disabled_passes_commands_through(self) -> None:
        smoother = VelocitySmoother(SmootherParams(enabled=False))
        assert smoother.step(0.26, -1.82, DT) == (0.26, -1.82)

    def test_observe_restarts_the_ramp_from_what_was_published(self) -> None:
        """After the monitor cut the output to 0, the next tick ramps from 0, it does not jump back."""
        smoother = VelocitySmoother()
        run(smoother, [(0.26, 0.0)] * 10)
        smoother.observe(0.0, 0.0)
        assert smoother.step(0.26, 0.0, DT) == pytest.approx((2.5 * DT, 0.0))


def points(*xy: tuple[float, float]) -> np.ndarray:
    return np.array(xy, dtype=np.float64).reshape(-1, 2)


class TestCollisionMonitor:
    def test_a_point_ahead_in_the_stop_zone_stops_forward_motion(self) -> None:
        """Forward linear goes to 0; rotation that keeps the body off the point stays."""
        verdict = CollisionMonitor().apply(0.2, 0.5, points((FRONT + 0.03, 0.0)))
        assert verdict.action is Action.STOP
        assert (verdict.linear, verdict.angular) == (0.0, 0.5)

    def test_backing_away_from_a_point_ahead_is_allowed(self) -> None:
        verdict = CollisionMonitor().apply(-0.1, 0.0, points((FRONT + 0.03, 0.0)))
        assert (verdict.linear, verdict.action) == (-0.1, Action.NONE)

    def test_a_point_behind_stops_backing(self) -> None:
        verdict = CollisionMonitor().apply(-0.1, 0.0, points((BACK - 0.03, 0.05)))
        assert (verdict.linear, verdict.action) == (0.0, Action.STOP)

    def test_a_rotation_that_would_sweep_a_corner_into_a_point_is_cut(self) -> None:
        """A point just beside the back-left corner: turning clockwise swings that corner into it."""
        p = points((BACK + 0.01, SIDE + 0.01))
        cut = CollisionMonitor().apply(0.0, -1.8, p)
        assert (cut.angular, cut.action) == (0.0, Action.STOP)

    def test_turning_away_from_a_close_point_is_allowed(self) -> None:
        """The same point: turning counter-clockwise swings the corner away from it, so it goes on."""
        p = points((BACK + 0.01, SIDE + 0.01))
        verdict = CollisionMonitor().apply(0.0, 1.8, p)
        assert (verdict.angular, verdict.action) == (1.8, Action.NONE)

    def test_min_points_must_be_reached(self) -> None:
        """With min_points 3, two points in the stop zone do nothing; three stop."""
        monitor = CollisionMonitor(MonitorParams(stop_min_points=3, slowdown_min_points=3))
        two = points((FRONT + 0.02, 0.0), (FRONT + 0.02, 0.01))
        assert monitor.apply(0.2, 0.0, two).action is Action.NONE
        three = points((FRONT + 0.02, 0.0), (FRONT + 0.02, 0.01), (FRONT + 0.02, 0.02))
        assert monitor.apply(0.2, 0.0, three).linear == 0.0

    def test_a_point_ahead_in_the_slowdown_zone_scales_the_command(self) -> None:
        verdict = CollisionMonitor().apply(0.2, 0.4, points((FRONT + 0.15, 0.05)))
        assert verdict.action is Action.SLOWDOWN
        assert (verdict.linear, verdict.angular) == pytest.approx((0.1, 0.2))

    def test_slowdown_only_toward_the_points(self) -> None:
        """Points behind a robot driving forward, or beside it, do not slow it."""
        monitor = CollisionMonitor()
        assert monitor.apply(0.2, 0.0, points((BACK - 0.15, 0.0))).action is Action.NONE
        assert monitor.apply(-0.1, 0.0, points((BACK - 0.15, 0.0))).action is Action.SLOWDOWN

    def test_points_outside_the_zones_leave_the_command_alone(self) -> None:
        far = points((FRONT + 0.5, 0.0), (0.0, SIDE + 0.3), (BACK - 0.5, 0.0), (FRONT + 0.1, SIDE + 0.1))
        verdict = CollisionMonitor().apply(0.26, 1.0, far)
        assert (verdict.linear, verdict.angular, verdict.action) == (0.26, 1.0, Action.NONE)

    def test_disabled_or_without_points_leaves_the_command_alone(self) -> None:
        near = points((FRONT + 0.01, 0.0))
        assert CollisionMonitor(MonitorParams(enabled=False)).apply(0.2, 0.0, near).linear == 0.2
        assert CollisionMonitor().apply(0.2, 0.0, None).linear == 0.2

    def test_zones_grow_the_body_box(self) -> None:
        x0, x1, y0, y1 = zone(0.05, 0.02)
        assert (x0, x1) == pytest.approx((BACK - 0.05, FRONT + 0.05))
        assert (y0, y1) == pytest.approx((-SIDE - 0.02, SIDE + 0.02))

    def test_scan_points_are_in_the_robot_frame_from_the_lidar_mount(self) -> None:
        """A return straight ahead at 0.3 m lies 0.3 m ahead of the lidar; invalid ranges are dropped."""
        angles = np.array([0.0, math.pi / 2, math.pi, 0.1])
        ranges = np.array([0.3, 1.0, math.nan, 0.05])
        pts = scan_points(angles, ranges, world.LIDAR_RANGE[0], world.LIDAR_RANGE[1])
        assert pts == pytest.approx(np.array([[world.LIDAR_POSITION[0] + 0.3, 0.0], [world.LIDAR_POSITION[0], 1.0]]))


class TestParams:
    def test_defaults_are_the_dataclasses(self) -> None:
        section = nav_params.Section()
        assert nav_params.smoother_params(section) == SmootherParams()
        assert nav_params.monitor_params(section) == MonitorParams()

    @pytest.mark.parametrize(
        ("text", "error"),
        [
            ("velocity_smoother:\n  max_linear: 0.5\n", "nav_planner.velocity_smoother.max_linear: Input should be less"),
            ("velocity_smoother:\n  max_linear_accel: 0\n", "nav_planner.velocity_smoother.max_linear_accel"),
            ("velocity_smoother:\n  enabled: 1\n", "nav_planner.velocity_smoother.enabled"),
            ("collision_monitor:\n  slowdown_ratio: 1.5\n", "nav_planner.collision_monitor.slowdown_ratio"),
            ("collision_monitor:\n  stop_min_points: 0\n", "nav_planner.collision_monitor.stop_min_points"),
            ("collision_monitor:\n  stop_zone: 0.1\n", "nav_planner.collision_monitor.stop_zone: unknown key"),
        ],
    )
    def test_bad_values_are_refused_with_their_key(self, text: str, error: str) -> None:
        with pytest.raises(bp.ParamsError, match=error):
            bp.validate_section(nav_params.Section, yaml.safe_load(text), "nav_planner")

    def test_every_smoother_and_monitor_parameter_is_live(self) -> None:
        infos = [p for p in bp.infos(nav_params.Section()) if p.name.split(".")[0] in {"velocity_smoother",
                                                                                         "collision_monitor"}]  # fmt: skip
        assert len(infos) == 20
        assert all(p.live for p in infos)

    def test_a_live_set_reaches_the_components(self) -> None:
        """param/set of collision_monitor.enabled is accepted and a watcher sees the new value."""
        server = bp.ParamServer(nav_params.SECTION, nav_params.Section())
        seen: list[MonitorParams] = []
        server.watch(lambda s: seen.append(nav_params.monitor_params(s)))
        reply = server.set(ParamSet(name="collision_monitor.enabled", value=False))
        assert reply.accepted, reply.reason
        assert seen[-1].enabled is False
