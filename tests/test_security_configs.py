"""The secure deployment's generators without a bus: test certificates made with openssl, router
and client configs that zenoh parses and that agree with each other, access control that bars
exactly the non-owners, the committed examples, and the file-driven router's endpoint checks."""

from __future__ import annotations

import json
import stat
import subprocess
from pathlib import Path

import pytest
import zenoh

from bus_schema import registry
from bus_schema.zconfig import ConfigError
from deploy.secure import configs
from deploy.secure.certs import CertError, make_certs
from deploy.secure.configs import (
    SIM_ROUTER,
    Topology,
    TopologyError,
    access_control,
    faces,
    read_passwords,
    write_deployment,
)
from deploy.secure.router import settings_for

EXAMPLES = Path(configs.__file__).parent / "examples"


def topology(tmp_path: Path, robots: tuple[str, ...] = ("robot1", "robot2"), **kw: object) -> Topology:
    return Topology(robots=robots, cert_dir=tmp_path / "certs", **kw)  # type: ignore[arg-type]


def policy_subjects(acl: dict[str, object], policy_id: str) -> set[str]:
    policies = acl["policies"]
    assert isinstance(policies, list)
    return {s for p in policies if p["id"] == policy_id for s in p["subjects"]}


def put_grants(acl: dict[str, object]) -> dict[str, set[str]]:
    """Key -> the ids of the rules that allow a put on it."""
    rules = acl["rules"]
    assert isinstance(rules, list)
    granted: dict[str, set[str]] = {}
    for r in rules:
        if "put" in r["messages"] and "ingress" in r["flows"]:
            for key in r["key_exprs"]:
                granted.setdefault(key, set()).add(r["id"])
    return granted


def openssl(*args: str) -> str:
    return subprocess.run(["openssl", *args], capture_output=True, text=True, check=True).stdout


class TestCerts:
    def test_certificates_chain_to_the_ca_and_name_the_identity(self, tmp_path: Path) -> None:
        """Server and client certificates verify against the CA; CN is the name, servers cover 127.0.0.1."""
        made = make_certs(tmp_path, servers=("router-sim",), clients=("viewer",))
        for name in ("router-sim", "viewer"):
            pair = made.pair(name)
            assert "OK" in openssl("verify", "-CAfile", str(made.ca_certificate), str(pair.certificate))
            assert f"CN = {name}" in openssl("x509", "-in", str(pair.certificate), "-noout", "-subject")
            assert stat.S_IMODE(pair.private_key.stat().st_mode) == 0o600
        text = openssl("x509", "-in", str(made.pair("router-sim").certificate), "-noout", "-ext", "subjectAltName")
        assert "IP Address:127.0.0.1" in text
        assert "DNS:localhost" in text
        assert sorted(p.name for p in tmp_path.iterdir() if p.suffix not in {".pem"}) == []

    def test_a_name_that_is_not_one_word_is_refused(self, tmp_path: Path) -> None:
        """A certificate name with a slash or space would break the subject line and is refused."""
        with pytest.raises(CertError, match="must be letters"):
            make_certs(tmp_path, servers=("bad/name",))


