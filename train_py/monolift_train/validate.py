"""Open-loop validation of a checkpoint on held-out demonstrations.

What this file holds: :func:`validate`, the actor loss (Eq. 1's Gaussian NLL, or the
discrete head's cross-entropy) and the action MSE of the student and the teacher path on
every H-frame window of a dataset the run did not train on (collect it with another
``--seed``). Targets are normalised with the checkpoint's action statistics, the ones the
policy was trained and deployed with, not the held-out file's. Deterministic: eval mode,
no augmentation, fp32.

The teacher's advantage, for the variants with a teacher: its NLL and MSE again with every
window's heatmaps taken from another window (one seeded permutation of all windows:
``teacher_shuffled``), and ``heatmap_shift``, the RMS distance (normalised action units)
its mean action moves by. A teacher that ignores its heatmaps moves by ~0; with TriKD the
student can only learn depth from a teacher that does not. With both paths,
``teacher_advantage`` is the student's NLL and MSE minus the teacher's.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from . import checkpoint as ckpt_io
from . import language
from .config import from_dict
from .dataset import DatasetError, read_for_config
from .losses import actor_loss
from .model import MonoLift
from .windows import Windows


def held_out(cfg, data: str | Path, action_mean: np.ndarray, action_std: np.ndarray, whose: str):
    """(windows, normalised targets) of a held-out file for a run of ``cfg``; the frames'
    size and the action dimension must be the run's."""
    need_heat = cfg.loss.has_teacher
    demos = read_for_config(cfg, data, need_heat)
    if demos.image_size != (cfg.model.image_size, cfg.model.image_size):
        raise DatasetError(
            f"{data}: frames are {demos.image_size[0]}x{demos.image_size[1]}, {whose} "
            f"was trained on {cfg.model.image_size}x{cfg.model.image_size}"
        )
    if demos.action_dim != cfg.model.action_dim:
        raise DatasetError(f"{data}: actions have {demos.action_dim} dims, {whose} has {cfg.model.action_dim}")
    windows = Windows(demos, cfg.model.history, language.embed(demos.unique_instructions()))
    return windows, ((demos.actions - action_mean) / action_std).astype(np.float32)


def measure(model: MonoLift, windows: Windows, targets: np.ndarray, batch_size: int = 64, seed: int = 0) -> dict:
    """The numbers of :func:`validate` for ``model`` as it is (put it in eval mode first)."""
    need_heat = model.cfg.loss.has_teacher
    sums: dict[str, dict[str, float]] = {}
    n = len(windows)
    perm = np.random.default_rng(seed).permutation(n)

    def add(path, o, target):
        s = sums.setdefault(path, {"nll": 0.0, "mse": 0.0})
        s["nll"] += float(actor_loss(o, target)) * len(target)
        s["mse"] += float((o["mean"] - target).pow(2).mean(-1).sum())

    shift = 0.0
    with torch.no_grad():
        for lo in range(0, n, batch_size):
            idx = np.arange(lo, min(n, lo + batch_size))
            rgb, heat, instr, _ = windows.batch(idx, need_heat)
            target = torch.from_numpy(targets[windows.start[idx] + windows.step[idx]])
            rgb_t, instr_t = torch.from_numpy(rgb), torch.from_numpy(instr)
            out = model(rgb_t, None if heat is None else torch.from_numpy(heat), instr_t)
            for path, o in out.items():
                add(path, o, target)
            if "teacher" in out:
                other = torch.from_numpy(windows.batch(perm[idx], True)[1])
                o = model.teacher(rgb_t, other, instr_t)
                add("teacher_shuffled", o, target)
                shift += float((o["mean"] - out["teacher"]["mean"]).pow(2).mean(-1).sum())
    r = {"windows": n, **{p: {k: v / n for k, v in s.items()} for p, s in sums.items()}}
    if "teacher" in r:
        r["heatmap_shift"] = float(np.sqrt(shift / n))
    if "teacher" in r and "student" in r:
        r["teacher_advantage"] = {k: r["student"][k] - r["teacher"][k] for k in ("nll", "mse")}
    return r


def flat(r: dict) -> dict[str, float]:
    """One row of numbers (``student_nll``, ``teacher_shuffled_mse``, ``heatmap_shift``, ...)."""
    row = {}
    for k, v in r.items():
        if isinstance(v, dict):
            row.update({f"{k}_{kk}": vv for kk, vv in v.items()})
        elif k == "heatmap_shift":
            row[k] = v
    return row


def validate(checkpoint: str | Path, data: str | Path, batch_size: int = 64, seed: int = 0) -> dict:
    """{"windows": n, "student": {"nll", "mse"}, "teacher": {...}, ...} (the paths the
    variant has)."""
    state = ckpt_io.load(checkpoint)
    cfg = from_dict(state["config"], str(checkpoint))
    windows, targets = held_out(
        cfg, data, state["action_mean"].numpy(), state["action_std"].numpy(), f"the checkpoint {checkpoint}"
    )
    model = MonoLift(cfg)
    model.load_state_dict(state["model"])
    model.eval()
    return {
        "checkpoint": str(checkpoint),
        "data": str(data),
        "step": int(state["step"]),
        **measure(model, windows, targets, batch_size, seed),
    }
