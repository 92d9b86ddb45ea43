"""The secure deployment on loopback with real router processes: a sim-host router and two
robot-host routers linked over mutual TLS, every session logged in by password, access control
on every router. Unauthenticated sessions are refused, unauthorised messages are dropped, and
the authorised round trips of a mission still work.

Drop tests never just wait for silence: the sender first proves its route works (a control
message arrives), then sends the forbidden message, then a second control on the same session
and link. Zenoh keeps per-link order, so once the second control arrives the forbidden message
would have arrived too.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import subprocess
import sys
import uuid
from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import zenoh
from conftest import ROOT, free_port, quiet_period, stop_group, wait_port, wait_queryable

from bus_schema import keys
from bus_schema import params as bp
from bus_schema.bus import Bus, QueryTimeout
from bus_schema.clock import Clock
from bus_schema.messages import (
    Clock as ClockMsg,
)
from bus_schema.messages import (
    ItemAssessmentReply,
    ItemAssessmentRequest,
    ItemLog,
    NavGoal,
    NavGoalResponse,
    Odometry,
    PaceAck,
    ParamGet,
    ParamReply,
    ParamSet,
    Twist,
)
from bus_schema.zconfig import ZenohSettings
from deploy.secure.certs import make_certs
from deploy.secure.configs import SIM_ROUTER, Topology, Written, write_deployment
from services.nav_planner import params as nav_params
from services.random_goal import params as goal_params

ROBOTS = ("robot1", "robot2")
ARRIVAL = 15.0  # [s] wall: generous bound for an authorised message to cross two routers
STARTUP = 60.0  # [s] wall: a router process starting on a loaded 2-core machine
REFUSED = 2.0  # [s] wall: how long a query the ACL drops waits for the reply that never comes
# The witnesses' control queryable: the simulator's own param/get, which the viewers may query too.
WITNESS = bp.get_key("simulator")


@dataclass(frozen=True)
class Deployment:
    topology: Topology
    written: Written
    passwords: dict[str, str]

    def settings(self, identity: str, **extra: object) -> ZenohSettings:
        """What a service run with --zenoh-config client-IDENTITY.json5 --connect ENDPOINT uses."""
        return ZenohSettings(
            connect=(self.topology.endpoint_of(self.topology.router_of(identity)),),
            config_file=self.written.clients[identity],
            namespace=self.topology.namespace,
            extra=extra,
        )

    def client_config(self, identity: str) -> dict[str, object]:
        """The identity's client config as zenoh reads it, section by section, to tamper with."""
        config = zenoh.Config.from_file(str(self.written.clients[identity]))
        sections = ("mode", "connect/endpoints", "scouting/multicast", "transport/link", "transport/auth/usrpwd")
        return {key: json.loads(config.get_json(key)) for key in sections}

    def key(self, rel: str) -> str:
        return f"{self.topology.namespace}/{rel}"


def start_secure_router(config: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "deploy.secure.router", "--zenoh-config", str(config)],
        cwd=ROOT,
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


def port_of(endpoint: str) -> int:
    return int(endpoint.rsplit(":", 1)[1])


@pytest.fixture(scope="module")
def deployment(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Deployment]:
    out = tmp_path_factory.mktemp("secure")
    sim = f"tls/127.0.0.1:{free_port()}"
    topology = Topology(
        robots=ROBOTS,
        cert_dir=out / "certs",
        namespace=f"sec{uuid.uuid4().hex[:10]}",
        sim_listen=sim,
        sim_endpoint=sim,
        robot_endpoints={robot: f"tls/127.0.0.1:{free_port()}" for robot in ROBOTS},
    )
    make_certs(topology.cert_dir, servers=topology.routers, clients=topology.client_identities)
    written = write_deployment(topology, out)
    passwords = dict(line.split(":", 1) for line in written.passwords.read_text().splitlines())
    routers: list[subprocess.Popen[bytes]] = []
    try:
        for router in topology.routers:  # the sim router first: the others link to it
            routers.append(start_secure_router(written.routers[router]))
            wait_port(port_of(topology.endpoint_of(router)), timeout=STARTUP)
        yield Deployment(topology, written, passwords)
    finally:
        for proc in routers:
            stop_group(proc)


