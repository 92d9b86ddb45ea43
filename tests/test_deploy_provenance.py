"""Provenance: the revision and dirtiness of the tree, as git itself reports them."""

from __future__ import annotations

import subprocess
from pathlib import Path

from deploy.provenance import git_state


def git(root: Path, *args: str) -> str:
    return subprocess.run(["git", *args], cwd=root, capture_output=True, text=True, check=True).stdout.strip()


def test_revision_and_dirty_follow_the_tree(tmp_path: Path) -> None:
    """A clean commit reads as its short hash and not dirty; an edited tracked file makes it dirty."""
    git(tmp_path, "init", "-q")
    (tmp_path / "a.txt").write_text("one\n")
    git(tmp_path, "add", "a.txt")
    git(tmp_path, "-c", "user.name=t", "-c", "user.email=t@example.invalid", "commit", "-q", "-m", "one")
    head = git(tmp_path, "rev-parse", "--short", "HEAD")
    assert git_state(tmp_path) == {"revision": head, "dirty": False}
    (tmp_path / "a.txt").write_text("two\n")
    assert git_state(tmp_path) == {"revision": head, "dirty": True}


def test_outside_a_repository_nothing_is_claimed(tmp_path: Path) -> None:
    """Where git cannot tell, both are None rather than a guess."""
    assert git_state(tmp_path / "missing") == {"revision": None, "dirty": None}
