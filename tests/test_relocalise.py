"""Relocalisation units: the particle filter on the real map with the real simulator's lidar scans,
its parameters, the InitialPose request's validation, the pose service's lost rule and initial
pose handler (driven by the simulator without a bus), and the simulator's teleport handler."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

import numpy as np
import pytest
from pydantic import BaseModel, ValidationError

from bus_schema import world
from bus_schema.bus import Envelope
from bus_schema.messages import InitialPose, LaserScan, Odometry, ParamSet, RobotPose, Teleport
from bus_schema.params import ParamServer
from services.nav.geometry import Pose2, wrap
from services.nav.localiser import Localiser
from services.nav.relocalise import Relocaliser, RelocaliserParams
from services.pose import params as pose_params
from services.pose.service import PoseService, PoseSettings
from simulator.engine import SimConfig, Simulation
from simulator.service import teleport

GRID = world.occupancy_grid()
ANGLES = 2.0 * math.pi / world.LIDAR_SAMPLES * np.arange(world.LIDAR_SAMPLES, dtype=np.float64)
SCAN_EVERY = round(1.0 / world.LIDAR_RATE / 0.01)  # physics steps of 0.01 s between scans


@pytest.fixture
def sim() -> Iterator[Simulation]:
    s = Simulation(SimConfig(robots=1, seed=0, odom_noise=0.02))
    yield s
    s.close()


def points(sim: Simulation) -> np.ndarray:
    """The robot-frame returns [m] of robot1's current lidar scan (the pose service's conversion)."""
    ranges = np.array([math.nan if r is None else r for r in sim.scan("robot1")], dtype=np.float64)
    return Localiser(GRID, (0.0, 0.0, 0.0)).scan_points(ranges, ANGLES, *world.LIDAR_RANGE)


def error(a: Pose2, b: Pose2) -> tuple[float, float]:
    return math.hypot(a[0] - b[0], a[1] - b[1]), abs(wrap(a[2] - b[2]))


class TestRelocaliser:
    @pytest.mark.parametrize("truth", [(0.0, -2.0, 1.0), (-2.0, 1.5, -0.5), (2.0, 2.0, 3.0), (1.5, 0.0, 0.3), (-3.5, 0.0, 0.0)])
    def test_global_start_finds_a_standing_robot(self, sim: Simulation, truth: Pose2) -> None:
        """Spread over the whole map, the filter converges within 30 scans of a robot standing still,
        within 0.15 m and 0.1 rad of the truth (5 to 20 scans here; the first update 0.5 to 1.4 s on a
        loaded 2-core machine)."""
        sim.teleport("robot1", truth)
        reloc = Relocaliser.for_grid(GRID, seed=1)
        reloc.start_global()
        first = time.perf_counter()
        estimate = reloc.update(sim.robot("robot1").odom_pose, points(sim))
        first = time.perf_counter() - first
        while not estimate.converged and reloc.updates < 30:
            estimate = reloc.update(sim.robot("robot1").odom_pose, points(sim))
        pos, yaw = error(estimate.pose, truth)
        print(f"[relocalise-figures] {truth}: converged after {reloc.updates} scans, error {pos:.3f} m / {yaw:.3f} rad, "
              f"first update {first * 1e3:.0f} ms")  # fmt: skip
        assert estimate.converged
        assert pos < 0.15 and yaw < 0.1

    def test_global_start_follows_a_driving_robot_on_noisy_odometry(self, sim: Simulation) -> None:
        """Driving an arc on 2 % odometry noise, the filter (its particles moved by odometry between
        scans) converges within 25 scans and ends within 0.15 m and 0.1 rad of the truth."""
        sim.teleport("robot1", (-2.0, -2.0, 0.5))
        reloc = Relocaliser.for_grid(GRID, seed=2)
        reloc.start_global()
        estimate = None
        for _ in range(25):
            sim.command("robot1", 0.2, 0.3)
            for _ in range(SCAN_EVERY):
                sim.step()
            estimate = reloc.update(sim.robot("robot1").odom_pose, points(sim))
            if estimate.converged:
                break
        assert estimate is not None and estimate.converged
        pos, yaw = error(estimate.pose, sim.robot("robot1").pose)
        assert pos < 0.15 and yaw < 0.1

    def test_start_around_converges_from_a_rough_guess(self, sim: Simulation) -> None:
        """Spread 0.5 m / 0.3 rad around a guess 0.4 m and 0.2 rad off, the filter converges on the truth."""
        truth = (1.5, -2.0, 2.0)
        sim.teleport("robot1", truth)
        reloc = Relocaliser.for_grid(GRID, seed=3)
        reloc.start_around((truth[0] + 0.3, truth[1] - 0.25, truth[2] + 0.2), (0.5, 0.5, 0.3))
        estimate = reloc.update(sim.robot("robot1").odom_pose, points(sim))
        while not estimate.converged and reloc.updates < 20:
            estimate = reloc.update(sim.robot("robot1").odom_pose, points(sim))
        assert estimate.converged
        pos, yaw = error(estimate.pose, truth)
        assert pos < 0.15 and yaw < 0.1

    def test_does_not_converge_before_min_updates(self, sim: Simulation) -> None:
        """However tight the cloud, fewer than min_updates scans are no convergence; not started, it refuses to update."""
        reloc = Relocaliser.for_grid(GRID, RelocaliserParams(min_updates=3), seed=4)
        with pytest.raises(RuntimeError):
            reloc.update((0.0, 0.0, 0.0), points(sim))
        reloc.start_around((-3.5, 0.0, 0.0), (0.001, 0.001, 0.001))
        assert not reloc.update((0.0, 0.0, 0.0), points(sim)).converged
        assert not reloc.update((0.0, 0.0, 0.0), points(sim)).converged
        assert reloc.update((0.0, 0.0, 0.0), points(sim)).converged


class TestParams:
    def test_defaults_are_the_dataclasses(self) -> None:
        """The parameter section's defaults are LostParams' and RelocaliserParams'."""
        section = pose_params.Section()
        assert pose_params.lost_params(section) == pose_params.LostParams()
        assert pose_params.relocaliser_params(section) == RelocaliserParams()

    @pytest.mark.parametrize(
        ("name", "value"),
        [("lost.lost_scans", 0), ("lost.lost_scans", 2.5), ("relocaliser.particles", 10), ("relocaliser.anneal", 1.5),
         ("relocaliser.hit_sigma", -0.1), ("relocaliser.min_updates", 0)],
    )  # fmt: skip
    def test_out_of_range_values_are_refused(self, name: str, value: float) -> None:
        """A live set outside a parameter's range is refused and changes nothing."""
        server = ParamServer(pose_params.SECTION, pose_params.Section())
        before = server.current
        assert not server.set(ParamSet(name=name, value=value)).accepted
        assert server.current == before

    def test_live_sets_reach_the_service(self) -> None:
        """lost.lost_scans and relocaliser.beams set at run time are what the service uses next."""
        service = make_service()
        assert service.settings.params.set(ParamSet(name="lost.lost_scans", value=3)).accepted
        assert service.settings.params.set(ParamSet(name="relocaliser.beams", value=90)).accepted
        assert service.lost_params.lost_scans == 3
        assert service.relocaliser.params.beams == 90


