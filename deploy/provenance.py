"""Which code produced a result: the git revision of the tree the command runs from, and whether
that tree had uncommitted changes (recorded in summary.json and in every benchmark's output)."""

from __future__ import annotations

import subprocess
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def git_state(root: Path = ROOT) -> dict[str, Any]:
    """{"revision": short hash or None, "dirty": bool or None} (None where git cannot tell)."""

    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(["git", *args], cwd=root, capture_output=True, text=True, check=True, timeout=30)
        except (OSError, subprocess.SubprocessError):
            return None
        return done.stdout

    revision = git("rev-parse", "--short", "HEAD")
    status = git("status", "--porcelain", "--untracked-files=no")
    return {"revision": revision.strip() if revision else None, "dirty": bool(status.strip()) if status is not None else None}