@contextlib.asynccontextmanager
async def buses(deployment: Deployment, *identities: str) -> AsyncIterator[list[Bus]]:
    async with contextlib.AsyncExitStack() as stack:
        yield [await stack.enter_async_context(Bus.open(deployment.settings(i))) for i in identities]


@dataclass
class Witness:
    """Raw record of what one session receives under the namespace: puts and queries, in order."""

    bus: Bus
    seen: list[tuple[str, bytes]] = field(default_factory=list)
    changed: asyncio.Event = field(default_factory=asyncio.Event)

    def __post_init__(self) -> None:
        loop = asyncio.get_running_loop()

        def record(key: str, payload: bytes) -> None:
            self.seen.append((key.removeprefix(self.bus.namespace + "/"), payload))
            self.changed.set()

        def on_sample(sample: zenoh.Sample) -> None:
            loop.call_soon_threadsafe(record, str(sample.key_expr), sample.payload.to_bytes())

        def on_query(query: zenoh.Query) -> None:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            loop.call_soon_threadsafe(record, str(query.key_expr), payload)

        self._sub = self.bus.session.declare_subscriber(f"{self.bus.namespace}/**", on_sample)
        self._queryable = self.bus.session.declare_queryable(self.bus.key(WITNESS), on_query)

    def saw(self, rel: str, payload: bytes) -> bool:
        return (rel, payload) in self.seen

    async def wait(self, rel: str, payload: bytes) -> None:
        while not self.saw(rel, payload):
            self.changed.clear()
            await self.changed.wait()


def token() -> bytes:
    return json.dumps({"tag": uuid.uuid4().hex}).encode()


async def deliver(sender: Bus, rel: str, witness: Witness) -> None:
    """Send a fresh token on `rel` until `witness` gets it (routes through routers form lazily)."""
    payload = token()
    waiter = asyncio.create_task(witness.wait(rel, payload))
    try:
        async with asyncio.timeout(ARRIVAL):
            while not waiter.done():
                if rel == WITNESS:
                    sender.session.get(sender.key(rel), lambda _reply: None, payload=payload, timeout=1.0)
                else:
                    sender.put_raw(rel, payload)
                await asyncio.wait({waiter}, timeout=0.1)
    finally:
        waiter.cancel()


async def assert_dropped(sender: Bus, control: str, forbidden: str, witness: Witness) -> None:
    """`sender` reaches `witness` on `control`, but what it sends on `forbidden` never arrives."""
    await deliver(sender, control, witness)
    bad = token()
    sender.put_raw(forbidden, bad)
    await deliver(sender, control, witness)  # per-link order: `bad`, let through, would be in already
    assert not witness.saw(forbidden, bad)
    assert all(payload != bad for _, payload in witness.seen)