class TestInitialPose:
    def test_a_pose_or_global_localisation_is_valid(self) -> None:
        InitialPose(x=-3.5, y=0.0, yaw=0.0)
        InitialPose(x=-3.5, y=0.0, yaw=0.0, covariance=[0.01, 0, 0, 0, 0.01, 0, 0, 0, 0.0])
        InitialPose(global_localisation=True)

    @pytest.mark.parametrize(
        "fields",
        [
            {"global_localisation": True, "x": 0.0},  # a mix of both
            {"x": 0.0, "y": 0.0},  # no yaw
            {},  # neither
            {"x": 0.0, "y": 0.0, "yaw": 0.0, "covariance": [-0.1, 0, 0, 0, 0.1, 0, 0, 0, 0.1]},  # negative variance
            {"x": 0.0, "y": 0.0, "yaw": 0.0, "covariance": [0.1, 0.0, 0.1]},  # not 3 x 3
            {"x": math.nan, "y": 0.0, "yaw": 0.0},
            {"x": 0.0, "y": 0.0, "yaw": 0.0, "covariance": [math.inf, 0, 0, 0, 0.1, 0, 0, 0, 0.1]},
            {"x": 20.0, "y": 0.0, "yaw": 0.0},  # off every map
            {"x": 0.0, "y": 0.0, "yaw": 0.0, "frame": "odom"},  # unknown field
        ],
    )
    def test_malformed_requests_are_refused(self, fields: dict[str, object]) -> None:
        with pytest.raises(ValidationError):
            InitialPose.model_validate(fields)


class FakeBus:
    """What PoseService asks of a bus outside `run`: publish."""

    def __init__(self) -> None:
        self.poses: list[RobotPose] = []

    def publish(self, rel: str, msg: BaseModel) -> None:
        if rel.endswith("/pose") and isinstance(msg, RobotPose):
            self.poses.append(msg)


def make_service(localise: bool = True) -> PoseService:
    params = ParamServer(pose_params.SECTION, pose_params.Section())
    settings = PoseSettings("robot1", 1, world.start_pose("robot1", 1), localise=localise, params=params)
    return PoseService(FakeBus(), settings)  # type: ignore[arg-type]