class TestConfigs:
    def test_identities_follow_the_procfile(self, tmp_path: Path) -> None:
        """Fleet-wide Procfile entries join the sim router, `{robot}` entries their robot's router."""
        procfile = tmp_path / "Procfile"
        procfile.write_text("simulator: python -m simulator\nmapper: python -m m\nplanner-{robot}: python -m p --robot {robot}\n")
        sim, robot = configs.procfile_services(procfile)
        topo = topology(tmp_path, sim_services=sim, robot_services=robot)
        assert topo.local_identities(SIM_ROUTER) == ("simulator", "mapper", "viewer")
        assert topo.local_identities("router-robot2") == ("planner-robot2",)
        assert {"simulator", "controller-robot1", "nav_planner-robot1"} <= set(topology(tmp_path).service_identities)

    def test_every_file_parses_and_clients_point_at_their_own_router(self, tmp_path: Path) -> None:
        """Zenoh reads every generated file; each client connects where its host's router listens."""
        topo = topology(tmp_path)
        written = write_deployment(topo, tmp_path / "out")
        listening = {}
        for router, path in written.routers.items():
            config = zenoh.Config.from_file(str(path))
            listening[router] = json.loads(config.get_json("listen/endpoints"))
            assert json.loads(config.get_json("scouting/multicast/enabled")) is False
        assert listening[SIM_ROUTER] == [topo.sim_listen]
        for identity, path in written.clients.items():
            config = zenoh.Config.from_file(str(path))
            assert json.loads(config.get_json("connect/endpoints")) == listening[topo.router_of(identity)]
            assert json.loads(config.get_json("transport/auth/usrpwd/user")) == identity
            assert json.loads(config.get_json("scouting/multicast/enabled")) is False
        robot_router = zenoh.Config.from_file(str(written.routers["router-robot1"]))
        assert json.loads(robot_router.get_json("connect/endpoints")) == [topo.sim_endpoint]

    def test_dictionaries_hold_exactly_the_local_users_and_secrets_are_private(self, tmp_path: Path) -> None:
        """The sim router knows sim-host services, viewers and robot links; a robot router its own services."""
        topo = topology(tmp_path)
        written = write_deployment(topo, tmp_path / "out")
        sim_users = set(read_passwords(written.dictionaries[SIM_ROUTER]))
        assert sim_users == {*topo.sim_services, "viewer", "router-robot1", "router-robot2"}
        assert set(read_passwords(written.dictionaries["router-robot1"])) == set(topo.robot_processes("robot1"))
        everything = read_passwords(written.passwords)
        for path in (*written.dictionaries.values(), *written.routers.values(), *written.clients.values()):
            assert stat.S_IMODE(path.stat().st_mode) == 0o600
        assert everything["router-robot1"] in written.routers["router-robot1"].read_text()
        assert everything["nav_planner-robot1"] in written.clients["nav_planner-robot1"].read_text()

    def test_given_passwords_are_kept_and_missing_ones_drawn(self, tmp_path: Path) -> None:
        """A password file fixes some users' passwords; every other user gets a fresh random one."""
        written = write_deployment(topology(tmp_path, ("robot1",)), tmp_path / "out", {"viewer": "view-only"})
        table = read_passwords(written.passwords)
        assert table["viewer"] == "view-only"
        assert len({table[u] for u in ("simulator", "logger", "pose-robot1")}) == 3

    def test_malformed_password_lines_are_refused(self, tmp_path: Path) -> None:
        """A password file line without `user:password` names the line that is wrong."""
        path = tmp_path / "pw.txt"
        path.write_text("# comment\nviewer:ok\nno-separator\n")
        with pytest.raises(TopologyError, match=":3: expected user:password"):
            read_passwords(path)

    @pytest.mark.parametrize(
        ("kwargs", "message"),
        [
            ({"robots": ()}, "at least one robot"),
            ({"robots": ("robot1", "robot1")}, "repeat"),
            ({"robots": ("robot1",), "sim_endpoint": "tcp/127.0.0.1:7447"}, "not TLS"),
            ({"robots": ("robot1",), "robot_endpoints": {"robot9": "tls/127.0.0.1:1"}}, "unknown robots"),
            ({"robots": ("robot1",), "viewers": ("simulator",)}, "clash"),
            ({"robots": ("robot1",), "sim_services": ("logger",)}, "runs no 'simulator'"),
            ({"robots": ("robot1",), "robot_services": ("pose",)}, "must hold"),
        ],
    )
    def test_inconsistent_topologies_are_refused(self, tmp_path: Path, kwargs: dict[str, object], message: str) -> None:
        """Topology refuses what cannot give consistent files, saying what is wrong."""
        with pytest.raises(TopologyError, match=message):
            Topology(cert_dir=tmp_path, **kwargs)  # type: ignore[arg-type]

    def test_committed_examples_match_the_generator(self, tmp_path: Path) -> None:
        """deploy/secure/examples is exactly what `--examples` writes: the docs cannot drift."""
        written = configs.write_examples(tmp_path)
        assert sorted(p.name for p in written) == sorted(p.name for p in EXAMPLES.glob("*.json5"))
        for path in written:
            assert path.read_text() == (EXAMPLES / path.name).read_text(), path.name
            zenoh.Config.from_file(str(path))


