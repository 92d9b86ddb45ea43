"""benchmarks.encounters on a made-up run folder whose passes, standing time and log lines are known."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from benchmarks import encounters


def _run(tmp_path: Path) -> Path:
    folder = tmp_path / "run"
    (folder / "logs").mkdir(parents=True)
    summary = {"score": 35, "referee": {"contacts": 0, "worst_clearance_m": 0.04}}
    (folder / "summary.json").write_text(json.dumps(summary), encoding="utf-8")
    lines = [{"k": "start", "t": 0.0}]
    # robot A stands at the origin for 1 s; robot B drives past it twice (0.4 m, then 0.45 m) and
    # lingers at 0.55 m in between, which does not end the first pass (hysteresis 0.1 m).
    path = [2.0, 1.0, 0.4, 0.55, 0.58, 0.8, 0.45, 1.5, 2.5, 3.0, 3.5]
    for i, x in enumerate(path):
        lines.append({"k": "poses", "t": round(0.1 * (i + 1), 1), "p": [[0.0, 0.0, 0.0], [x, 0.0, 0.0]]})
    lines.append({"k": "end", "t": 1.1})
    (folder / "truth.jsonl").write_text("\n".join(json.dumps(r) for r in lines) + "\n", encoding="utf-8")
    nav = "service=nav_planner robot=robot1 logger=auro.nav_planner |"
    log = f"{nav} recovery 1/6: spin (blocked)\n{nav} goal g1 ABORTED FAILED_TO_MAKE_PROGRESS\n"
    (folder / "logs" / "nav_planner-robot1.log").write_text(log, encoding="utf-8")
    # A composed process's log: its nav planner's lines count, its controller's do not.
    composed = ("service=robot2 logger=auro.nav_planner | recovery 1: back out 0.15 m (no room to turn)\n"
                "service=robot2 logger=auro.controller | recovery 3/6: spin (a controller line)\n")  # fmt: skip
    (folder / "logs" / "robot2.log").write_text(composed, encoding="utf-8")
    return folder


def test_passes_standing_and_recoveries(tmp_path: Path) -> None:
    e = encounters.analyse(_run(tmp_path), near=0.5)
    assert (e.score, e.contacts, e.worst_clearance) == (35, 0, 0.04)
    assert e.close_passes == 2
    assert e.closest == pytest.approx(0.4)
    assert (e.recoveries, e.aborted) == (2, 1)
    assert e.standing == pytest.approx(1.0)  # robot A, ten 0.1 s intervals; B never stood


def test_the_command_prints_a_row_and_refuses_a_bad_threshold(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = _run(tmp_path)
    assert encounters.main([str(folder)]) == 0
    assert "| run | 35 | 0 | 0.040 | 2 | 0.400 | 2 | 1 | 1.0 |" in capsys.readouterr().out
    assert encounters.main([str(tmp_path / "missing")]) == 1
    with pytest.raises(SystemExit):
        encounters.main([str(folder), "--near", "-1"])
    assert "--near must be" in capsys.readouterr().err
