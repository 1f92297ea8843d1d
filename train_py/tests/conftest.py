"""Shared fixtures: a tiny config and a synthetic dataset written in the demo format."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

from monolift_train.config import from_dict
from monolift_train.heatmaps import write_heatmaps
from monolift_train.synth import make_dataset

REPO = Path(__file__).resolve().parents[2]
PYTHON = sys.executable


def tiny_dict(tmp: Path, **sections) -> dict:
    d = {
        "name": "tiny",
        "data": {"path": str(tmp / "tiny.hdf5"), "synthetic": True, "synthetic_episodes": 3, "synthetic_steps": 10},
        "model": {
            "image_size": 16,
            "history": 3,
            "stem_channels": 8,
            "stage_channels": [8, 16],
            "stage_blocks": [1, 1],
            "norm_groups": 4,
            "d_model": 32,
            "decoder_layers": 1,
            "decoder_heads": 2,
            "ff_dim": 64,
            "fusion_heads": 2,
            "head_layers": 2,
            "head_hidden": 32,
        },
        "train": {
            "steps": 30,
            "batch_size": 8,
            "lr": 1e-3,
            "warmup_steps": 5,
            "log_every": 1,
            "checkpoint_every": 10,
            "out_dir": str(tmp / "run"),
            "augment_shift": 1,
            "device": "cpu",
        },
    }
    for sec, values in sections.items():
        d.setdefault(sec, {}).update(values)
    return d


@pytest.fixture(scope="session", autouse=True)
def _embedding_cache(tmp_path_factory):
    # One MiniLM cache for the whole session; subprocesses inherit it.
    os.environ["MONOLIFT_CACHE"] = str(tmp_path_factory.mktemp("cache"))
    os.environ["HF_HUB_OFFLINE"] = "1"


@pytest.fixture
def tiny(tmp_path):
    """(config, tmp dir) with the synthetic dataset and its heatmaps already written (what
    the data stage writes for a variant with a teacher)."""
    cfg = from_dict(tiny_dict(tmp_path), "tiny")
    make_dataset(
        cfg.data.path, cfg.model.image_size, cfg.data.synthetic_episodes, cfg.data.synthetic_steps, 0, cfg.data.camera
    )
    write_heatmaps(cfg.data.path, cfg.data.camera)
    return cfg, tmp_path


def write_toml(path: Path, d: dict) -> Path:
    """Minimal TOML writer for the nested dicts above (str, int, float, bool, lists)."""

    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(v)

    lines = [f"{k} = {val(v)}" for k, v in d.items() if not isinstance(v, dict)]
    for k, v in d.items():
        if isinstance(v, dict):
            lines.append(f"[{k}]")
            lines += [f"{kk} = {val(vv)}" for kk, vv in v.items()]
    path.write_text("\n".join(lines) + "\n")
    return path
