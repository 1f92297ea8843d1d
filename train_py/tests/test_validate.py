"""Held-out validation: the numbers are the actor loss and MSE over every window."""

import numpy as np
import pytest
import torch

from monolift_train import language
from monolift_train.data import DatasetError, Windows, read_dataset, write_heatmaps
from monolift_train.losses import gaussian_nll
from monolift_train.model import MonoLift
from monolift_train.synth import make_dataset
from monolift_train.train import train
from monolift_train.validate import validate


def test_validate_is_the_mean_nll_and_mse_over_all_held_out_windows(tiny):
    cfg, tmp = tiny
    last = train(cfg.replace(train={"steps": 3}))
    held = tmp / "held.hdf5"
    make_dataset(held, cfg.model.image_size, 2, 7, 99, cfg.data.camera)
    write_heatmaps(held, cfg.data.camera)
    r = validate(last, held, batch_size=5)
    # by hand: one batch of every window, targets normalised with the checkpoint's statistics
    state = torch.load(last, weights_only=False)
    m = MonoLift(cfg)
    m.load_state_dict(state["model"])
    m.eval()
    d = read_dataset(held, cfg.data.camera, need_heatmap=True)
    w = Windows(d, cfg.model.history, language.embed(d.unique_instructions()))
    idx = np.arange(len(w))
    rgb, heat, instr, _ = w.batch(idx, True)
    target = torch.from_numpy(((d.actions - state["action_mean"].numpy()) / state["action_std"].numpy())
                              .astype(np.float32)[w.start + w.step])
    with torch.no_grad():
        out = m(torch.from_numpy(rgb), torch.from_numpy(heat), torch.from_numpy(instr))
    assert r["windows"] == len(w) > 5  # not a multiple of the batch size: the last batch is partial
    assert len(w) % 5
    for path in ("student", "teacher"):
        o = out[path]
        assert r[path]["nll"] == pytest.approx(float(gaussian_nll(o["mean"], o["std"], target)), rel=1e-5)
        assert r[path]["mse"] == pytest.approx(float((o["mean"] - target).pow(2).mean()), rel=1e-5)


def test_validate_refuses_frames_of_another_size(tiny):
    cfg, tmp = tiny
    last = train(cfg.replace(train={"steps": 1}))
    other = tmp / "other.hdf5"
    make_dataset(other, cfg.model.image_size * 2, 1, 5, 1, cfg.data.camera)
    write_heatmaps(other, cfg.data.camera)
    with pytest.raises(DatasetError, match="trained on 16x16"):
        validate(last, other)