class TestAuthentication:
    def open_with(self, deployment: Deployment, identity: str, **changes: object) -> zenoh.Session:
        """Open `identity`'s client config with some sections replaced (None removes a section)."""
        config = zenoh.Config()
        for key, value in {**deployment.client_config(identity), **changes}.items():
            if value is not None:
                config.insert_json5(key, json.dumps(value))
        return zenoh.open(config)

    def assert_refused(self, deployment: Deployment, identity: str, **changes: object) -> None:
        """The genuine config opens (so the router is up and the login works), the altered one does not."""
        self.open_with(deployment, identity).close()  # type: ignore[no-untyped-call]
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            self.open_with(deployment, identity, **changes)

    @pytest.mark.parametrize(
        "usrpwd",
        [
            pytest.param({"user": "nav_planner-robot1", "password": "guess"}, id="wrong-password"),
            pytest.param({"user": "mallory", "password": "guess"}, id="unknown-user"),
            pytest.param(None, id="no-credentials"),
        ],
    )
    def test_a_session_without_valid_credentials_is_refused(self, deployment: Deployment, usrpwd: dict[str, str] | None) -> None:
        """A wrong, unknown or missing password does not open a session."""
        self.assert_refused(deployment, "nav_planner-robot1", **{"transport/auth/usrpwd": usrpwd})

    def test_a_user_of_another_host_is_refused(self, deployment: Deployment) -> None:
        """robot2's planner, with its valid password and certificate, cannot join robot1's router."""
        other = deployment.topology.robot_endpoint("robot1")
        self.assert_refused(deployment, "nav_planner-robot2", **{"connect/endpoints": [other]})

    def test_plain_tcp_is_refused(self, deployment: Deployment) -> None:
        """A client that skips TLS does not get a session, even with the right password."""
        tcp = deployment.topology.robot_endpoint("robot1").replace("tls/", "tcp/")
        self.assert_refused(deployment, "nav_planner-robot1", **{"connect/endpoints": [tcp], "transport/link": None})

    def test_a_client_without_a_certificate_is_refused(self, deployment: Deployment) -> None:
        """With mutual TLS, the right password alone does not open a session."""
        link = {"tls": {"root_ca_certificate": deployment.topology.ca}}
        self.assert_refused(deployment, "nav_planner-robot1", **{"transport/link": link})

    def test_a_certificate_from_a_foreign_ca_is_refused(self, deployment: Deployment, tmp_path: Path) -> None:
        """A certificate named like the planner but signed by another CA does not open a session."""
        forged = make_certs(tmp_path / "forged", servers=(), clients=("nav_planner-robot1",)).pair("nav_planner-robot1")
        link = deployment.client_config("nav_planner-robot1")["transport/link"]
        assert isinstance(link, dict)
        link["tls"] |= {"connect_certificate": str(forged.certificate), "connect_private_key": str(forged.private_key)}
        self.assert_refused(deployment, "nav_planner-robot1", **{"transport/link": link})

    async def test_a_service_with_a_wrong_password_never_joins(self, deployment: Deployment, tmp_path: Path) -> None:
        """Bus.open keeps retrying a refused login; bounded by a connect timeout it fails instead."""
        bad = tmp_path / "client-pose-robot1.json5"
        genuine = deployment.written.clients["pose-robot1"].read_text()
        bad.write_text(genuine.replace(deployment.passwords["pose-robot1"], "not-the-password"))
        settings = ZenohSettings(
            connect=(deployment.topology.robot_endpoint("robot1"),),
            config_file=bad,
            namespace=deployment.topology.namespace,
            extra={"connect/timeout_ms": 1500},
        )
        async with Bus.open(deployment.settings("pose-robot1", **{"connect/timeout_ms": 1500})):
            pass  # the genuine file joins within the same bound
        with pytest.raises(zenoh.ZError, match="Timeout"):
            async with Bus.open(settings):
                pass

    async def test_a_password_with_another_identitys_certificate_gets_nothing(self, deployment: Deployment) -> None:
        """The viewer's password with the simulator's certificate logs in, but matches no subject: all denied."""
        sim_cert, sim_key = deployment.topology.cert("simulator")
        link = deployment.client_config("viewer")["transport/link"]
        assert isinstance(link, dict)
        link["tls"] |= {"connect_certificate": sim_cert, "connect_private_key": sim_key}
        session = await asyncio.to_thread(self.open_with, deployment, "viewer", **{"transport/link": link})
        try:
            got: list[str] = []
            # Not `**`: zenoh hands a session's own puts to its own subscribers without any router.
            session.declare_subscriber(deployment.key("robot1/**"), lambda s: got.append(str(s.key_expr)))
            async with buses(deployment, "simulator", "viewer") as (sim, viewer):
                witness = Witness(viewer)
                await deliver(sim, keys.odom("robot1"), witness)  # the witness's subscription is in place
                session.put(deployment.key(keys.ESTOP), token())
                await deliver(sim, keys.odom("robot1"), witness)  # the genuine viewer gets the world
                # Another session's put and its own subscription: no order to lean on, so a fixed wait.
                await quiet_period()
                assert got == []
                assert not any(rel == keys.ESTOP for rel, _ in witness.seen)
        finally:
            session.close()  # type: ignore[no-untyped-call]


