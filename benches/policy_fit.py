"""Does a trained policy fit its training windows, and does it use its images?

Loads a checkpoint, takes N training windows of its dataset and prints, per action
dimension: the correlation of the student's predicted mean with the target (and what the
per-task mean action alone reaches), how far the prediction moves when the frames (or the
instructions) are shuffled across the batch, and how much the encoder's tokens vary across
frames. A policy that ignores its images moves < 0.01 under frame shuffling and correlates
no better than the per-task mean; a collapsed encoder's tokens barely vary.

usage: .venv/bin/python benches/policy_fit.py RUN/last.pt [--samples 256]
(for the RGB+Depth variant, loss.variant = "rgbd", the teacher path with its heatmaps is checked)
"""

import argparse

import numpy as np
import torch

from monolift_train import checkpoint
from monolift_train.config import from_dict
from monolift_train.model import MonoLift
from monolift_train.train import load_training_data


def corr(a, b):
    return [round(float(np.corrcoef(a[:, j], b[:, j])[0, 1]), 3) for j in range(a.shape[1])]


def main():
    p = argparse.ArgumentParser()
    p.add_argument("checkpoint")
    p.add_argument("--samples", type=int, default=256)
    a = p.parse_args()
    ck = checkpoint.load(a.checkpoint)
    cfg = from_dict(ck["config"])
    model = MonoLift(cfg)
    model.load_state_dict(ck["model"])
    model.eval()
    _, w = load_training_data(cfg, 0, 1)
    rng = np.random.default_rng(0)
    idx = rng.choice(len(w), min(a.samples, len(w)), replace=False)
    rgbd = not cfg.loss.has_student  # the RGB+Depth baseline: its teacher path is the policy
    rgb, heat, instr, target = w.batch(idx, rgbd)
    perm = rng.permutation(len(idx))
    with torch.inference_mode():

        def run(r, i, h=heat):
            if rgbd:
                return model.teacher(torch.from_numpy(r), torch.from_numpy(h), torch.from_numpy(i))["mean"].numpy()
            return model.student(torch.from_numpy(r), torch.from_numpy(i))["mean"].numpy()

        mean = run(rgb, instr)
        # frames shuffled: for the RGB+Depth policy the heatmaps move with their frames
        frames_shuffled = run(rgb[perm], instr, heat[perm] if rgbd else None)
        instr_shuffled = run(rgb, instr[perm])
        tokens = model.encoder(torch.from_numpy(rgb[:64]))
    task = w.instr_of_demo[w.demo_of[idx]]
    per_task = np.stack([target[task == t].mean(0) for t in task])
    print(f"{cfg.name} ({cfg.loss.variant}), step {ck['step']}, {len(idx)} training windows")
    print("corr(predicted mean, target) per dim  ", corr(mean, target))
    print("corr(per-task mean action, target)    ", corr(per_task, target))
    print(
        "mean |change|, frames shuffled        ", [round(float(x), 3) for x in np.abs(mean - frames_shuffled).mean(0)]
    )
    print("mean |change|, instructions shuffled  ", [round(float(x), 3) for x in np.abs(mean - instr_shuffled).mean(0)])
    print(
        f"encoder tokens: mean |x| {tokens.abs().mean().item():.3f}, std across frames {tokens.std(0).mean().item():.4f}"
    )


if __name__ == "__main__":
    main()
