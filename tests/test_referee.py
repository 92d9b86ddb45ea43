"""The referee: the simulator's per-step rule checks on a real pybullet arena and synthetic item
state, and `auro referee OUT` re-checking a run folder offline and comparing with summary.json."""

from __future__ import annotations

import json
import math
import random
from pathlib import Path
from typing import Any

import numpy as np
import pybullet as pb
import pytest

from bus_schema.messages import Colour
from deploy import cli
from deploy.bench import results
from deploy.referee import distances
from simulator.engine import SimConfig, Simulation
from simulator.referee import CLEARANCE_REACH, Referee, TruthLog, write_json_atomic

RED, GREEN = Colour.RED, Colour.GREEN
ZERO = dict.fromkeys(Colour, 0)


def make(robots: int = 2, truth: Path | None = None) -> tuple[Simulation, Referee]:
    sim = Simulation(SimConfig(robots=robots, seed=0))
    log = TruthLog(truth) if truth is not None else None
    return sim, Referee(sim.arena, sim.robot_ids, [i.colour for i in sim.rules.items], truth=log, seed=0, dt=0.01)


def drive(sim: Simulation, referee: Referee, steps: int, linear: float = 0.26, angular: float = 0.0) -> None:
    for _ in range(steps):
        for rid in sim.robot_ids:
            sim.command(rid, linear, angular)
        sim.step()
        referee.check(sim)


class TestBodies:
    def test_driving_into_walls_breaks_no_rule(self) -> None:
        """Robots pushed against the walls for 30 sim s: no contact, no violation, clearance about the engine's skin."""
        sim, referee = make(robots=3)
        try:
            drive(sim, referee, 1500)
            drive(sim, referee, 1500, angular=0.4)
        finally:
            sim.close()
        block = referee.block()
        assert block["steps"] == 3000
        assert block["violations"] == 0, block["first"]
        assert block["contacts"] == 0
        assert 0.0 < block["worst_clearance_m"] < 0.005  # pressed against a wall: the engine keeps ~1 mm

    def test_body_inside_an_obstacle_is_one_penetration(self) -> None:
        """A robot put inside the rotated cube is caught on the first step and counted once while it stays."""
        sim, referee = make()
        try:
            sim.teleport("robot1", (-1.0, 1.0, 0.3))
            for _ in range(5):
                referee.bodies(sim.time, [r.pose for r in sim.robots])
        finally:
            sim.close()
        assert referee.by_rule["penetration"] == 1
        assert referee.violations == 1
        assert referee.contacts == 1
        assert referee.worst_clearance < -0.1
        assert "robot1" in referee.first[0].text and "cube_rotated" in referee.first[0].text

    def test_overlapping_robots_and_a_body_outside_the_arena(self) -> None:
        """Two robots on one spot penetrate each other; a robot beyond the far wall is outside the arena."""
        sim, referee = make()
        try:
            sim.teleport("robot1", (0.0, 0.0, 0.0))
            sim.teleport("robot2", (0.1, 0.0, 0.5))
            referee.bodies(0.0, [r.pose for r in sim.robots])
            assert referee.by_rule["penetration"] == 1
            sim.teleport("robot2", (3.5, 0.0, 0.0))
            referee.bodies(0.01, [r.pose for r in sim.robots])
            assert referee.by_rule["outside_arena"] == 1  # wholly beyond the far wall: touching nothing
            assert referee.by_rule["penetration"] == 1
            sim.teleport("robot2", (3.05, 0.0, 0.0))
            referee.bodies(0.02, [r.pose for r in sim.robots])
        finally:
            sim.close()
        assert referee.by_rule["outside_arena"] == 1  # it never came back inside: the same violation
        assert referee.by_rule["penetration"] == 2  # now robot2 sits in the far wall

    def test_far_from_everything_the_clearance_stays_at_its_cap(self) -> None:
        """Robots at their start poses: nothing within reach, so the worst clearance is the cap."""
        sim, referee = make()
        try:
            referee.bodies(0.0, [r.pose for r in sim.robots])
        finally:
            sim.close()
        assert referee.worst_clearance == CLEARANCE_REACH
        assert referee.violations == 0


def items(referee: Referee, stamp: float, poses: list[tuple[float, float, float]], **state: Any) -> None:
    base: dict[str, Any] = {
        "held": {"robot1": None, "robot2": None},
        "item_holders": [None, None, None],
        "item_colours": [RED, GREEN, RED],
        "counts": ZERO,
        "values": ZERO,
    }
    referee.items(stamp, poses, **(base | state))


HOME = [(-3.5, 1.0, 0.0), (-3.5, -1.0, 0.0)]  # both robots strictly inside the home zone
FIELD = [(0.0, 2.0, 0.0), (0.0, -2.0, 0.0)]