class TestAccessControl:
    async def test_only_the_robots_planner_commands_it(self, deployment: Deployment) -> None:
        """nav_planner-robot1's cmd_vel reaches the simulator; robot2's planner and robot1's controller are dropped."""
        async with buses(deployment, "simulator", "nav_planner-robot1", "nav_planner-robot2", "controller-robot1") as (
            sim,
            planner1,
            planner2,
            controller1,
        ):
            witness = Witness(sim)
            await deliver(planner1, keys.cmd_vel("robot1"), witness)
            await assert_dropped(planner2, keys.cmd_vel("robot2"), keys.cmd_vel("robot1"), witness)
            await assert_dropped(controller1, keys.state("robot1"), keys.cmd_vel("robot1"), witness)

    async def test_a_wildcard_put_reaches_no_one(self, deployment: Deployment) -> None:
        """robot2's planner's put on `*/cmd_vel` or `**` is dropped: no deny per key could catch it, no grant includes it."""
        async with buses(deployment, "simulator", "nav_planner-robot2") as (sim, planner2):
            witness = Witness(sim)
            for forbidden in ("*/cmd_vel", "**"):
                await assert_dropped(planner2, keys.cmd_vel("robot2"), forbidden, witness)

    async def test_a_robot_host_cannot_publish_for_another_robot_or_the_world(self, deployment: Deployment) -> None:
        """robot2's processes cannot publish robot1's pose, odometry or the sim clock."""
        async with buses(deployment, "simulator", "pose-robot2") as (sim, pose2):
            witness = Witness(sim)
            await assert_dropped(pose2, keys.pose("robot2"), keys.pose("robot1"), witness)
            await assert_dropped(pose2, keys.pose("robot2"), keys.odom("robot1"), witness)
            await assert_dropped(pose2, keys.pose("robot2"), keys.CLOCK, witness)

    async def test_the_viewer_watches_but_cannot_publish(self, deployment: Deployment) -> None:
        """The viewer receives the simulator's data and queries param/get, but its puts are dropped."""
        async with buses(deployment, "viewer", "simulator") as (viewer, sim):
            watched = Witness(viewer)
            await deliver(sim, keys.odom("robot1"), watched)
            witness = Witness(sim)
            for forbidden in (keys.cmd_vel("robot1"), keys.ESTOP, "viewer/anything"):
                await assert_dropped(viewer, WITNESS, forbidden, witness)

    async def test_the_viewer_cannot_serve_or_command_navigation(self, deployment: Deployment) -> None:
        """A viewer's queryable is never reached and its NavigateToPose goal gets no answer; the controller's does."""
        goal = NavGoal(goal_id="g1", x=0.0, y=0.0)
        async with buses(deployment, "viewer", "nav_planner-robot1", "controller-robot1", "simulator") as (
            viewer,
            planner,
            controller,
            sim,
        ):
            planner.serve(keys.nav_goal("robot1"), NavGoal, lambda g: NavGoalResponse(goal_id=g.goal_id, accepted=True))
            viewer.serve(keys.SVC_ITEM_ASSESSMENT, ItemAssessmentRequest, lambda _r: ItemAssessmentReply(found=False))
            await wait_queryable(controller, keys.nav_goal("robot1"))
            answer = await controller.query(keys.nav_goal("robot1"), goal, NavGoalResponse, timeout=ARRIVAL)
            assert answer.accepted
            for asker in (viewer, sim):
                with pytest.raises(QueryTimeout):
                    await asker.query(keys.nav_goal("robot1"), goal, NavGoalResponse, timeout=1.0)
            # The viewer's queryable, were it let through, has had the two refused queries' time to spread.
            with pytest.raises(QueryTimeout):
                await controller.query(keys.SVC_ITEM_ASSESSMENT, ItemAssessmentRequest(items=[]), ItemAssessmentReply, 1.0)

    async def test_a_process_cannot_claim_another_ones_presence(self, deployment: Deployment) -> None:
        """robot2's planner cannot hold robot1's planner's liveliness token; its own token is seen."""
        async with buses(deployment, "simulator", "nav_planner-robot2") as (sim, planner2):
            alive = sim.alive(keys.ALL_ALIVE)
            planner2.declare_token(keys.alive("nav_planner-robot1"))
            planner2.declare_token(keys.alive("nav_planner-robot2"))
            # Declared after robot1's on the same link: robot1's token, let through, would be in already.
            await alive.wait_for(lambda tokens: keys.alive("nav_planner-robot2") in tokens, ARRIVAL)
            assert keys.alive("nav_planner-robot1") not in alive.tokens


