"""Open-loop validation of a checkpoint on held-out demonstrations.

What this file holds: :func:`validate`, the actor loss (Eq. 1's Gaussian NLL, or the
discrete head's cross-entropy) and the action MSE of the student and the teacher path on
every H-frame window of a dataset the run did not train on (collect it with another
``--seed``). Targets are normalised with the checkpoint's action statistics, the ones the
policy was trained and deployed with, not the held-out file's. Deterministic: eval mode,
no augmentation, fp32.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from . import checkpoint as ckpt_io
from . import language
from .config import from_dict
from .data import DatasetError, Windows, read_dataset
from .losses import actor_loss
from .model import MonoLift


def validate(checkpoint: str | Path, data: str | Path, batch_size: int = 64) -> dict:
    """{"windows": n, "student": {"nll", "mse"}, "teacher": {...}} (the paths the variant has)."""
    state = ckpt_io.load(checkpoint)
    cfg = from_dict(state["config"], str(checkpoint))
    need_heat = cfg.loss.has_teacher
    demos = read_dataset(data, cfg.data.camera, cfg.data.tasks or None, need_heatmap=need_heat)
    if demos.image_size != (cfg.model.image_size, cfg.model.image_size):
        raise DatasetError(f"{data}: frames are {demos.image_size[0]}x{demos.image_size[1]}, the checkpoint "
                           f"{checkpoint} was trained on {cfg.model.image_size}x{cfg.model.image_size}")
    if demos.action_dim != cfg.model.action_dim:
        raise DatasetError(f"{data}: actions have {demos.action_dim} dims, the checkpoint has {cfg.model.action_dim}")
    windows = Windows(demos, cfg.model.history, language.embed(demos.unique_instructions()))
    mean, std = state["action_mean"].numpy(), state["action_std"].numpy()
    targets = ((demos.actions - mean) / std).astype(np.float32)
    model = MonoLift(cfg)
    model.load_state_dict(state["model"])
    model.eval()
    sums: dict[str, dict[str, float]] = {}
    n = len(windows)
    with torch.no_grad():
        for lo in range(0, n, batch_size):
            idx = np.arange(lo, min(n, lo + batch_size))
            rgb, heat, instr, _ = windows.batch(idx, need_heat)
            target = torch.from_numpy(targets[windows.start[idx] + windows.step[idx]])
            out = model(torch.from_numpy(rgb), None if heat is None else torch.from_numpy(heat),
                        torch.from_numpy(instr))
            for path, o in out.items():
                s = sums.setdefault(path, {"nll": 0.0, "mse": 0.0})
                s["nll"] += float(actor_loss(o, target)) * len(idx)
                s["mse"] += float((o["mean"] - target).pow(2).mean(-1).sum())
    return {"checkpoint": str(checkpoint), "data": str(data), "windows": n, "step": int(state["step"]),
            **{p: {k: v / n for k, v in s.items()} for p, s in sums.items()}}
