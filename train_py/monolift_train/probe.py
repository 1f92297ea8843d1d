"""How much 3-D information do a checkpoint's frozen tokens carry?

What this file holds: :func:`probe`, a linear (ridge) readout of the end-effector height
and the task object's 3-D position from the spatial tokens of held-out demonstrations:
the RGB tokens E(rgb) (every variant), the heatmap tokens E(heatmap) and the fused tokens
F(E(rgb), E(heatmap)) (the variants with a teacher). One frame is one sample; its tokens
(N x D, flattened: where a thing is in the grid is part of what is read out) are
standardised with the fitting half's statistics. The demonstrations are split by demo
(even-numbered demos fit the probe, odd ones test it), so no test frame has a
neighbouring frame in the fit; the ridge penalty is chosen by leave-one-out on the fitting
half alone (``RidgeCV``). The result is R^2 on the test half per target, and the same
readout from the raw pixels (the frame downsampled to the token grid) as a floor.

Targets come from the dataset: ``obs/proprio`` (Meta-World: hand xyz, gripper; the height
is column 2) and ``obs/object_pos`` (collected since the probe exists; older files lack it
and are refused, naming what is missing).
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import torch

from . import checkpoint as ckpt_io
from . import names
from .config import from_dict
from .dataset import DatasetError, read_for_config
from .model import MonoLift

TARGETS = ("ee_z", "obj_x", "obj_y", "obj_z")
ALPHAS = tuple(10.0**k for k in range(-1, 6))


def _targets(path: Path, demo_names: list[str]) -> np.ndarray:
    """(frames, 4): end-effector height, object x, y, z, in the order of ``demo_names``."""
    rows = []
    with h5py.File(path, "r") as f:
        data = f[names.DS_DATA]
        for key in demo_names:
            obs = data[key][names.DS_OBS]
            missing = [k for k in (names.DS_PROPRIO, names.DS_OBJECT_POS) if k not in obs]
            if missing:
                raise DatasetError(
                    f"{path}: {names.DS_DATA}/{key}/{names.DS_OBS} has no "
                    f"{' or '.join(missing)}; the probe reads the end-effector height from "
                    f"{names.DS_PROPRIO} and the object position from {names.DS_OBJECT_POS} "
                    f"(collect the held-out demonstrations again: collection records both)"
                )
            p, o = obs[names.DS_PROPRIO][()], obs[names.DS_OBJECT_POS][()]
            rows.append(np.concatenate([p[:, 2:3], o[:, :3]], axis=1))
    return np.concatenate(rows).astype(np.float64)


def _r2(fit_x, fit_y, test_x, test_y) -> tuple[list[float], float]:
    from sklearn.linear_model import RidgeCV
    from sklearn.metrics import r2_score

    mu, sd = fit_x.mean(0), fit_x.std(0) + 1e-6
    model = RidgeCV(alphas=ALPHAS).fit((fit_x - mu) / sd, fit_y)
    pred = model.predict((test_x - mu) / sd)
    return [float(r2_score(test_y[:, j], pred[:, j])) for j in range(test_y.shape[1])], float(model.alpha_)


def probe(
    checkpoint: str | Path, data: str | Path, max_frames: int = 4000, batch_size: int = 128, seed: int = 0
) -> dict:
    """{"frames_fit", "frames_test", "r2": {tokens: {target: R^2}}, "alpha": {tokens: alpha}}."""
    state = ckpt_io.load(checkpoint)
    cfg = from_dict(state["config"], str(checkpoint))
    teacher = cfg.loss.has_teacher
    demos = read_for_config(cfg, data, teacher)
    if demos.image_size != (cfg.model.image_size, cfg.model.image_size):
        raise DatasetError(
            f"{data}: frames are {demos.image_size[0]}x{demos.image_size[1]}, the checkpoint "
            f"{checkpoint} was trained on {cfg.model.image_size}x{cfg.model.image_size}"
        )
    y_all = _targets(Path(data), demos.demo_names)
    demo_of = np.repeat(np.arange(len(demos.demo_names)), np.diff(demos.offsets))
    if len(demos.demo_names) < 2:
        raise DatasetError(f"{data}: the probe needs at least 2 demonstrations (one to fit, one to test)")
    rng = np.random.default_rng(seed)
    frames = np.arange(len(demo_of))
    if len(frames) > max_frames:
        frames = np.sort(rng.choice(frames, max_frames, replace=False))
    model = MonoLift(cfg)
    model.load_state_dict(state["model"])
    model.eval()
    feats: dict[str, list[np.ndarray]] = {"pixels": [], "rgb": []}
    if teacher:
        feats.update(heatmap=[], fused=[])
    grid = cfg.model.image_size // cfg.model.stride
    with torch.no_grad():
        for lo in range(0, len(frames), batch_size):
            idx = frames[lo : lo + batch_size]
            rgb = torch.from_numpy(demos.rgb[idx][:, None])  # (B, 1, h, w, 3)
            f_rgb = model.encoder(rgb)  # (B, N, D)
            feats["rgb"].append(f_rgb.flatten(1).numpy())
            px = torch.nn.functional.adaptive_avg_pool2d(rgb[:, 0].permute(0, 3, 1, 2).float(), grid)
            feats["pixels"].append(px.flatten(1).numpy())
            if teacher:
                f_dep = model.encoder(torch.from_numpy(demos.heatmap[idx][:, None]))
                feats["heatmap"].append(f_dep.flatten(1).numpy())
                feats["fused"].append(model.fusion(f_rgb, f_dep).flatten(1).numpy())
    fit = demo_of[frames] % 2 == 0
    y = y_all[frames]
    out = {
        "checkpoint": str(checkpoint),
        "data": str(data),
        "step": int(state["step"]),
        "variant": cfg.loss.variant,
        "frames_fit": int(fit.sum()),
        "frames_test": int((~fit).sum()),
        "targets": list(TARGETS),
        "r2": {},
        "alpha": {},
    }
    for kind, parts in feats.items():
        x = np.concatenate(parts).astype(np.float64)
        r2, alpha = _r2(x[fit], y[fit], x[~fit], y[~fit])
        out["r2"][kind] = dict(zip(TARGETS, r2))
        out["alpha"][kind] = alpha
    return out