PLANNER_PARAM = "controller.max_linear"  # live, [m/s]
GOAL_PARAM = "goal.tries"  # live


def planner_params(bus: Bus, process: str) -> tuple[bp.ParamServer, list[object]]:
    """A nav planner's real param server on `bus`, and the values every applied set leaves."""
    server = bp.ParamServer(nav_params.SECTION, nav_params.Section())
    applied: list[object] = []
    server.watch(lambda section: applied.append(bp.group(section, "controller").max_linear))  # type: ignore[attr-defined]
    server.serve(bus, process)
    return server, applied


def value(reply: ParamReply, name: str) -> object:
    return next(p.value for p in reply.params if p.name == name)


class TestParameters:
    """`{process}/param/get` and `/set` under access control: anyone may read a process's params,
    only the processes of its own side (its robot's, the sim host's for a fleet process) may set them."""

    async def test_another_robot_reads_but_cannot_set_a_planners_params(self, deployment: Deployment) -> None:
        """robot1's controller gets nav_planner-robot2's params; its set gets no reply and changes nothing;
        robot2's own controller sets the same parameter."""
        async with buses(deployment, "nav_planner-robot2", "controller-robot1", "controller-robot2") as (
            planner2,
            controller1,
            controller2,
        ):
            _, applied = planner_params(planner2, "nav_planner-robot2")
            await wait_queryable(controller1, bp.get_key("nav_planner-robot2"))
            await wait_queryable(controller2, bp.set_key("nav_planner-robot2"))
            get, get_key = ParamGet(name=PLANNER_PARAM), bp.get_key("nav_planner-robot2")
            before = value(await controller1.query(get_key, get, ParamReply, timeout=ARRIVAL), PLANNER_PARAM)
            change = ParamSet(name=PLANNER_PARAM, value=0.1)
            assert before != 0.1
            with pytest.raises(QueryTimeout):
                await controller1.query(bp.set_key("nav_planner-robot2"), change, ParamReply, timeout=REFUSED)
            assert value(await controller1.query(get_key, get, ParamReply, timeout=ARRIVAL), PLANNER_PARAM) == before
            assert applied == []
            reply = await controller2.query(bp.set_key("nav_planner-robot2"), change, ParamReply, timeout=ARRIVAL)
            assert reply.accepted and value(reply, PLANNER_PARAM) == 0.1
            assert applied == [0.1]
            assert value(await controller1.query(get_key, get, ParamReply, timeout=ARRIVAL), PLANNER_PARAM) == 0.1

    async def test_a_robots_own_processes_set_its_params(self, deployment: Deployment) -> None:
        """robot1's controller changes nav_planner-robot1's live parameter through robot1's router."""
        async with buses(deployment, "nav_planner-robot1", "controller-robot1") as (planner1, controller1):
            _, applied = planner_params(planner1, "nav_planner-robot1")
            await wait_queryable(controller1, bp.set_key("nav_planner-robot1"))
            change = ParamSet(name=PLANNER_PARAM, value=0.15)
            reply = await controller1.query(bp.set_key("nav_planner-robot1"), change, ParamReply, timeout=ARRIVAL)
            assert reply.accepted and reply.process == "nav_planner-robot1" and value(reply, PLANNER_PARAM) == 0.15
            assert applied == [0.15]

    async def test_the_sim_host_and_the_viewer_read_but_cannot_set_a_robots_params(self, deployment: Deployment) -> None:
        """The simulator and the viewer get nav_planner-robot1's params; their sets are dropped."""
        async with buses(deployment, "nav_planner-robot1", "simulator", "viewer") as (planner1, sim, viewer):
            _, applied = planner_params(planner1, "nav_planner-robot1")
            for asker in (sim, viewer):
                await wait_queryable(asker, bp.get_key("nav_planner-robot1"))
            for asker in (sim, viewer):
                got = await asker.query(bp.get_key("nav_planner-robot1"), ParamGet(name=PLANNER_PARAM), ParamReply, ARRIVAL)
                assert got.process == "nav_planner-robot1"
                with pytest.raises(QueryTimeout):
                    change = ParamSet(name=PLANNER_PARAM, value=0.05)
                    await asker.query(bp.set_key("nav_planner-robot1"), change, ParamReply, timeout=REFUSED)
            assert applied == []

    async def test_a_fleet_process_is_set_from_the_sim_host_only(self, deployment: Deployment) -> None:
        """random_goal's params: a robot's controller reads them but its set is dropped; the sim host's logger sets them."""
        async with buses(deployment, "random_goal", "controller-robot1", "logger") as (goals, controller1, logger):
            server = bp.ParamServer(goal_params.SECTION, goal_params.Section())
            server.serve(goals, "random_goal")
            await wait_queryable(controller1, bp.get_key("random_goal"))
            await wait_queryable(logger, bp.set_key("random_goal"))
            get, change = ParamGet(name=GOAL_PARAM), ParamSet(name=GOAL_PARAM, value=7)
            before = value(await controller1.query(bp.get_key("random_goal"), get, ParamReply, timeout=ARRIVAL), GOAL_PARAM)
            assert before != 7
            with pytest.raises(QueryTimeout):
                await controller1.query(bp.set_key("random_goal"), change, ParamReply, timeout=REFUSED)
            after = await controller1.query(bp.get_key("random_goal"), get, ParamReply, timeout=ARRIVAL)
            assert value(after, GOAL_PARAM) == before
            reply = await logger.query(bp.set_key("random_goal"), change, ParamReply, timeout=ARRIVAL)
            assert reply.accepted and value(reply, GOAL_PARAM) == 7

    async def test_no_process_serves_another_ones_params(self, deployment: Deployment) -> None:
        """robot1's controller cannot answer for nav_planner-robot2 nor take its sets; the genuine planner's answer arrives."""
        async with buses(deployment, "controller-robot1", "controller-robot2", "nav_planner-robot2") as (
            controller1,
            controller2,
            planner2,
        ):
            _, stolen = planner_params(controller1, "nav_planner-robot2")
            await quiet_period()  # the stolen queryables, let through, would spread by now: no event marks a refusal
            with pytest.raises(QueryTimeout):
                await controller2.query(bp.get_key("nav_planner-robot2"), ParamGet(), ParamReply, timeout=REFUSED)
            change = ParamSet(name=PLANNER_PARAM, value=0.12)
            with pytest.raises(QueryTimeout):
                await controller2.query(bp.set_key("nav_planner-robot2"), change, ParamReply, timeout=REFUSED)
            assert stolen == []
            _, applied = planner_params(planner2, "nav_planner-robot2")
            await wait_queryable(controller2, bp.set_key("nav_planner-robot2"))
            reply = await controller2.query(bp.set_key("nav_planner-robot2"), change, ParamReply, timeout=ARRIVAL)
            assert reply.accepted and applied == [0.12] and stolen == []


    async def test_a_wildcard_set_or_queryable_reaches_no_other_robot(self, deployment: Deployment) -> None:
        """robot1's controller sets `*/param/set` and serves `*/param/set`: robot2's planner applies
        nothing and robot2's controller's own set reaches only robot2's planner."""
        async with buses(deployment, "nav_planner-robot2", "controller-robot1", "controller-robot2") as (
            planner2,
            controller1,
            controller2,
        ):
            _, applied = planner_params(planner2, "nav_planner-robot2")
            overheard: list[str] = []
            controller1.session.declare_queryable(controller1.key("*/param/set"), lambda q: overheard.append(str(q.key_expr)))
            controller1.session.declare_queryable(controller1.key("**"), lambda q: overheard.append(str(q.key_expr)))
            await wait_queryable(controller1, bp.get_key("nav_planner-robot2"))  # robot2's planner is reachable
            await wait_queryable(controller2, bp.set_key("nav_planner-robot2"))
            change = ParamSet(name=PLANNER_PARAM, value=0.09)
            with pytest.raises(QueryTimeout):
                await controller1.query("*/param/set", change, ParamReply, timeout=REFUSED)
            with pytest.raises(QueryTimeout):
                await controller1.query("**", change, ParamReply, timeout=REFUSED)
            assert applied == []
            reply = await controller2.query(bp.set_key("nav_planner-robot2"), change, ParamReply, timeout=ARRIVAL)
            assert reply.accepted and applied == [0.09]
            # Its own wildcard queries reach its own queryables inside its session, never through a router.
            assert controller1.key(bp.set_key("nav_planner-robot2")) not in overheard


