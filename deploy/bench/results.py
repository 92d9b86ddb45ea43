"""Benchmark results as pure functions over run folders: load a run (summary.json + log.csv),
aggregate runs per configuration (mean and standard deviation of the final score, items per
colour, real-time factor, the least-squares score-vs-time line, the score as a fraction of the
oracle's on the same seeds) and write the table as CSV and Markdown.

A run folder is what `auro up --out DIR` writes; its name `<strategy>-r<N>-s<seed>` is only a
convenience, the configuration is read from summary.json.
"""

from __future__ import annotations

import csv
import json
import math
import statistics
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

COLOURS = ("RED", "GREEN", "BLUE")
ORACLE = "oracle"


def run_name(strategy: str, robots: int, seed: int) -> str:
    """The folder name of one run under DIR/runs/."""
    return f"{strategy}-r{robots}-s{seed}"


@dataclass(frozen=True)
class Run:
    """One mission's outcome. times / scores: the cumulative score curve from log.csv
    (sim time [s], total value); empty when log.csv is missing."""

    path: Path
    strategy: str
    robots: int
    seed: int
    duration: float  # [sim s] asked for
    sim_seconds: float  # [sim s] reached
    wall_seconds: float  # [s] simulator start to exit
    real_time_factor: float
    score: int
    items: dict[str, int]  # delivered count per colour
    completed: bool  # the mission ran to its end (exit code 0)
    restarts: int  # service restarts during the run
    camera: str = "fast"
    revision: str = "unknown"  # the code that made it: short git hash, "+dirty" if uncommitted changes
    violations: int | None = None  # the referee's rule violations; None for runs made before the referee
    contacts: int | None = None  # the referee's contacts (bodies touching)
    times: tuple[float, ...] = ()
    scores: tuple[int, ...] = ()

    @property
    def config(self) -> tuple[str, int]:
        return self.strategy, self.robots


class RunError(ValueError):
    """A run folder that cannot be read (no or malformed summary.json)."""


