"""Benchmark results on tiny synthetic run folders: loading, mean / std / oracle fractions, the
least-squares line, the tables, the figure, and the speed-check event extraction."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest

from deploy.bench import plot, results, speedcheck
from deploy.bench.launch import last_sim_time
from deploy.bench.results import Run

HEADER = "counter,red_count,green_count,blue_count,total_count,red_value,green_value,blue_value,total_value,sim_time"
VALUES = {"RED": 5, "GREEN": 10, "BLUE": 15}


def write_run(
    root: Path,
    strategy: str,
    robots: int,
    seed: int,
    deliveries: list[tuple[float, str]],
    *,
    duration: float = 10.0,
    rtf: float = 4.0,
    exit_code: int = 0,
) -> Path:
    """A run folder as `auro up` writes it: log.csv rows every 1 s, summary.json at the end."""
    folder = root / "runs" / results.run_name(strategy, robots, seed)
    folder.mkdir(parents=True)
    counts = dict.fromkeys(VALUES, 0)
    rows = [HEADER]
    pending = sorted(deliveries)
    for i in range(int(duration) + 1):
        t = float(i)
        while pending and pending[0][0] <= t:
            counts[pending.pop(0)[1]] += 1
        vals = {c: counts[c] * VALUES[c] for c in VALUES}
        total = sum(vals.values())
        rows.append(
            f"{i + 1},{counts['RED']},{counts['GREEN']},{counts['BLUE']},{sum(counts.values())},"
            f"{vals['RED']},{vals['GREEN']},{vals['BLUE']},{total},{t:.3f}"
        )
    (folder / "log.csv").write_text("\n".join(rows) + "\n", encoding="utf-8")
    score = sum(counts[c] * VALUES[c] for c in VALUES)
    summary = {
        "robots": robots, "seed": seed, "duration": duration, "speed": "max", "strategy": strategy, "camera": "fast",
        "sim_seconds": duration, "wall_seconds": duration / rtf, "real_time_factor": rtf, "score": score,
        "items": {c: {"count": counts[c], "value": counts[c] * VALUES[c]} for c in VALUES},
        "restarts": {"router": 0, "simulator": 0}, "exit_code": exit_code,
    }  # fmt: skip
    (folder / "summary.json").write_text(json.dumps(summary), encoding="utf-8")
    return folder


@pytest.fixture
def bench(tmp_path: Path) -> Path:
    """Two seeds of seed and oracle on 1 robot, one seed of seed on 2 robots."""
    write_run(tmp_path, "seed", 1, 100, [(2.0, "RED"), (6.0, "GREEN")], rtf=4.0)  # 15
    write_run(tmp_path, "seed", 1, 101, [(3.0, "BLUE")], rtf=6.0)  # 15
    write_run(tmp_path, "oracle", 1, 100, [(2.0, "BLUE"), (5.0, "BLUE")])  # 30
    write_run(tmp_path, "oracle", 1, 101, [(1.0, "GREEN"), (4.0, "GREEN"), (8.0, "GREEN")])  # 30
    write_run(tmp_path, "seed", 2, 100, [(1.0, "RED"), (2.0, "RED")])  # 10
    return tmp_path


class TestLoading:
    def test_reads_summary_and_curve(self, bench: Path) -> None:
        """A run folder yields its configuration, score, items and the cumulative score curve."""
        run = results.load_run(bench / "runs" / "seed-r1-s100")
        assert (run.strategy, run.robots, run.seed, run.score) == ("seed", 1, 100, 15)
        assert run.items == {"RED": 1, "GREEN": 1, "BLUE": 0}
        assert run.times[0] == 0.0 and run.times[-1] == 10.0
        assert run.scores[1] == 0 and run.scores[2] == 5 and run.scores[-1] == 15

    def test_missing_or_broken_summary_is_a_run_error(self, tmp_path: Path) -> None:
        """A folder without a readable summary.json raises RunError naming the file."""
        (tmp_path / "a").mkdir()
        with pytest.raises(results.RunError, match="does not exist"):
            results.load_run(tmp_path / "a")
        (tmp_path / "a" / "summary.json").write_text("{not json", encoding="utf-8")
        with pytest.raises(results.RunError, match=r"summary\.json"):
            results.load_run(tmp_path / "a")

    def test_partial_last_line_is_skipped(self, tmp_path: Path) -> None:
        """A log.csv cut mid-line (the logger flushes as it goes) still loads its full rows."""
        path = tmp_path / "log.csv"
        path.write_text(f"{HEADER}\n1,0,0,0,0,0,0,0,0,0.000\n2,1,0,0,1,5,0,0,5,0.100\n3,1,0,0,1,5,0", encoding="utf-8")
        assert results.read_curve(path) == ((0.0, 0.1), (0, 5))
        assert last_sim_time(path) == (0.1, 5)

    def test_load_runs_reports_unreadable_folders(self, bench: Path) -> None:
        """load_runs returns every readable run sorted, and a problem line per broken folder."""
        (bench / "runs" / "junk").mkdir()
        runs, problems = results.load_runs(bench / "runs")
        assert len(runs) == 5 and len(problems) == 1 and "junk" in problems[0]
        assert [r.config for r in runs] == sorted(r.config for r in runs)


class TestAggregation:
    def test_mean_std_and_oracle_fraction(self, bench: Path) -> None:
        """Each configuration gets mean and sample std of its scores and its paired fraction of the oracle."""
        runs, _ = results.load_runs(bench / "runs")
        rows = {(r.strategy, r.robots): r for r in results.aggregate(runs)}
        seed1 = rows["seed", 1]
        assert seed1.runs == 2 and seed1.score_mean == 15.0 and seed1.score_std == 0.0
        assert seed1.items_mean == {"RED": 0.5, "GREEN": 0.5, "BLUE": 0.5}
        assert seed1.items_std["RED"] == pytest.approx(math.sqrt(0.5))
        assert seed1.rtf_mean == 5.0 and seed1.rtf_std == pytest.approx(math.sqrt(2.0))
        assert seed1.oracle_fraction == pytest.approx(0.5) and seed1.oracle_pairs == 2
        assert rows["oracle", 1].oracle_fraction is None
        assert rows["seed", 2].oracle_fraction is None  # no oracle ran on 2 robots

    def test_fraction_uses_only_paired_seeds(self, tmp_path: Path) -> None:
        """The oracle fraction compares only seeds both strategies completed."""
        write_run(tmp_path, "seed", 1, 1, [(1.0, "RED")])  # 5
        write_run(tmp_path, "seed", 1, 2, [(1.0, "BLUE")])  # 15, no oracle run on seed 2
        write_run(tmp_path, "oracle", 1, 1, [(1.0, "GREEN")])  # 10
        runs, _ = results.load_runs(tmp_path / "runs")
        seed = next(r for r in results.aggregate(runs) if r.strategy == "seed")
        assert seed.oracle_fraction == pytest.approx(0.5) and seed.oracle_pairs == 1

    def test_failed_runs_are_counted_not_averaged(self, tmp_path: Path) -> None:
        """A run that did not complete is reported as failed and left out of the figures."""
        write_run(tmp_path, "seed", 1, 1, [(1.0, "RED")])
        write_run(tmp_path, "seed", 1, 2, [(1.0, "BLUE"), (2.0, "BLUE")], exit_code=1)
        runs, _ = results.load_runs(tmp_path / "runs")
        (row,) = results.aggregate(runs)
        assert (row.runs, row.failed, row.score_mean, row.seeds) == (1, 1, 5.0, (1,))

    def test_rows_sort_by_fleet_then_strategy_oracle_last(self, bench: Path) -> None:
        """Rows come ordered by fleet size, the oracle last within each."""
        runs, _ = results.load_runs(bench / "runs")
        assert [(r.robots, r.strategy) for r in results.aggregate(runs)] == [(1, "seed"), (1, "oracle"), (2, "seed")]

    def test_mean_std_of_nothing_and_of_one(self) -> None:
        """No values give nan, one value gives std 0, several give the sample std."""
        assert all(math.isnan(x) for x in results.mean_std([]))
        assert results.mean_std([3.0]) == (3.0, 0.0)
        assert results.mean_std([1.0, 3.0]) == (2.0, pytest.approx(math.sqrt(2.0)))


class TestBestFit:
    def test_recovers_a_line(self) -> None:
        """Points on score = 2 t + 1 give slope 2 and intercept 1."""
        t = [0.0, 1.0, 2.0, 5.0]
        assert results.best_fit(t, [2 * x + 1 for x in t]) == (pytest.approx(2.0), pytest.approx(1.0))

    def test_least_squares_through_noise(self) -> None:
        """Symmetric residuals leave the least-squares line in the middle."""
        slope, intercept = results.best_fit([0.0, 0.0, 2.0, 2.0], [0.0, 2.0, 4.0, 6.0])
        assert slope == pytest.approx(2.0) and intercept == pytest.approx(1.0)

    def test_degenerate_input_is_nan(self) -> None:
        """Fewer than two distinct times have no line."""
        assert all(math.isnan(x) for x in results.best_fit([1.0], [3.0]))
        assert all(math.isnan(x) for x in results.best_fit([1.0, 1.0], [3.0, 4.0]))

    def test_rows_carry_the_pooled_fit_per_minute(self, bench: Path) -> None:
        """A configuration's slope is the fit over all its runs' points, per sim minute."""
        runs, _ = results.load_runs(bench / "runs")
        row = next(r for r in results.aggregate(runs) if (r.strategy, r.robots) == ("seed", 1))
        seed_runs = [r for r in runs if r.config == ("seed", 1)]
        slope, _ = results.best_fit([t for r in seed_runs for t in r.times], [s for r in seed_runs for s in r.scores])
        assert row.slope_per_min == pytest.approx(60 * slope) and row.slope_per_min > 0


class TestTablesAndFigure:
    def test_csv_and_markdown(self, bench: Path) -> None:
        """table.csv has one row per configuration with the figures; table.md shows mean ± std and the fraction."""
        runs, _ = results.load_runs(bench / "runs")
        csv_path, md_path = results.write_tables(results.aggregate(runs), bench, 10.0)
        with csv_path.open(newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
        assert [(r["strategy"], r["robots"]) for r in rows] == [("seed", "1"), ("oracle", "1"), ("seed", "2")]
        assert rows[0]["score_mean"] == "15.000" and rows[0]["oracle_fraction"] == "0.500" and rows[0]["seeds"] == "100 101"
        assert rows[2]["oracle_fraction"] == ""
        md = md_path.read_text(encoding="utf-8")
        assert "| seed | 1 | 2 | 15.0 ± 0.0 |" in md and "50 % (2 seeds)" in md and "Mission length 10 sim s" in md

    def test_tables_name_the_revisions_that_made_the_runs(self, tmp_path: Path) -> None:
        """Each run's revision comes from its summary.json's git block; the table names them all."""
        for seed, git in ((1, {"revision": "abc1234", "dirty": False}), (2, {"revision": "abc1234", "dirty": True}), (3, None)):
            folder = write_run(tmp_path, "seed", 1, seed, [(1.0, "RED")])
            summary = json.loads((folder / "summary.json").read_text(encoding="utf-8"))
            if git is not None:
                (folder / "summary.json").write_text(json.dumps(summary | {"git": git}), encoding="utf-8")
        runs, _ = results.load_runs(tmp_path / "runs")
        assert [r.revision for r in runs] == ["abc1234", "abc1234+dirty", "unknown"]
        csv_path, md_path = results.write_tables(results.aggregate(runs), tmp_path)
        with csv_path.open(newline="", encoding="utf-8") as f:
            assert next(csv.DictReader(f))["revisions"] == "abc1234 abc1234+dirty unknown"
        assert "Made by revision abc1234, abc1234+dirty, unknown." in md_path.read_text(encoding="utf-8")

    def test_figure_is_a_png(self, bench: Path) -> None:
        """The score-vs-time figure is written as a PNG with every configuration."""
        runs, _ = results.load_runs(bench / "runs")
        path = plot.score_vs_time(runs, results.aggregate(runs), bench / "fig" / "score_vs_time.png")
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000

    def test_step_points_keep_only_changes(self) -> None:
        """The plotted curve keeps the points where the score changes, plus both ends."""
        assert plot.step_points([0.0, 1.0, 2.0, 3.0, 4.0], [0, 0, 5, 5, 5]) == ([0.0, 2.0, 4.0], [0, 5, 5])
        assert plot.step_points([], []) == ([], [])

    def test_run_config(self) -> None:
        """A run's configuration is (strategy, robots)."""
        run = Run(Path(), "seed", 2, 1, 1.0, 1.0, 1.0, 1.0, 0, {}, True, 0)
        assert run.config == ("seed", 2)