class TestItems:
    @pytest.fixture
    def referee(self) -> Any:
        sim = Simulation(SimConfig(robots=2, seed=0))
        yield Referee(sim.arena, sim.robot_ids, [RED, GREEN, RED])
        sim.close()

    def test_a_pickup_and_a_delivery_in_home_are_legal(self, referee: Referee) -> None:
        """Pick up a red item in the field, let go of it in home with the tally +1 red (+5)."""
        items(referee, 0.1, FIELD, held={"robot1": 0, "robot2": None}, item_holders=["robot1", None, None])
        items(referee, 0.2, HOME, counts=ZERO | {RED: 1}, values=ZERO | {RED: 5})
        assert referee.violations == 0

    def test_two_holders_are_caught(self, referee: Referee) -> None:
        """Both robots hold item 1: one two_holders violation, not one per check."""
        for stamp in (0.1, 0.2, 0.3):
            items(referee, stamp, FIELD, held={"robot1": 1, "robot2": 1}, item_holders=[None, "robot1", None])
        assert referee.by_rule["two_holders"] == 1
        assert "item 1 held by robot1 and robot2" in referee.first[0].text

    def test_a_score_change_outside_home_is_unexplained(self, referee: Referee) -> None:
        """A robot lets go of its item in the field while the tally grows: unexplained, and a drop outside home."""
        items(referee, 0.1, FIELD, held={"robot1": 0, "robot2": None}, item_holders=["robot1", None, None])
        items(referee, 0.2, FIELD, counts=ZERO | {RED: 1}, values=ZERO | {RED: 5})
        assert referee.by_rule["score_unexplained"] == 1
        assert referee.by_rule["drop_outside_home"] == 1

    def test_a_wrong_value_and_a_changed_item_count_are_caught(self, referee: Referee) -> None:
        """A delivery in home scored at the wrong value, then an item vanishing."""
        items(referee, 0.1, FIELD, held={"robot1": 1, "robot2": None}, item_holders=[None, "robot1", None])
        items(referee, 0.2, HOME, counts=ZERO | {GREEN: 1}, values=ZERO | {GREEN: 15})
        assert referee.by_rule["score_unexplained"] == 1
        items(referee, 0.3, HOME, item_holders=[None, None], item_colours=[RED, GREEN], counts=ZERO | {GREEN: 1},
              values=ZERO | {GREEN: 15})  # fmt: skip
        assert referee.by_rule["item_count"] == 1


# --- auro referee OUT ---------------------------------------------------------------------------


def run_folder(out: Path, into_obstacle: bool = False) -> dict[str, Any]:
    """A real simulation with its referee writing truth.jsonl and referee.json into `out`, and a
    summary.json holding the block as `auro up` writes it; returns the block."""
    sim, referee = make(robots=2, truth=out / "truth.jsonl")
    try:
        drive(sim, referee, 300, angular=0.3)
        if into_obstacle:
            sim.teleport("robot1", (1.0, -1.0, 0.0))
            referee.check(sim)
        drive(sim, referee, 300, linear=0.2, angular=-0.5)
    finally:
        referee.finish(sim.time)
        write_json_atomic(out / "referee.json", {**referee.block(), "stamp": sim.time, "final": True})
        sim.close()
    block = cli.referee.load_block(out)
    (out / "summary.json").write_text(json.dumps({"robots": 2, "referee": block}), encoding="utf-8")
    assert block is not None
    return block


