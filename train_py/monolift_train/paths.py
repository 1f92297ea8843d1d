"""The repository root, defined once: config paths are relative to it, and the studies and
the evaluator find the release binaries under it."""

from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[2]  # train_py/monolift_train/paths.py -> the repository


def resolve(path: str | Path) -> Path:
    """Config paths are relative to the repository root unless absolute."""
    p = Path(path)
    return p if p.is_absolute() else REPO / p