class TestSecureMission:
    async def test_a_late_reader_gets_the_kept_item_log_across_the_hosts(self, deployment: Deployment) -> None:
        """The simulator's kept item log reaches the logger and robot1's controller that subscribe
        after it was put: zenoh-ext's history keys (`item_log/@adv/...`) are granted too."""
        log = ItemLog(stamp=1.0, red_count=1, green_count=0, blue_count=0, total_count=1, red_value=5, green_value=0,
                      blue_value=0, total_value=5)  # fmt: skip
        async with buses(deployment, "simulator") as (sim,):
            sim.publish_kept(keys.ITEM_LOG, log, history=5)
            async with buses(deployment, "logger", "controller-robot1") as (logger, controller):
                for reader in (logger, controller):
                    got = await reader.reliable(keys.ITEM_LOG, ItemLog, history=5).recv(ARRIVAL)
                    assert got.msg == log

    async def test_commands_and_odometry_cross_the_hosts(self, deployment: Deployment) -> None:
        """cmd_vel goes planner -> simulator and odometry simulator -> pose and planner, typed, through three routers."""
        async with buses(deployment, "simulator", "nav_planner-robot1", "pose-robot1") as (sim, planner, pose):
            commands = sim.reliable(keys.cmd_vel("robot1"), Twist)
            odom_pose = pose.latest(keys.odom("robot1"), Odometry)
            odom_planner = planner.latest(keys.odom("robot1"), Odometry)
            async with asyncio.timeout(ARRIVAL):
                while len(commands) == 0:
                    planner.publish(keys.cmd_vel("robot1"), Twist(stamp=0.5, linear_x=0.2, angular_z=0.1))
                    await asyncio.sleep(0.1)
                command = (await commands.recv()).msg
                assert (command.linear_x, command.angular_z) == (0.2, 0.1)
                odom = Odometry(stamp=0.6, x=-3.5, y=0.0, yaw=0.0, linear_x=0.2, angular_z=0.1)
                while odom_pose.value is None or odom_planner.value is None:
                    sim.publish(keys.odom("robot1"), odom)
                    await asyncio.sleep(0.1)
            assert odom_pose.value == odom_planner.value == odom

    async def test_services_answer_across_hosts(self, deployment: Deployment) -> None:
        """robot1's controller queries the sim host's item_assessment and its own planner's goal queryable."""
        async with buses(deployment, "item_assessment", "nav_planner-robot1", "controller-robot1") as (
            assessor,
            planner,
            controller,
        ):
            assessor.serve(keys.SVC_ITEM_ASSESSMENT, ItemAssessmentRequest, lambda _r: ItemAssessmentReply(found=False))
            planner.serve(keys.nav_goal("robot1"), NavGoal, lambda g: NavGoalResponse(goal_id=g.goal_id, accepted=True))
            for rel in (keys.SVC_ITEM_ASSESSMENT, keys.nav_goal("robot1")):
                await wait_queryable(controller, rel)
            request = ItemAssessmentRequest(items=[])
            reply = await controller.query(keys.SVC_ITEM_ASSESSMENT, request, ItemAssessmentReply, timeout=ARRIVAL)
            assert reply.found is False
            goal = NavGoal(goal_id="g2", x=1.0, y=0.5)
            assert (await controller.query(keys.nav_goal("robot1"), goal, NavGoalResponse, timeout=ARRIVAL)).accepted

    async def test_paced_clock_and_presence_cross_the_hosts(self, deployment: Deployment) -> None:
        """The simulator sees every robot process alive and the planner's pace acks as it sleeps on sim time."""
        everyone = [p for robot in ROBOTS for p in deployment.topology.robot_processes(robot)]
        async with buses(deployment, "simulator", *everyone) as (sim, *robots):
            alive = sim.alive(keys.ALL_ALIVE)
            paced = sim.alive(keys.ALL_PACE_ALIVE)
            acks = sim.reliable(keys.pace("nav_planner-robot1"), PaceAck)
            for name, bus in zip(everyone, robots, strict=True):
                bus.declare_token(keys.alive(name))
            planner = robots[everyone.index("nav_planner-robot1")]
            clock = Clock(planner, participant="nav_planner-robot1")
            await alive.wait_for(lambda tokens: {keys.alive(p) for p in everyone} <= tokens, ARRIVAL)
            await paced.wait_for(lambda tokens: keys.alive_pace("nav_planner-robot1") in tokens, ARRIVAL)
            sleeper = asyncio.create_task(clock.sleep_until(0.3))
            try:
                async with asyncio.timeout(ARRIVAL):
                    t = 0.0
                    while not sleeper.done():
                        t += 0.1
                        sim.publish(keys.CLOCK, ClockMsg(stamp=round(t, 3)))
                        await asyncio.wait({sleeper}, timeout=0.05)
                    ack = await acks.recv()
            finally:
                sleeper.cancel()
            assert ack.msg.participant == "nav_planner-robot1"
            assert ack.msg.awaiting == pytest.approx(0.3)


