"""How robots met in finished missions: close passes between robots, recoveries and standing time,
from each run folder's ground truth and logs (robot logic never reads the truth).

Run: `.venv/bin/python -m benchmarks.encounters OUT [OUT ...]` with `auro up --out` folders (or a
`bench mission` folder's `runs/*`). Per run it prints:

- score, referee contacts and worst clearance (summary.json);
- robot-robot close passes: episodes in which two robots' centres came closer than `--near`
  (0.5 m by default: a gap of about 0.1 to 0.2 m between the bodies), ending once they are
  `--near` + 0.1 m apart again, and the closest centre distance of the run (truth.jsonl, 10 Hz);
- recoveries started by the nav planners (their log lines `recovery N/M: ...`, and `recovery N:
  back out` for the back-out when wedged) and goals aborted, from every log of the run (a
  composed run's nav planners log into their robot's process log);
- standing robot-seconds: 0.1 s truth intervals in which a robot moved less than 5 mm and turned
  less than 0.01 rad, summed over robots (waiting at home and for a blocked path alike).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import re
import sys
from dataclasses import dataclass
from pathlib import Path

from bus_schema.angles import wrap

RECOVERY = re.compile(r"recovery \d+(?:/\d+)?: ")  # a tree's `recovery N/M: spin (...)`, a back-out's `recovery N: back out`
ABORTED = re.compile(r"goal \S+ ABORTED")
NAV_PLANNER = "logger=auro.nav_planner"  # its lines, in its own log or in a composed process's


@dataclass(frozen=True)
class Encounters:
    run: str
    score: int
    contacts: int
    worst_clearance: float  # [m]
    close_passes: int
    closest: float  # [m] closest centre distance between two robots
    recoveries: int
    aborted: int
    standing: float  # [robot s]


def analyse(folder: Path, near: float = 0.5) -> Encounters:
    summary = json.loads((folder / "summary.json").read_text(encoding="utf-8"))
    referee = summary.get("referee") or {}
    passes = 0
    closest = math.inf
    standing = 0.0
    inside: set[tuple[int, int]] = set()
    last: list[list[float]] | None = None
    last_t = 0.0
    with (folder / "truth.jsonl").open(encoding="utf-8") as f:
        for line in f:
            rec = json.loads(line)
            if rec.get("k") != "poses":
                continue
            poses = rec["p"]
            for (i, a), (j, b) in itertools.combinations(enumerate(poses), 2):
                d = math.hypot(a[0] - b[0], a[1] - b[1])
                closest = min(closest, d)
                if d < near and (i, j) not in inside:
                    inside.add((i, j))
                    passes += 1
                elif d > near + 0.1:
                    inside.discard((i, j))
            if last is not None and rec["t"] - last_t <= 0.11:
                for a, b in zip(poses, last, strict=False):
                    turn = abs(wrap(a[2] - b[2]))
                    if math.hypot(a[0] - b[0], a[1] - b[1]) < 0.005 and turn < 0.01:
                        standing += rec["t"] - last_t
            last, last_t = poses, rec["t"]
    recoveries = aborted = 0
    for log in sorted((folder / "logs").glob("*.log")):
        for line in log.read_text(encoding="utf-8", errors="replace").splitlines():
            if NAV_PLANNER in line:
                recoveries += bool(RECOVERY.search(line))
                aborted += bool(ABORTED.search(line))
    return Encounters(
        folder.name, int(summary.get("score", 0)), int(referee.get("contacts", 0)),
        float(referee.get("worst_clearance_m", math.nan)), passes, closest, recoveries, aborted, standing,
    )  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.encounters", description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="auro up output folders")
    parser.add_argument("--near", type=float, default=0.5, help="close-pass centre distance [m] (default %(default)s)")
    args = parser.parse_args(argv)
    if not 0.0 < args.near < 10.0:
        parser.error(f"--near must be in (0, 10) m, got {args.near}")
    print("| run | score | contacts | worst clearance [m] | close passes | closest [m] | recoveries | aborted "
          "| standing [robot s] |")  # fmt: skip
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    failed = 0
    for folder in args.runs:
        try:
            e = analyse(folder, args.near)
        except (OSError, ValueError, KeyError) as exc:
            print(f"{folder}: not analysed: {exc}", file=sys.stderr)
            failed += 1
            continue
        print(f"| {e.run} | {e.score} | {e.contacts} | {e.worst_clearance:.3f} | {e.close_passes} | {e.closest:.3f} | "
              f"{e.recoveries} | {e.aborted} | {e.standing:.1f} |")  # fmt: skip
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