class TestOffline:
    def test_a_clean_run_passes_and_agrees(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """A clean run: exit 0, offline agrees with the block."""
        block = run_folder(tmp_path)
        assert block["violations"] == 0 and block["steps"] == 600
        assert cli.main(["referee", str(tmp_path)]) == 0
        text = capsys.readouterr().out
        assert "agrees with summary.json" in text and "OK: no rule broken" in text

    def test_a_run_with_a_body_in_an_obstacle_fails_but_agrees(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """The offline geometry finds the same penetration as pybullet did: exit 1, no disagreement."""
        block = run_folder(tmp_path, into_obstacle=True)
        assert block["by_rule"]["penetration"] == 1
        assert cli.main(["referee", str(tmp_path)]) == 1
        text = capsys.readouterr().out
        assert "penetration: 1" in text and "cube" in text
        assert "DISAGREE" not in text and "FAILED" in text

    def test_a_summary_that_hides_a_violation_disagrees(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """summary.json claims 0 violations where truth.jsonl holds one: exit 1 with the disagreement."""
        block = run_folder(tmp_path, into_obstacle=True)
        block = block | {"violations": 0, "by_rule": dict.fromkeys(block["by_rule"], 0)}
        (tmp_path / "summary.json").write_text(json.dumps({"referee": block}), encoding="utf-8")
        assert cli.main(["referee", str(tmp_path)]) == 1
        assert "DISAGREE penetration: simulator 0, offline 1" in capsys.readouterr().out

    def test_a_cut_last_line_is_tolerated(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """A simulator killed mid-line: the whole lines are checked and the missing end is reported."""
        run_folder(tmp_path)
        truth = tmp_path / "truth.jsonl"
        lines = truth.read_text(encoding="utf-8").splitlines()
        truth.write_text("\n".join(lines[:-1]) + "\n" + lines[-1][:7], encoding="utf-8")
        cli.main(["referee", str(tmp_path)])
        assert "no end record" in capsys.readouterr().out

    @pytest.mark.parametrize(
        ("setup", "message"),
        [
            (lambda p: None, "truth.jsonl does not exist"),
            (lambda p: (p / "truth.jsonl").write_text('{"k":"poses","t":0}\n', encoding="utf-8"), "begin with a start record"),
            (lambda p: (p / "truth.jsonl").write_text('{"k":"start"\nnot json\n{}\n', encoding="utf-8"), "truth.jsonl:1"),
        ],
    )
    def test_a_bad_folder_is_refused(self, tmp_path: Path, capsys: pytest.CaptureFixture[str], setup: Any, message: str) -> None:
        """A folder without a usable truth.jsonl: exit 2 and the reason."""
        setup(tmp_path)
        with pytest.raises(SystemExit) as exc:
            cli.main(["referee", str(tmp_path)])
        assert exc.value.code == 2
        assert message in capsys.readouterr().err

    def test_a_run_without_summary_is_refused(self, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """truth.jsonl without summary.json: refused, naming the missing file."""
        run_folder(tmp_path)
        (tmp_path / "summary.json").unlink()
        with pytest.raises(SystemExit):
            cli.main(["referee", str(tmp_path)])
        assert "summary.json does not exist" in capsys.readouterr().err


class TestOfflineGeometry:
    def test_exact_distances_match_pybullet_apart_and_overlapping(self) -> None:
        """The offline box and cylinder distances agree with pybullet's to 1 mm where bodies are apart,
        and both call the same pairs overlapping."""
        rng = random.Random(4)
        sim = Simulation(SimConfig(robots=2, seed=0))
        checked = 0
        try:
            for _ in range(300):
                poses = [(rng.uniform(-1.6, 1.6), rng.uniform(-1.6, 1.6), rng.uniform(-math.pi, math.pi)) for _ in range(2)]
                for k, pose in enumerate(poses):
                    sim.arena.place_robot(k, *pose)
                exact, _ = distances(np.array([poses]), True)
                for other_order, other in enumerate([*sim.arena.static_ids, sim.arena.robot_ids[1]]):
                    col = other_order if other_order < len(sim.arena.static_ids) else len(sim.arena.static_ids) + 1
                    points = pb.getClosestPoints(sim.arena.robot_ids[0], other, 0.2, physicsClientId=sim.arena.client)
                    bullet = min((p[8] for p in points), default=math.inf)
                    d = float(exact[0, 0, col])
                    if min(bullet, d) > 0.2:
                        continue
                    checked += 1
                    assert (bullet < 0) == (d < 0), (poses, other_order, bullet, d)
                    if bullet >= 0:
                        assert d == pytest.approx(bullet, abs=1e-3), (poses, other_order)
        finally:
            sim.close()
        assert checked > 30


class TestBenchColumn:
    def summary(self, seed: int, referee: dict[str, Any] | None) -> dict[str, Any]:
        s: dict[str, Any] = {
            "strategy": "fleet", "robots": 3, "seed": seed, "duration": 60.0, "sim_seconds": 60.0, "wall_seconds": 30.0,
            "real_time_factor": 2.0, "score": 50, "items": {c: {"count": 1, "value": 5} for c in ("RED", "GREEN", "BLUE")},
            "exit_code": 0, "restarts": {},
        }  # fmt: skip
        if referee is not None:
            s["referee"] = referee
        return s

    def test_the_table_sums_the_referee_counts_and_tolerates_old_runs(self, tmp_path: Path) -> None:
        """Two refereed runs and one made before the referee: the column sums the two and says so."""
        blocks = [{"violations": 2, "contacts": 3}, {"violations": 0, "contacts": 1}, None]
        for seed, block in enumerate(blocks):
            (tmp_path / str(seed)).mkdir()
            (tmp_path / str(seed) / "summary.json").write_text(json.dumps(self.summary(seed, block)), encoding="utf-8")
        runs = [results.load_run(tmp_path / str(seed)) for seed in range(3)]
        assert [r.violations for r in runs] == [2, 0, None]
        (row,) = results.aggregate(runs)
        assert (row.refereed, row.violations, row.contacts) == (2, 2, 4)
        assert "| 2 / 4 (2 of 3 runs) |" in results.markdown([row])
        assert results.csv_rows([row])[0]["violations"] == "2"
        (old,) = results.aggregate(runs[2:])
        assert results.markdown([old]).splitlines()[2].endswith("| - |")
        assert results.csv_rows([old])[0]["violations"] == ""
