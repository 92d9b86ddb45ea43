"""The report's figure (section III): cumulative score against sim time for every configuration,
every run drawn faint as a step curve and one least-squares best-fit line per configuration."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display; before pyplot is imported

import matplotlib.pyplot as plt

from deploy.bench.results import Row, Run, best_fit

# A colour per strategy (the known ones fixed, so figures compare), a line style per fleet size.
STRATEGY_COLOURS = {"seed": "tab:blue", "fleet": "tab:orange", "oracle": "tab:green"}
COLOURS = ("tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan")
LINESTYLES = ("-", "--", ":", "-.")


def strategy_colours(strategies: Sequence[str]) -> dict[str, str]:
    """A distinct colour for each strategy: the fixed one of a known strategy, else the next unused."""
    colours: dict[str, str] = {}
    spare = iter(COLOURS * (1 + len(strategies) // len(COLOURS)))
    for name in sorted(set(strategies)):
        colours[name] = STRATEGY_COLOURS.get(name) or next(spare)
    return colours


def _label(strategy: str, robots: int) -> str:
    return f"{strategy} {robots}R"


def step_points(times: Sequence[float], scores: Sequence[int]) -> tuple[list[float], list[int]]:
    """Only the points where the score changes, plus the ends (the curve is a step function)."""
    if not times:
        return [], []
    xs, ys = [times[0]], [scores[0]]
    for t, s in zip(times[1:], scores[1:], strict=True):
        if s != ys[-1]:
            xs.append(t)
            ys.append(s)
    if xs[-1] != times[-1]:
        xs.append(times[-1])
        ys.append(scores[-1])
    return xs, ys


def score_vs_time(runs: Sequence[Run], rows: Sequence[Row], path: Path, title: str | None = None) -> Path:
    """Write the figure to `path` (PNG) and return it."""
    fig, ax = plt.subplots(figsize=(9, 5.5), dpi=120)
    configs = sorted({r.config for r in runs if r.completed}, key=lambda c: (c[1], c[0]))
    colour_of = strategy_colours([c[0] for c in configs])
    style_of = {robots: LINESTYLES[i % len(LINESTYLES)] for i, robots in enumerate(sorted({c[1] for c in configs}))}
    fits = {(r.strategy, r.robots): r for r in rows}
    t_max = 0.0
    for strategy, robots in configs:
        colour = colour_of[strategy]
        style = style_of[robots]
        members = [r for r in runs if r.config == (strategy, robots) and r.completed and r.times]
        for run in members:
            xs, ys = step_points(run.times, run.scores)
            ax.step(xs, ys, where="post", color=colour, alpha=0.22, linewidth=1.0, linestyle=style)
            t_max = max(t_max, run.times[-1])
        row = fits.get((strategy, robots))
        slope, intercept = (row.slope_per_min / 60.0, row.intercept) if row is not None else (math.nan, math.nan)
        if math.isnan(slope) and members:
            slope, intercept = best_fit([t for r in members for t in r.times], [s for r in members for s in r.scores])
        if math.isnan(slope) or not members:
            continue
        end = max(r.times[-1] for r in members)
        ax.plot(
            [0.0, end],
            [intercept, intercept + slope * end],
            color=colour,
            linestyle=style,
            linewidth=2.2,
            label=f"best fit {_label(strategy, robots)}: {60 * slope:.1f}/min ({len(members)} runs)",
        )
    ax.set_xlabel("sim time [s]")
    ax.set_ylabel("cumulative score (total value)")
    ax.set_xlim(0.0, t_max or 1.0)
    ax.set_ylim(bottom=0.0)
    ax.grid(True, alpha=0.3)
    ax.set_title(title or "Cumulative score vs sim time (faint: runs; bold: least-squares fit)")
    if configs:
        ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