class Drive:
    """The real simulator feeding one pose service as the simulator service does: odometry at
    50 Hz, scans at 5 Hz, without a bus."""

    def __init__(self, sim: Simulation, service: PoseService) -> None:
        self.sim = sim
        self.service = service
        self.bus: FakeBus = service.bus  # type: ignore[assignment]

    def run(self, seconds: float, linear: float = 0.0, angular: float = 0.0) -> None:
        for _ in range(round(seconds / 0.01)):
            self.sim.command("robot1", linear, angular)
            self.sim.step()
            if self.sim.steps % 2 == 0:
                self.odom()
            if self.sim.steps % SCAN_EVERY == 0:
                self.scan()

    def odom(self) -> None:
        x, y, yaw = self.sim.robot("robot1").odom_pose
        msg = Odometry(stamp=self.sim.time, x=x, y=y, yaw=yaw, linear_x=0.0, angular_z=0.0)
        self.service.on_odom(Envelope("robot1/odom", msg, 0.0))

    def scan(self) -> None:
        rmin, rmax = world.LIDAR_RANGE
        scan = LaserScan(stamp=self.sim.time, angle_min=0.0, angle_increment=2.0 * math.pi / world.LIDAR_SAMPLES,
                         range_min=rmin, range_max=rmax, ranges=self.sim.scan("robot1"))  # fmt: skip
        self.service.on_scan(Envelope("robot1/scan", scan, 0.0))

    def error(self) -> float:
        pose, truth = self.bus.poses[-1], self.sim.robot("robot1").pose
        return math.hypot(pose.x - truth[0], pose.y - truth[1])


class TestLostRule:
    def test_a_kidnapped_robot_is_declared_lost_then_found(self, sim: Simulation) -> None:
        """Carried 4 m off with its odometry unbroken, the robot is lost after lost_scans refused scans
        (2 s), published as not localised while lost, and found by the filter within 4 more seconds."""
        service = make_service()
        drive = Drive(sim, service)
        drive.run(2.0)
        assert not service.lost and drive.error() < 0.05 and drive.bus.poses[-1].localised
        sim.teleport("robot1", (0.0, -2.0, 1.0), reset_odometry=False)
        kidnapped = sim.time
        while not service.lost and sim.time < kidnapped + 5.0:
            drive.run(0.2)
        assert service.lost
        lost_after = service.lost_since - kidnapped
        assert lost_after == pytest.approx(service.lost_params.lost_scans / world.LIDAR_RATE, abs=0.25)
        drive.run(0.04)  # the next odometry's pose
        assert not drive.bus.poses[-1].localised
        while service.lost and sim.time < kidnapped + lost_after + 4.0:
            drive.run(0.2)
        print(f"[relocalise-figures] lost {lost_after:.1f} s after the kidnapping, found {sim.time - kidnapped:.1f} s after it")
        assert not service.lost and service.relocalisations == 1
        drive.run(1.0)
        assert drive.bus.poses[-1].localised and drive.error() < 0.05

    def test_default_mission_is_never_lost(self, sim: Simulation) -> None:
        """Driving about on noisy odometry with no kidnapping, no scan run is refused for long: never lost."""
        service = make_service()
        drive = Drive(sim, service)
        for linear, angular in ((0.26, 0.0), (0.1, 1.0), (0.26, -0.2), (0.0, -1.5), (0.2, 0.3)):
            drive.run(3.0, linear, angular)
        assert not service.lost and service.relocalisations == 0
        assert service.localiser.rejected < 3
        assert drive.error() < 0.05

    def test_without_relocalisation_a_lost_robot_stays_lost(self, sim: Simulation) -> None:
        """With lost.relocalise off, the kidnapped robot is lost and stays on odometry, not localised."""
        service = make_service()
        assert service.settings.params.set(ParamSet(name="lost.relocalise", value=False)).accepted
        drive = Drive(sim, service)
        drive.run(1.0)
        sim.teleport("robot1", (0.0, -2.0, 1.0), reset_odometry=False)
        drive.run(6.0)
        assert service.lost and not service.relocaliser.active and not drive.bus.poses[-1].localised