class TestAccessControlRules:
    def test_only_the_planner_or_its_link_may_send_cmd_vel(self, tmp_path: Path) -> None:
        """robot1's cmd_vel is granted to the planner (robot router) or robot1's link (sim router), and to no other face."""
        topo = topology(tmp_path)
        for router, holder in ((SIM_ROUTER, "router-robot1"), ("router-robot1", "nav_planner-robot1")):
            acl = access_control(topo, router)
            assert policy_subjects(acl, "publish-nav_planner-robot1") == {holder}
            assert put_grants(acl)["auro/robot1/cmd_vel"] == {"publish-nav_planner-robot1"}

    def test_every_face_watches_and_the_viewer_sends_only_reads(self, tmp_path: Path) -> None:
        """Every face may subscribe and receive on the namespace; the viewer holds no grant but the
        queries anyone may make, and those are reads (no param/set, no NavigateToPose)."""
        topo = topology(tmp_path, namespace="fleet")
        acl = access_control(topo, SIM_ROUTER)
        assert acl["default_permission"] == "deny"
        assert policy_subjects(acl, "bus") == {f.id for f in faces(topo, SIM_ROUTER)}
        assert isinstance(acl["rules"], list) and isinstance(acl["policies"], list)
        rules = {r["id"]: r for r in acl["rules"]}
        assert rules["watch"]["key_exprs"] == rules["deliver"]["key_exprs"]
        assert rules["watch"]["key_exprs"] == ["fleet/**", "fleet/item_log/@adv/**", "fleet/sim/estop/@adv/**",
                                               *(f"fleet/{r}/nav/status/@adv/**" for r in topo.robots)]  # fmt: skip
        assert set(rules["watch"]["messages"]) == {"declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"}
        assert rules["deliver"]["flows"] == ["egress"]
        held = {p["id"] for p in acl["policies"] if "viewer" in p["subjects"]}
        assert held == {"bus", "watch-services", "history", "history-readers"}  # reads: queries and a reader's token
        assert {"fleet/svc/item_assessment", "fleet/svc/random_goal", "fleet/simulator/param/get"} <= set(
            rules["watch-services"]["key_exprs"]
        )
        assert not any(k.endswith("/param/set") or "/nav/" in k for k in rules["watch-services"]["key_exprs"])
        assert all(r["permission"] == "allow" and r["flows"] == ["ingress"] for r in rules.values() if r["id"] != "deliver")

    def test_a_process_params_are_set_only_from_its_own_side(self, tmp_path: Path) -> None:
        """A robot process's param/set may be queried only by faces carrying its robot's processes, a
        fleet process's only by faces carrying the sim host's; param/get by every service and viewer."""
        topo = topology(tmp_path)
        sim, robot1 = access_control(topo, SIM_ROUTER), access_control(topo, "router-robot1")
        rules = {r["id"]: r for r in sim["rules"]}  # type: ignore[attr-defined]
        planners = registry.process_names(registry.BY_KEY["{process}/param/set"].publishers, ["robot1"])
        robot1_sets = {f"auro/{p}/param/set" for p in planners if p.endswith("-robot1")}
        assert robot1_sets <= set(rules["call-robot1"]["key_exprs"])
        assert "auro/robot1/nav/goal" in rules["call-robot1"]["key_exprs"]
        assert rules["call-robot1"]["permission"] == "allow" and rules["call-robot1"]["messages"] == ["query"]
        other_calls = {k for r in sim["rules"] if "query" in r["messages"] and r["id"] != "call-robot1" for k in r["key_exprs"]}  # type: ignore[attr-defined]
        assert not robot1_sets & other_calls
        assert policy_subjects(sim, "call-robot1") == {"router-robot1"}
        assert "auro/random_goal/param/set" in rules["call-sim"]["key_exprs"]
        assert "router-robot1" not in policy_subjects(sim, "call-sim")
        assert policy_subjects(robot1, "call-sim") == policy_subjects(robot1, "call-robot2") == {"router-sim"}
        assert "auro/nav_planner-robot2/param/get" in rules["call-services"]["key_exprs"]
        assert "auro/nav_planner-robot2/param/get" in rules["watch-services"]["key_exprs"]
        assert policy_subjects(sim, "watch-services") == {"viewer"}

    def test_what_a_face_sends_is_granted_on_concrete_keys_only(self, tmp_path: Path) -> None:
        """No grant holds a wildcard but in a kept key's history space (zenoh would let `*/param/set`
        past a deny on each key); each
        process serves its own param queryables, the planner its robot's NavigateToPose."""
        topo = topology(tmp_path)
        acl = access_control(topo, "router-robot1")
        grants = [r for r in acl["rules"] if r["id"] not in ("deliver", "watch")]  # type: ignore[attr-defined]
        # Wildcards only inside a kept key's own history space (`item_log/@adv/**`).
        assert grants and all("*" not in k.split("/@adv/")[0] for r in grants for k in r["key_exprs"])
        rules = {r["id"]: r for r in acl["rules"]}  # type: ignore[attr-defined]
        assert set(rules["serve-nav_planner-robot1"]["key_exprs"]) == {
            "auro/robot1/nav/goal", "auro/robot1/nav/cancel", "auro/robot1/nav/through_poses", "auro/robot1/nav/result",
            *(f"auro/robot1/nav/behaviour/{b}" for b in ("spin", "backup", "drive_on_heading", "wait", "clear_costmap")),
            "auro/nav_planner-robot1/param/get", "auro/nav_planner-robot1/param/set",
        }  # fmt: skip
        assert policy_subjects(acl, "serve-nav_planner-robot1") == {"nav_planner-robot1"}
        assert policy_subjects(acl, "serve-nav_planner-robot2") == {"router-sim"}

    def test_the_world_and_the_sensors_are_the_registrys_simulator_topics(self, tmp_path: Path) -> None:
        """Only the simulator puts the topics the registry lists it as the publisher of; estop, a tool's, any service."""
        granted = put_grants(access_control(topology(tmp_path), SIM_ROUTER))
        world = {f"auro/{e.key}" for e in registry.topics() if e.publishers == ("simulator",) and not e.per_robot}
        sensors = {f"auro/robot2/{k}" for k in ("odom", "scan", "items", "camera")}
        assert world >= {"auro/clock", "auro/item_log", "auro/sim/truth"}
        assert {k for k, ids in granted.items() if ids <= {"publish-simulator", "keep-simulator"}} >= world | sensors
        assert granted["auro/estop"] == {"publish-services"}

    def test_subjects_bind_the_username_to_the_certificate(self, tmp_path: Path) -> None:
        """With mTLS each subject needs the username and the certificate of one identity; without, the name only."""
        by_id = {f.id: f.subject for f in faces(topology(tmp_path), SIM_ROUTER)}
        assert by_id["simulator"] == {"id": "simulator", "usernames": ["simulator"], "cert_common_names": ["simulator"]}
        upstream = {f.id: f.subject for f in faces(topology(tmp_path), "router-robot1")}["router-sim"]
        assert upstream == {"id": "router-sim", "cert_common_names": ["router-sim"]}
        no_mtls = {f.id: f.subject for f in faces(topology(tmp_path, mtls=False), SIM_ROUTER)}
        assert no_mtls["simulator"] == {"id": "simulator", "usernames": ["simulator"]}
        with pytest.raises(TopologyError, match="keep mtls on"):
            faces(topology(tmp_path, mtls=False), "router-robot1")


