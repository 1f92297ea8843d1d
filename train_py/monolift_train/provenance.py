"""Which code a run was built from: the commit and whether the tree was clean.

A run's checkpoint holds ``{"commit", "clean"}`` and its run directory a
``provenance.json`` with the paths that made the tree dirty; a study table refuses runs of
different commits or of a dirty tree unless told to mix them. Outputs the pipeline writes
inside the checkout (``results/``, ``logs/``) do not make a tree dirty: a study writing
its own table must not taint its next run. Everything else does, untracked files included
(an untracked module changes what runs).
"""

from __future__ import annotations

import hashlib
import subprocess
from pathlib import Path

from .paths import REPO

OUTPUT_DIRS = ("results/", "logs/")


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def git_state(repo: Path = REPO) -> dict:
    """``{"commit", "clean", "dirty"}``; commit ``"unknown"`` (and clean false) outside git."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True)
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=all"], cwd=repo, capture_output=True, text=True
        )
    except OSError:
        return {"commit": "unknown", "clean": False, "dirty": ["<git not found>"]}
    if head.returncode or status.returncode:
        return {"commit": "unknown", "clean": False, "dirty": ["<not a git checkout>"]}
    dirty = [line[3:] for line in status.stdout.splitlines() if line[3:] and not line[3:].startswith(OUTPUT_DIRS)]
    return {"commit": head.stdout.strip(), "clean": not dirty, "dirty": dirty}
