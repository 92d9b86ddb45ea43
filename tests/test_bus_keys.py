"""Key expressions: the intended intersects / includes relations between builders and patterns."""

from __future__ import annotations

import pytest
import zenoh

from bus_schema import keys


def ke(rel: str, namespace: str = keys.DEFAULT_NAMESPACE) -> zenoh.KeyExpr:
    return zenoh.KeyExpr(keys.absolute(rel, namespace))


ROBOT_KEYS = [keys.cmd_vel, keys.odom, keys.scan, keys.items, keys.camera, keys.pose, keys.state,
              keys.nav_goal, keys.nav_cancel, keys.nav_feedback, keys.nav_status, keys.nav_plan,
              keys.nav_through_poses, keys.nav_result]  # fmt: skip
GLOBAL_KEYS = [keys.CLOCK, keys.ITEM_HOLDERS, keys.ITEM_LOG, keys.ESTOP, keys.SIM_TRUTH, keys.SIM_MISSION,
               keys.SVC_ITEM_ASSESSMENT, keys.SVC_RANDOM_GOAL]  # fmt: skip


class TestBuilders:
    def test_builders_give_the_design_keys(self) -> None:
        """Builders produce the keys of DESIGN section 4 under the `auro` prefix."""
        assert keys.absolute(keys.odom("robot1")) == "auro/robot1/odom"
        assert keys.absolute(keys.cmd_vel("robot2")) == "auro/robot2/cmd_vel"
        assert keys.absolute(keys.CLOCK) == "auro/clock"
        assert keys.absolute(keys.SVC_ITEM_ASSESSMENT) == "auro/svc/item_assessment"
        assert keys.absolute(keys.alive("controller-robot1")) == "auro/alive/controller-robot1"
        assert keys.nav_goal("robot3").startswith("robot3/nav/")

    @pytest.mark.parametrize("bad", ["*", "**", "robot1/x", "", "a b", "$*"])
    def test_builders_refuse_wildcards_and_separators(self, bad: str) -> None:
        """A robot id that is not one plain chunk is refused, so no builder yields a wildcard."""
        with pytest.raises(ValueError, match="plain key chunk"):
            keys.odom(bad)

    def test_relative_strips_only_its_namespace(self) -> None:
        """relative() removes the bus namespace and leaves foreign keys alone."""
        assert keys.relative("auro/robot1/odom") == "robot1/odom"
        assert keys.relative("t1/clock", "t1") == "clock"
        assert keys.relative("other/clock", "t1") == "other/clock"

    def test_concrete_keys_hold_no_wildcard(self) -> None:
        """Every builder's key is concrete: it includes only itself."""
        for fn in ROBOT_KEYS:
            key = ke(fn("robot1"))
            assert "*" not in str(key)
            assert key.includes(key)
        for rel in GLOBAL_KEYS:
            assert "*" not in rel


class TestPatternRelations:
    @pytest.mark.parametrize(
        ("pattern", "builder"),
        [(keys.ALL_POSES, keys.pose), (keys.ALL_STATES, keys.state), (keys.ALL_SCANS, keys.scan),
         (keys.ALL_ITEMS, keys.items), (keys.ALL_CAMERAS, keys.camera), (keys.ALL_PLANS, keys.nav_plan),
         (keys.ALL_NAV_STATUS, keys.nav_status)],
    )  # fmt: skip
    def test_robot_pattern_includes_its_key_for_every_robot_and_nothing_else(self, pattern: str, builder: object) -> None:
        """`*/pose` and friends include that key of every robot, and no other robot key."""
        assert callable(builder)
        for robot in ("robot1", "robot2", "robot3"):
            assert ke(pattern).includes(ke(builder(robot)))
            for other in ROBOT_KEYS:
                if other is not builder:
                    assert not ke(pattern).intersects(ke(other(robot))), (pattern, other(robot))

    def test_all_includes_every_key(self) -> None:
        """`**` under the namespace includes every key the bus carries."""
        everything = [*GLOBAL_KEYS, *(fn("robot1") for fn in ROBOT_KEYS), keys.alive("x"), keys.pace("x")]
        for rel in everything:
            assert ke(keys.ALL).includes(ke(rel))

    def test_alive_pattern_sees_processes_but_not_pace_tokens(self) -> None:
        """`alive/*` matches process tokens only; pacing tokens live one level deeper."""
        assert ke(keys.ALL_ALIVE).includes(ke(keys.alive("controller-robot1")))
        assert ke(keys.ALL_ALIVE).includes(ke(keys.alive("simulator")))
        assert not ke(keys.ALL_ALIVE).intersects(ke(keys.alive_pace("controller-robot1")))
        assert ke(keys.ALL_PACE_ALIVE).includes(ke(keys.alive_pace("controller-robot1")))
        assert not ke(keys.ALL_PACE_ALIVE).intersects(ke(keys.alive("simulator")))

    def test_pace_pattern_matches_acks_only(self) -> None:
        """`pace/*` matches every participant's acks and not their liveliness tokens."""
        assert ke(keys.ALL_PACE).includes(ke(keys.pace("nav_planner-robot2")))
        assert not ke(keys.ALL_PACE).intersects(ke(keys.alive_pace("nav_planner-robot2")))

    def test_global_keys_are_disjoint(self) -> None:
        """No two global keys intersect (a subscriber never gets another topic's payloads)."""
        for i, a in enumerate(GLOBAL_KEYS):
            for b in GLOBAL_KEYS[i + 1 :]:
                assert not ke(a).intersects(ke(b)), (a, b)

    def test_namespaces_isolate(self) -> None:
        """A pattern under one namespace never intersects keys of another namespace."""
        assert not ke(keys.ALL, "t1").intersects(ke(keys.CLOCK, "t2"))
        assert ke(keys.ALL, "t1").includes(ke(keys.CLOCK, "t1"))

    def test_robot_keys_of_different_robots_are_disjoint(self) -> None:
        """robot1's odometry never reaches a robot2 subscriber."""
        assert not ke(keys.odom("robot1")).intersects(ke(keys.odom("robot2")))
        assert not ke(keys.cmd_vel("robot1")).intersects(ke(keys.cmd_vel("robot10")))