class TestSecureRouterSettings:
    def test_the_files_endpoints_are_kept_and_checked(self, tmp_path: Path) -> None:
        """The router takes listen/connect from its file, and they pass the loopback check."""
        written = write_deployment(topology(tmp_path), tmp_path / "out")
        settings = settings_for(written.routers["router-robot2"])
        assert settings.mode == "router"
        assert settings.listen == ("tls/127.0.0.1:7449",)
        assert settings.connect == ("tls/127.0.0.1:7447",)

    def test_a_remote_endpoint_needs_allow_remote(self, tmp_path: Path) -> None:
        """A router file listening on a LAN address is refused unless remote endpoints are allowed."""
        topo = topology(tmp_path, sim_listen="tls/0.0.0.0:7447", sim_endpoint="tls/sim.example:7447")
        written = write_deployment(topo, tmp_path / "out")
        with pytest.raises(ConfigError, match="not on loopback"):
            settings_for(written.routers[SIM_ROUTER])
        assert settings_for(written.routers[SIM_ROUTER], allow_remote=True).listen == ("tls/0.0.0.0:7447",)

    def test_a_missing_file_is_refused(self, tmp_path: Path) -> None:
        """A config path that does not exist is a ConfigError naming it."""
        with pytest.raises(ConfigError, match="does not exist"):
            settings_for(tmp_path / "nope.json5")
