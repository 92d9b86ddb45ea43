"""`auro bench`: experiments and benchmarks over real missions.

`mission` runs every (strategy, fleet size, run) on paired seeds and writes the report's table
and score-vs-time figure; `report` rebuilds them from run folders; `speed` measures the
real-time factor per fleet size and camera mode and the bus under a mission's load;
`speed-check` runs one mission at a finite speed and at max and compares the outcomes;
`profile` runs one mission and measures the CPU of each of its processes and the samples and
bytes of each bus key, per sim second, with its real-time factor.
"""

from __future__ import annotations

import argparse

from deploy.bench import mission, profile, speed, speedcheck


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register `auro bench ...` on the `auro` command line's subparsers."""
    p = sub.add_parser("bench", help="experiments and benchmarks: mission, report, speed, speed-check, profile")
    bench = p.add_subparsers(dest="bench_command", required=True, metavar="BENCH")
    mission.add_parser(bench)
    speed.add_parser(bench)
    speedcheck.add_parser(bench)
    profile.add_parser(bench)
