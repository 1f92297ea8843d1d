"""Why a TriKD run's L_SD diverged: the shared encoder's tokens and the fusion's gain on them.

For each checkpoint (a run with a teacher), on 128 held-out windows (fixed draw):
  |F_S|, |F_dep|, |F_T|   mean L2 norm of a token: E(rgb), E(heatmap), fusion(E(rgb), E(heatmap))
  spread                 across-frame std of E(rgb) relative to its across-frame mean (per token,
                         norms averaged): ~0 means the encoder ignores its images
  beta                   <F_S, F_T> / <F_S, F_S>: the L_SD target's size along the student's
                         tokens. With the target detached but computed by the same encoder, a
                         step that moves F_S towards it moves it too; beta > 1 on
                         image-independent tokens makes the chase grow them without bound
  L_SD                   Eq. 2 on these windows

  PYTHONPATH=train_py .venv/bin/python scripts/spatial_collapse.py --data data/hard-heldout.hdf5 RUN/last.pt ...
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from monolift_train import checkpoint as ckpt_io
from monolift_train.config import from_dict
from monolift_train.model import MonoLift
from monolift_train.train import spread
from monolift_train.validate import held_out


def tokens(checkpoint: str, data: str, n: int = 128) -> dict[str, float]:
    state = ckpt_io.load(checkpoint)
    cfg = from_dict(state["config"], checkpoint)
    if not cfg.loss.has_teacher:
        raise SystemExit(f"{checkpoint}: variant {cfg.loss.variant!r} has no teacher, no fused tokens")
    windows, _ = held_out(cfg, data, state["action_mean"].numpy(), state["action_std"].numpy(), checkpoint)
    model = MonoLift(cfg)
    model.load_state_dict(state["model"])
    model.eval()
    idx = np.random.default_rng(0).permutation(len(windows))[:n]
    rgb, heat, _, _ = windows.batch(idx, True)
    with torch.no_grad():
        f_s, f_dep = model.encode(torch.from_numpy(rgb), torch.from_numpy(heat))
        f_t = model.fusion(f_s, f_dep)
    return {"step": int(state["step"]), **measures(f_s, f_dep, f_t)}


def measures(f_s: torch.Tensor, f_dep: torch.Tensor, f_t: torch.Tensor) -> dict[str, float]:
    """The columns above from [F, N, D] tokens: student (E(rgb)), heatmap (E(heatmap)) and
    fused (the L_SD target). L_SD is Eq. 2 per token (squared L2 over D), averaged."""

    def norm(x):
        return float(x.norm(dim=-1).mean())

    return {
        "F_S": norm(f_s),
        "F_dep": norm(f_dep),
        "F_T": norm(f_t),
        "spread": spread(f_s),  # what training's collapse warning checks
        "beta": float((f_s * f_t).sum() / (f_s * f_s).sum()),
        "L_SD": float((f_s - f_t).pow(2).sum(-1).mean()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="held-out demonstrations (the run's data.heldout_path)")
    ap.add_argument("checkpoints", nargs="+")
    a = ap.parse_args()
    print("| checkpoint | step | ‖F_S‖ | ‖F_dep‖ | ‖F_T‖ | spread | beta | L_SD |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for c in a.checkpoints:
        r = tokens(c, a.data)
        print(
            f"| {c} | {r['step']} | {r['F_S']:.2f} | {r['F_dep']:.2f} | {r['F_T']:.2f} | {r['spread']:.4f} | "
            f"{r['beta']:.3f} | {r['L_SD']:.3g} |"
        )


if __name__ == "__main__":
    main()