class TestSecureRouterProcess:
    def one_router(self, tmp_path: Path, listen: str) -> Path:
        topology = Topology(robots=("robot1",), cert_dir=tmp_path / "certs", sim_listen=listen, sim_endpoint=listen)
        make_certs(topology.cert_dir, servers=(SIM_ROUTER,))
        return write_deployment(topology, tmp_path / "zenoh").routers[SIM_ROUTER]

    def test_it_exits_0_on_sigterm(self, tmp_path: Path) -> None:
        """The file-driven router serves its TLS port and stops cleanly, without needing SIGKILL."""
        port = free_port()
        proc = start_secure_router(self.one_router(tmp_path, f"tls/127.0.0.1:{port}"))
        try:
            wait_port(port, timeout=STARTUP)
        finally:
            code = stop_group(proc, timeout=30)  # generous: the shared machine can be very loaded
        assert code == 0

    def test_it_refuses_a_remote_endpoint_on_this_machine(self, tmp_path: Path) -> None:
        """Without AURO_ZENOH_ALLOW_REMOTE=1 a config listening beyond loopback is refused with exit 2."""
        config = self.one_router(tmp_path, "tls/0.0.0.0:7447")
        env = {k: v for k, v in os.environ.items() if k != "AURO_ZENOH_ALLOW_REMOTE"}
        command = [sys.executable, "-m", "deploy.secure.router", "--zenoh-config", str(config)]
        done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=60, check=False)
        assert done.returncode == 2
        assert "not on loopback" in done.stderr