def read_curve(log_csv: Path) -> tuple[tuple[float, ...], tuple[int, ...]]:
    """(sim times [s], cumulative total value) from an `auro up` log.csv; rows that do not parse
    are skipped (the logger flushes as it goes, so the last line may be partial)."""
    times: list[float] = []
    scores: list[int] = []
    with log_csv.open(newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            try:
                t, v = float(row["sim_time"]), int(row["total_value"])
            except (KeyError, TypeError, ValueError):
                continue
            if math.isfinite(t):
                times.append(t)
                scores.append(v)
    return tuple(times), tuple(scores)


def load_run(path: Path) -> Run:
    """The Run in folder `path`; raises RunError when summary.json is missing or malformed."""
    summary_path = path / "summary.json"
    try:
        summary = json.loads(summary_path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RunError(f"{summary_path} does not exist") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise RunError(f"{summary_path}: {exc}") from None
    try:
        items = {c: int(summary["items"][c]["count"]) for c in COLOURS}
        times, scores = read_curve(path / "log.csv") if (path / "log.csv").exists() else ((), ())
        return Run(
            path=path,
            strategy=str(summary.get("strategy", "seed")),
            robots=int(summary["robots"]),
            seed=int(summary["seed"]),
            duration=float(summary["duration"]),
            sim_seconds=float(summary["sim_seconds"]),
            wall_seconds=float(summary["wall_seconds"]),
            real_time_factor=float(summary["real_time_factor"]),
            score=int(summary["score"]),
            items=items,
            completed=int(summary.get("exit_code", 1)) == 0,
            restarts=sum(int(v) for v in summary.get("restarts", {}).values()),
            camera=str(summary.get("camera", "fast")),
            revision=revision_of(summary),
            violations=_referee_count(summary, "violations"),
            contacts=_referee_count(summary, "contacts"),
            times=times,
            scores=scores,
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise RunError(f"{summary_path}: missing or bad field ({exc})") from None


def _referee_count(summary: dict[str, Any], name: str) -> int | None:
    """A count from summary.json's `referee` block; None when the run has none (older runs)."""
    block = summary.get("referee")
    return int(block[name]) if isinstance(block, dict) and name in block else None


def revision_of(summary: dict[str, Any]) -> str:
    """The revision named in a summary.json's `git` block ("unknown" for runs made before it)."""
    git = summary.get("git") or {}
    revision = git.get("revision") if isinstance(git, dict) else None
    if not revision:
        return "unknown"
    return f"{revision}+dirty" if git.get("dirty") else str(revision)


def load_runs(runs_dir: Path) -> tuple[list[Run], list[str]]:
    """Every readable run under `runs_dir` (sorted by configuration, then seed) and a problem
    line for each folder that could not be read."""
    runs: list[Run] = []
    problems: list[str] = []
    for folder in sorted(p for p in runs_dir.iterdir() if p.is_dir()) if runs_dir.is_dir() else []:
        try:
            runs.append(load_run(folder))
        except RunError as exc:
            problems.append(str(exc))
    runs.sort(key=lambda r: (r.strategy, r.robots, r.seed))
    return runs, problems


# --- statistics ------------------------------------------------------------------------------


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (n - 1); std is 0 for one value, both nan for none."""
    if not values:
        return math.nan, math.nan
    mean = statistics.fmean(values)
    return mean, statistics.stdev(values) if len(values) > 1 else 0.0


def best_fit(times: Sequence[float], scores: Sequence[float]) -> tuple[float, float]:
    """Least-squares line score = slope * t + intercept through all points: (slope [1/s],
    intercept); (nan, nan) with fewer than two distinct times."""
    t = np.asarray(times, dtype=np.float64)
    y = np.asarray(scores, dtype=np.float64)
    if t.size < 2 or float(np.ptp(t)) == 0.0:
        return math.nan, math.nan
    slope, intercept = np.polyfit(t, y, 1)
    return float(slope), float(intercept)


@dataclass(frozen=True)
class Row:
    """One configuration's aggregate over its completed runs."""

    strategy: str
    robots: int
    runs: int  # completed runs aggregated
    failed: int  # runs that did not complete (left out of every figure)
    seeds: tuple[int, ...]
    score_mean: float
    score_std: float
    items_mean: dict[str, float]
    items_std: dict[str, float]
    rtf_mean: float
    rtf_std: float
    wall_mean: float  # [s] per mission
    slope_per_min: float  # best-fit line slope [score per sim minute]
    intercept: float
    restarts: int
    oracle_fraction: float | None = None  # mean score / oracle's mean score on the same seeds
    oracle_pairs: int = 0  # seeds both ran
    per_seed: dict[int, int] = field(default_factory=dict)
    revisions: tuple[str, ...] = ()  # the code revisions that made the completed runs
    refereed: int = 0  # completed runs with a referee block
    violations: int = 0  # summed over the refereed runs
    contacts: int = 0  # summed over the refereed runs


def aggregate(runs: Iterable[Run]) -> list[Row]:
    """One Row per (strategy, robots), sorted by robots then strategy (oracle last), with the
    oracle fraction filled in wherever the oracle completed runs on the same seeds."""
    groups: dict[tuple[str, int], list[Run]] = {}
    for run in runs:
        groups.setdefault(run.config, []).append(run)
    rows: list[Row] = []
    for (strategy, robots), members in groups.items():
        done = sorted((r for r in members if r.completed), key=lambda r: r.seed)
        score_mean, score_std = mean_std([r.score for r in done])
        rtf_mean, rtf_std = mean_std([r.real_time_factor for r in done])
        items = {c: mean_std([r.items[c] for r in done]) for c in COLOURS}
        t = [x for r in done for x in r.times]
        y = [x for r in done for x in r.scores]
        slope, intercept = best_fit(t, y)
        rows.append(
            Row(
                strategy=strategy,
                robots=robots,
                runs=len(done),
                failed=len(members) - len(done),
                seeds=tuple(r.seed for r in done),
                score_mean=score_mean,
                score_std=score_std,
                items_mean={c: m for c, (m, _) in items.items()},
                items_std={c: s for c, (_, s) in items.items()},
                rtf_mean=rtf_mean,
                rtf_std=rtf_std,
                wall_mean=mean_std([r.wall_seconds for r in done])[0],
                slope_per_min=slope * 60.0,
                intercept=intercept,
                restarts=sum(r.restarts for r in done),
                per_seed={r.seed: r.score for r in done},
                revisions=tuple(sorted({r.revision for r in done})),
                refereed=sum(r.violations is not None for r in done),
                violations=sum(r.violations or 0 for r in done),
                contacts=sum(r.contacts or 0 for r in done),
            )
        )
    oracle = {row.robots: row for row in rows if row.strategy == ORACLE}
    out: list[Row] = []
    for row in rows:
        ref = oracle.get(row.robots)
        out.append(with_oracle_fraction(row, ref) if ref is not None and row.strategy != ORACLE else row)
    out.sort(key=lambda r: (r.robots, r.strategy == ORACLE, r.strategy))
    return out


def with_oracle_fraction(row: Row, oracle: Row) -> Row:
    """`row` with its score as a fraction of `oracle`'s, on the seeds both completed (paired)."""
    common = sorted(set(row.per_seed) & set(oracle.per_seed))
    if not common:
        return row
    ref = sum(oracle.per_seed[s] for s in common)
    mine = sum(row.per_seed[s] for s in common)
    fraction = mine / ref if ref > 0 else math.nan
    return Row(**{**row.__dict__, "oracle_fraction": fraction, "oracle_pairs": len(common)})


# --- tables ----------------------------------------------------------------------------------

CSV_FIELDS = (
    "strategy", "robots", "runs", "failed", "seeds", "score_mean", "score_std",
    *(f"{c.lower()}_{k}" for c in COLOURS for k in ("mean", "std")),
    "rtf_mean", "rtf_std", "wall_mean_s", "slope_per_min", "intercept", "restarts", "oracle_fraction", "oracle_pairs",
    "revisions", "refereed", "violations", "contacts",
)  # fmt: skip


def _num(value: float | None, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    return f"{value:.{digits}f}"


def csv_rows(rows: Iterable[Row]) -> list[dict[str, str]]:
    out = []
    for r in rows:
        record = {
            "strategy": r.strategy,
            "robots": str(r.robots),
            "runs": str(r.runs),
            "failed": str(r.failed),
            "seeds": " ".join(str(s) for s in r.seeds),
            "score_mean": _num(r.score_mean),
            "score_std": _num(r.score_std),
            "rtf_mean": _num(r.rtf_mean),
            "rtf_std": _num(r.rtf_std),
            "wall_mean_s": _num(r.wall_mean, 1),
            "slope_per_min": _num(r.slope_per_min),
            "intercept": _num(r.intercept),
            "restarts": str(r.restarts),
            "oracle_fraction": _num(r.oracle_fraction),
            "oracle_pairs": str(r.oracle_pairs),
            "revisions": " ".join(r.revisions),
            "refereed": str(r.refereed),
            "violations": str(r.violations) if r.refereed else "",
            "contacts": str(r.contacts) if r.refereed else "",
        }
        for c in COLOURS:
            record[f"{c.lower()}_mean"] = _num(r.items_mean[c])
            record[f"{c.lower()}_std"] = _num(r.items_std[c])
        out.append(record)
    return out


def write_csv(rows: Sequence[Row], path: Path) -> None:
    with path.open("w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        writer.writeheader()
        writer.writerows(csv_rows(rows))


def _pm(mean: float, std: float, digits: int = 1, n: int = 2) -> str:
    """`mean ± std`; only the mean for a single run (`n` 1), whose spread is unknown, not 0."""
    if math.isnan(mean):
        return "-"
    if n < 2:
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def markdown(rows: Sequence[Row], duration: float | None = None) -> str:
    """The table as GitHub Markdown (mean ± sample std over completed runs)."""
    head = (
        "| strategy | robots | runs | score | red | green | blue | score/min (fit) | RTF | wall/run [s] | of oracle "
        "| violations / contacts |\n"
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n"
    )
    lines = []
    for r in rows:
        runs = f"{r.runs}" + (f" (+{r.failed} failed)" if r.failed else "")
        frac = f"{100 * r.oracle_fraction:.0f} % ({r.oracle_pairs} seeds)" if r.oracle_fraction is not None else ""
        if r.strategy == ORACLE:
            frac = "100 %"
        lines.append(
            f"| {r.strategy} | {r.robots} | {runs} | {_pm(r.score_mean, r.score_std, n=r.runs)} | "
            f"{_pm(r.items_mean['RED'], r.items_std['RED'], n=r.runs)} | "
            f"{_pm(r.items_mean['GREEN'], r.items_std['GREEN'], n=r.runs)} | "
            f"{_pm(r.items_mean['BLUE'], r.items_std['BLUE'], n=r.runs)} | {_num(r.slope_per_min, 2) or '-'} | "
            f"{_pm(r.rtf_mean, r.rtf_std, 2, n=r.runs)} | {_num(r.wall_mean, 1) or '-'} | {frac} | {_referee_cell(r)} |"
        )
    note = f"Mission length {duration:g} sim s. " if duration is not None else ""
    note += "Values are mean ± sample standard deviation over the completed runs (no spread for a single run);"
    note += " items are counts delivered."
    note += " Violations / contacts: the referee's counts, summed over the runs (`auro referee` re-checks a run)."
    revisions = sorted({v for r in rows for v in r.revisions})
    if revisions:
        note += f" Made by revision {', '.join(revisions)}."
    return head + "\n".join(lines) + "\n\n" + note + "\n"


def _referee_cell(row: Row) -> str:
    """Violations / contacts summed over the refereed runs ("-" when none was: older runs)."""
    if not row.refereed:
        return "-"
    unrefereed = f" ({row.refereed} of {row.runs} runs)" if row.refereed < row.runs else ""
    return f"{row.violations} / {row.contacts}{unrefereed}"


def write_tables(rows: Sequence[Row], out: Path, duration: float | None = None) -> tuple[Path, Path]:
    """DIR/table.csv and DIR/table.md."""
    csv_path, md_path = out / "table.csv", out / "table.md"
    write_csv(rows, csv_path)
    md_path.write_text(markdown(rows, duration), encoding="utf-8")
    return csv_path, md_path