class TestInitialPoseHandler:
    def test_a_pose_resets_the_estimate_there(self, sim: Simulation) -> None:
        """After an unseen teleport, the true pose given as initial pose is published and tracked at once."""
        service = make_service()
        drive = Drive(sim, service)
        drive.run(1.0)
        sim.teleport("robot1", (1.5, 2.0, -1.0), reset_odometry=False)
        drive.run(0.2)
        reply = service.on_initial_pose(InitialPose(x=1.5, y=2.0, yaw=-1.0))
        assert reply.accepted and reply.stamp == pytest.approx(sim.time)
        drive.run(1.0)
        assert not service.lost and drive.bus.poses[-1].localised and drive.error() < 0.05

    def test_a_wide_covariance_relocalises_around_the_pose(self, sim: Simulation) -> None:
        """A guess 0.4 m off with a 0.5 m std starts the filter around it; it finds the robot."""
        service = make_service()
        drive = Drive(sim, service)
        drive.run(1.0)
        sim.teleport("robot1", (1.5, 2.0, -1.0), reset_odometry=False)
        reply = service.on_initial_pose(InitialPose(x=1.8, y=1.75, yaw=-0.8, covariance=[0.25, 0, 0, 0, 0.25, 0, 0, 0, 0.1]))
        assert reply.accepted and service.lost and service.relocaliser.active
        drive.run(4.0)
        assert not service.lost and drive.error() < 0.05

    def test_global_localisation_finds_the_robot(self, sim: Simulation) -> None:
        service = make_service()
        drive = Drive(sim, service)
        drive.run(1.0)
        reply = service.on_initial_pose(InitialPose(global_localisation=True))
        assert reply.accepted and service.lost
        drive.run(0.4)
        assert not drive.bus.poses[-1].localised
        drive.run(4.0)
        assert not service.lost and drive.error() < 0.05

    @pytest.mark.parametrize(("request_", "reason"), [
        (InitialPose(x=1.0, y=1.0, yaw=0.0), "not a free cell"),  # the cylinder's centre
        (InitialPose(x=5.0, y=0.0, yaw=0.0), "not a free cell"),  # beyond the wall
    ])  # fmt: skip
    def test_a_pose_off_the_free_map_is_refused(self, request_: InitialPose, reason: str) -> None:
        service = make_service()
        before = service.localiser.map_from_odom
        reply = service.on_initial_pose(request_)
        assert not reply.accepted and reason in reply.reason
        assert service.localiser.map_from_odom == before and not service.lost

    def test_global_localisation_without_scan_matching_is_refused(self) -> None:
        reply = make_service(localise=False).on_initial_pose(InitialPose(global_localisation=True))
        assert not reply.accepted and "--no-localise" in reply.reason


class TestTeleportHandler:
    def test_moves_the_robot_with_odometry_unbroken(self, sim: Simulation) -> None:
        """reset_odometry=False: the map pose jumps, the odometry pose does not."""
        sim.command("robot1", 0.2, 0.0)
        for _ in range(50):
            sim.step()
        odom = sim.robot("robot1").odom_pose
        reply = teleport(sim, Teleport(robot_id="robot1", x=0.0, y=-2.0, yaw=1.0))
        assert reply.accepted and reply.stamp == pytest.approx(sim.time)
        assert sim.robot("robot1").pose == (0.0, -2.0, 1.0) and sim.robot("robot1").odom_pose == odom
        sim.command("robot1", 0.2, 0.0)
        for _ in range(50):
            sim.step()
        x, y, _ = sim.robot("robot1").odom_pose
        assert math.hypot(x - odom[0], y - odom[1]) == pytest.approx(0.1, abs=0.02)  # driven on from where it was

    def test_reset_odometry_restarts_it_at_zero(self, sim: Simulation) -> None:
        assert teleport(sim, Teleport(robot_id="robot1", x=0.0, y=-2.0, yaw=1.0, reset_odometry=True)).accepted
        assert sim.robot("robot1").odom_pose == (0.0, 0.0, 0.0)

    @pytest.mark.parametrize(("request_", "reason"), [
        (Teleport(robot_id="robot2", x=0.0, y=0.0, yaw=0.0), "no robot robot2"),
        (Teleport(robot_id="robot1", x=1.0, y=1.1, yaw=0.0), "would touch"),  # in the cylinder at (1, 1)
        (Teleport(robot_id="robot1", x=2.9, y=0.0, yaw=math.pi), "would touch"),  # the body's back through the far wall
        (Teleport(robot_id="robot1", x=5.0, y=0.0, yaw=0.0), "outside the arena"),
    ])  # fmt: skip
    def test_refuses_an_unknown_robot_or_a_blocked_pose(self, sim: Simulation, request_: Teleport, reason: str) -> None:
        """The robot stays exactly where it was, odometry included."""
        robot = sim.robot("robot1")
        before = (robot.pose, robot.odom.start, robot.odom_pose)
        reply = teleport(sim, request_)
        assert not reply.accepted and reason in reply.reason
        assert (robot.pose, robot.odom.start, robot.odom_pose) == before
        assert sim.clearance("robot1") > 0.1