class TestSpeedCheckEvents:
    def test_deliveries_from_log(self, tmp_path: Path) -> None:
        """Every count increase in log.csv is one delivery with its sim time, colour and value."""
        folder = write_run(tmp_path, "seed", 1, 0, [(2.0, "RED"), (5.0, "BLUE"), (5.0, "BLUE")])
        got = speedcheck.deliveries(folder / "log.csv")
        assert [(d.stamp, d.colour, d.value) for d in got] == [(2.0, "RED", 5), (5.0, "BLUE", 15), (5.0, "BLUE", 15)]
        assert got[-1].total == 35

    def test_identical_sequences_match(self) -> None:
        """Equal labels with stamps within tolerance are no divergence; the largest shift is reported."""
        a = [(1.0, "x"), (2.0, "y")]
        d = speedcheck.first_divergence(a, [(1.1, "x"), (2.0, "y")], 0.5)
        assert d.index is None and d.max_shift == pytest.approx(0.1)

    def test_first_difference_is_found(self) -> None:
        """A different label, a shifted stamp or a missing tail is the first divergence."""
        a = [(1.0, "x"), (2.0, "y"), (3.0, "z")]
        assert speedcheck.first_divergence(a, [(1.0, "x"), (2.0, "q")], 0.5).index == 1
        assert speedcheck.first_divergence(a, [(1.0, "x"), (2.9, "y")], 0.5).index == 1
        tail = speedcheck.first_divergence(a, a[:2], 0.5)
        assert tail.index == 2 and "1 more event" in tail.detail

    def test_procfile_with_lag_changes_only_the_simulator(self, tmp_path: Path) -> None:
        """The lag variant of a Procfile appends --lag to the simulator entry alone."""
        source = tmp_path / "Procfile"
        source.write_text("# c\nlogger: python -m services.logger\nsimulator: python -m simulator --seed 1\n", encoding="utf-8")
        text = speedcheck.procfile_with_lag(source, 0.0)
        assert "simulator: python -m simulator --seed 1 --lag 0\n" in text and "logger: python -m services.logger\n" in text
