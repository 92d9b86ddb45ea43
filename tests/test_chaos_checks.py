"""The pure checks of `auro chaos`: double claims from fleet states, maps and ground truth; log.csv
row by row against the simulator's item logs; summary.json's referee block; the strategy and
clean-run arguments."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bus_schema.messages import Colour, FleetState, ItemLog, ItemTruth, SimTruth, WorldItem, WorldItems
from deploy.chaos import ChaosOptions, check_against_simulator, check_strategy, load_clean, referee_violations
from deploy.claim_audit import ClaimAudit


def world(stamp: float, *tracks: tuple[int, Colour, float, float], predicted: bool = False) -> WorldItems:
    return WorldItems(
        stamp=stamp,
        items=[
            WorldItem(
                item_id=i, colour=c, value=5, x=x, y=y, sigma=0.05, observations=3, last_seen=stamp,
                cluster_x=0.0, cluster_y=0.0, predicted=predicted,
            )
            for i, c, x, y in tracks
        ],
    )


def truth(stamp: float, *items: tuple[int, Colour, float, float]) -> SimTruth:
    return SimTruth(
        stamp=stamp,
        robots=[],
        items=[ItemTruth(item_id=i, colour=c, value=5, x=x, y=y, cluster=0) for i, c, x, y in items],
        score=0,
    )


def state(robot: str, stamp: float, claimed: list[int]) -> FleetState:
    return FleetState(stamp=stamp, robot_id=robot, want=claimed, claimed=claimed)


RED = Colour.RED


class TestClaimAudit:
    def test_disjoint_claims_on_distinct_items_are_no_double_claim(self) -> None:
        """Two robots claiming tracks of two different true items: nothing found, claims counted."""
        audit = ClaimAudit()
        audit.on_truth(truth(1.0, (0, RED, 0.0, 0.0), (1, RED, 0.5, 0.0)))
        audit.on_fleet_state(state("robot1", 0.9, [10]))
        audit.on_fleet_state(state("robot2", 0.9, [11]))
        audit.on_world(world(1.0, (10, RED, 0.02, 0.0), (11, RED, 0.48, 0.0)))
        assert audit.advance(final=True) == []
        assert audit.checks == 1 and audit.claims_seen == 2

    def test_one_track_id_listed_by_two_robots_is_an_id_double_claim(self) -> None:
        audit = ClaimAudit()
        audit.on_fleet_state(state("robot1", 0.9, [10]))
        audit.on_fleet_state(state("robot2", 0.95, [10]))
        audit.on_world(world(1.0, (10, RED, 0.0, 0.0)))
        found = audit.advance(final=True)
        assert [(d.kind, d.robots, d.track_ids) for d in found] == [("id", ("robot1", "robot2"), (10,))]

    def test_two_tracks_of_one_true_item_claimed_by_two_robots_is_an_item_double_claim(self) -> None:
        audit = ClaimAudit()
        audit.on_truth(truth(1.0, (7, RED, 0.0, 0.0), (8, RED, 1.0, 0.0)))
        audit.on_fleet_state(state("robot1", 0.9, [10]))
        audit.on_fleet_state(state("robot2", 0.9, [11]))
        audit.on_world(world(1.0, (10, RED, 0.05, 0.0), (11, RED, -0.05, 0.05)))
        found = audit.advance(final=True)
        assert [(d.kind, d.robots, d.track_ids, d.item_id) for d in found] == [("item", ("robot1", "robot2"), (10, 11), 7)]

    def test_a_state_stamped_after_the_map_or_too_old_holds_no_claim(self) -> None:
        """Claims count from the robot's newest state at or before the map's stamp, within state_stale."""
        audit = ClaimAudit(state_stale=10.0)
        audit.on_fleet_state(state("robot1", 1.1, [10]))  # after the map
        audit.on_fleet_state(state("robot2", 0.9, [10]))
        audit.on_world(world(1.0, (10, RED, 0.0, 0.0)))
        assert audit.advance(final=True) == []
        audit.on_fleet_state(state("robot3", 0.0, [20]))
        audit.on_fleet_state(state("robot2", 10.5, [20]))
        audit.on_world(world(12.0, (20, RED, 0.0, 0.0)))
        assert audit.advance(final=True) == []
        assert audit.claims_at(12.0) == {"robot2": (20,)}

    def test_a_release_delivered_late_is_still_applied_by_stamp(self) -> None:
        """robot1 let go of 10 before robot2 got it; the release arrives after the map: no double claim."""
        audit = ClaimAudit(lag=0.5)
        audit.on_fleet_state(state("robot1", 0.5, [10]))
        audit.on_fleet_state(state("robot2", 1.0, [10]))
        audit.on_world(world(1.0, (10, RED, 0.0, 0.0)))
        assert audit.advance() == []  # not evaluated yet: within the lag of the newest stamp
        audit.on_fleet_state(state("robot1", 0.9, []))
        audit.on_world(world(1.6, (10, RED, 0.0, 0.0)))
        assert audit.advance() == []
        assert audit.checks == 1

    def test_predicted_tracks_and_far_tracks_resolve_to_no_item(self) -> None:
        audit = ClaimAudit(resolve_radius=0.25)
        audit.on_truth(truth(1.0, (7, RED, 0.0, 0.0)))
        audit.on_fleet_state(state("robot1", 0.9, [10]))
        audit.on_fleet_state(state("robot2", 0.9, [11]))
        audit.on_world(world(1.0, (10, RED, 0.0, 0.0), (11, RED, 0.0, 0.4)))
        assert audit.advance(final=True) == []
        audit.on_world(world(1.1, (10, RED, 0.0, 0.0), (11, RED, 0.0, 0.1), predicted=True))
        assert audit.advance(final=True) == []


def item_log(tick: int, value: int) -> ItemLog:
    return ItemLog(stamp=round(tick * 0.1, 1), red_count=value // 5, green_count=0, blue_count=0, total_count=value // 5,
                   red_value=value, green_value=0, blue_value=0, total_value=value)  # fmt: skip


def write_csv(path: Path, rows: list[ItemLog]) -> None:
    lines = ["counter,red_count,green_count,blue_count,total_count,red_value,green_value,blue_value,total_value,sim_time"]
    for n, m in enumerate(rows, 1):
        lines.append(f"{n},{m.red_count},0,0,{m.total_count},{m.red_value},0,0,{m.total_value},{m.stamp:.1f}")
    path.write_text("\n".join(lines) + "\n")


class TestAgainstSimulator:
    def test_every_item_log_with_its_row_is_whole(self, tmp_path: Path) -> None:
        logs = {k: item_log(k, 5 * (k // 10)) for k in range(31)}
        write_csv(tmp_path / "log.csv", list(logs.values()))
        check = check_against_simulator(tmp_path / "log.csv", logs, 3.0)
        assert check.ok and check.sim_item_logs == 31, check

    def test_a_missing_row_a_wrong_row_and_a_gap_in_the_record_are_each_counted(self, tmp_path: Path) -> None:
        logs = {k: item_log(k, 5 * (k // 10)) for k in range(31)}
        rows = [m for k, m in logs.items() if k != 12]
        rows[20] = item_log(21, 50)  # the simulator said 10
        write_csv(tmp_path / "log.csv", rows)
        del logs[30]
        check = check_against_simulator(tmp_path / "log.csv", logs, 3.0)
        assert (check.rows_missing, check.rows_differ, check.ticks_unrecorded, check.rows_unexplained) == (1, 1, 1, 1)
        assert not check.ok


class TestReferee:
    @pytest.mark.parametrize(
        ("block", "expected"),
        [
            ({"violations": 0}, (True, 0)),
            ({"violations": 3}, (True, 3)),
            ({"violations": [{"rule": "inside_obstacle"}]}, (True, 1)),
            ({"violations": {"arena": 0, "holder": 2}}, (True, 2)),
            ({"contacts": 4}, (True, None)),
        ],
    )
    def test_violations_are_read_from_the_referee_block(
        self, block: dict[str, object], expected: tuple[bool, int | None]
    ) -> None:
        present, count, _ = referee_violations({"referee": block})
        assert (present, count) == expected

    def test_an_absent_block_says_so(self) -> None:
        present, count, note = referee_violations({"score": 10})
        assert (present, count) == (False, None) and "no referee block" in note


class TestArguments:
    def test_an_unknown_strategy_is_refused_naming_the_known_ones(self) -> None:
        with pytest.raises(ValueError, match=r"must be one of .*fleet"):
            check_strategy("nonsense")
        check_strategy("fleet")
        check_strategy("seed")

    def test_a_clean_run_of_another_mission_is_refused(self, tmp_path: Path) -> None:
        options = ChaosOptions(out=tmp_path, duration=60.0, robots=3, seed=2)
        summary = {"seed": 2, "robots": 3, "duration": 60.0, "strategy": "fleet", "score": 95, "exit_code": 0,
                   "restarts": {"logger": 0}}  # fmt: skip
        (tmp_path / "summary.json").write_text(json.dumps(summary))
        assert load_clean(tmp_path, options) == 95
        (tmp_path / "summary.json").write_text(json.dumps(summary | {"seed": 3}))
        with pytest.raises(ValueError, match="another mission"):
            load_clean(tmp_path, options)
        (tmp_path / "summary.json").write_text(json.dumps(summary | {"restarts": {"logger": 1}}))
        with pytest.raises(ValueError, match="not a clean"):
            load_clean(tmp_path, options)
