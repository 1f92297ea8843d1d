"""Held-out validation: the numbers are the actor loss and MSE over every window."""

import numpy as np
import pytest
import torch

from monolift_train import language
from monolift_train.dataset import DatasetError, read_dataset
from monolift_train.heatmaps import write_heatmaps
from monolift_train.losses import gaussian_nll
from monolift_train.model import MonoLift
from monolift_train.synth import make_dataset
from monolift_train.train import train
from monolift_train.validate import validate
from monolift_train.windows import Windows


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
    target = torch.from_numpy(
        ((d.actions - state["action_mean"].numpy()) / state["action_std"].numpy()).astype(np.float32)[w.start + w.step]
    )
    with torch.no_grad():
        out = m(torch.from_numpy(rgb), torch.from_numpy(heat), torch.from_numpy(instr))
    assert r["windows"] == len(w) > 5  # not a multiple of the batch size: the last batch is partial
    assert len(w) % 5
    for path in ("student", "teacher"):
        o = out[path]
        assert r[path]["nll"] == pytest.approx(float(gaussian_nll(o["mean"], o["std"], target)), rel=1e-5)
        assert r[path]["mse"] == pytest.approx(float((o["mean"] - target).pow(2).mean()), rel=1e-5)
    # the teacher with every window's heatmaps from another window (the seeded permutation)
    perm = np.random.default_rng(0).permutation(len(w))
    with torch.no_grad():
        shuf = m.teacher(torch.from_numpy(rgb), torch.from_numpy(w.batch(perm, True)[1]), torch.from_numpy(instr))
    assert r["teacher_shuffled"]["nll"] == pytest.approx(
        float(gaussian_nll(shuf["mean"], shuf["std"], target)), rel=1e-5
    )
    want = float((shuf["mean"] - out["teacher"]["mean"]).pow(2).mean(-1).mean().sqrt())
    assert r["heatmap_shift"] == pytest.approx(want, rel=1e-5) and want > 0
    assert r["teacher_advantage"]["nll"] == pytest.approx(r["student"]["nll"] - r["teacher"]["nll"])


def test_validate_refuses_frames_of_another_size(tiny):
    cfg, tmp = tiny
    last = train(cfg.replace(train={"steps": 1}))
    other = tmp / "other.hdf5"
    make_dataset(other, cfg.model.image_size * 2, 1, 5, 1, cfg.data.camera)
    write_heatmaps(other, cfg.data.camera)
    with pytest.raises(DatasetError, match="trained on 16x16"):
        validate(last, other)


def _planted(path, n_demos=8, steps=25, size=16, seed=0):
    """Frames with one bright square whose column is the object's x and whose row is the
    hand's height; the object's y and z are noise no frame shows."""
    from monolift_train.dataset import Episode, write_dataset

    rng = np.random.default_rng(seed)
    eps = []
    for d in range(n_demos):
        ox, hz = rng.uniform(0, 1, steps), rng.uniform(0, 1, steps)
        rgb = np.zeros((steps, size, size, 3), np.uint8)
        for t in range(steps):
            c, r = int(ox[t] * (size - 4)), int(hz[t] * (size - 4))
            rgb[t, r : r + 4, c : c + 4] = 255
        eps.append(
            Episode(
                task="t",
                instruction="do it",
                rgb=rgb,
                actions=rng.normal(size=(steps, 4)).astype(np.float32),
                proprio=np.stack([ox, ox, hz, ox], 1).astype(np.float32),
                object_pos=np.stack([ox, rng.normal(size=steps), rng.normal(size=steps)], 1).astype(np.float32),
            )
        )
    write_dataset(path, eps, "corner2", env="synthetic", action_low=-np.ones(4), action_high=np.ones(4))


def test_probe_reads_out_what_the_frames_show_and_not_what_they_hide(tiny):
    from monolift_train.probe import probe

    cfg, tmp = tiny
    last = train(cfg.replace(train={"steps": 2}, loss={"variant": "rgb-only"}))
    _planted(tmp / "planted.hdf5")
    r = probe(last, tmp / "planted.hdf5")
    assert r["frames_fit"] == r["frames_test"] == 4 * 25  # even demos fit, odd ones test
    assert set(r["r2"]) == {"pixels", "rgb"}  # an RGB-only run has no heatmap or fused tokens
    # the square's position in 4 (pixels: 2x2 cells of the 16x16 frame) or 2x2x32 (tokens of
    # a barely trained encoder) linear features: well read out, not perfectly
    assert r["r2"]["pixels"]["obj_x"] > 0.7 and r["r2"]["pixels"]["ee_z"] > 0.7, r["r2"]
    assert r["r2"]["rgb"]["obj_x"] > 0.4 and r["r2"]["rgb"]["ee_z"] > 0.4, r["r2"]
    for kind in ("pixels", "rgb"):
        assert r["r2"][kind]["obj_y"] < 0.1 and r["r2"][kind]["obj_z"] < 0.1, r["r2"]


def test_probe_names_what_a_dataset_lacks(tiny):
    from monolift_train.probe import probe

    cfg, tmp = tiny
    last = train(cfg.replace(train={"steps": 1}, loss={"variant": "rgb-only"}))
    with pytest.raises(DatasetError, match="has no object_pos"):
        probe(last, cfg.data.path)  # the synthetic generator records no object positions


def test_validation_during_training_is_validate_at_each_checkpoint_and_changes_nothing(tiny):
    import csv

    cfg, tmp = tiny
    held = tmp / "held.hdf5"
    make_dataset(held, cfg.model.image_size, 2, 7, 99, cfg.data.camera)
    write_heatmaps(held, cfg.data.camera)
    with_val = cfg.replace(
        data={"heldout_path": str(held)}, train={"steps": 12, "checkpoint_every": 5, "out_dir": str(tmp / "val")}
    )
    plain = cfg.replace(train={"steps": 12, "checkpoint_every": 5, "out_dir": str(tmp / "plain")})
    last = train(with_val)
    a, b = torch.load(last, weights_only=False)["model"], torch.load(train(plain), weights_only=False)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a), "validating does not change the run"
    with open(tmp / "val/validation.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [5, 10, 12]
    r = validate(last, held)
    for k in ("student_nll", "student_mse", "teacher_nll", "teacher_shuffled_nll", "heatmap_shift"):
        want = r[k] if k == "heatmap_shift" else r[k.rsplit("_", 1)[0]][k.rsplit("_", 1)[1]]
        assert float(rows[-1][k]) == pytest.approx(want, rel=1e-4, abs=1e-6), k
    # a resume of the finished run adds no second row for its last step
    train(with_val, resume=True)
    with open(tmp / "val/validation.csv") as f:
        assert [int(r["step"]) for r in csv.DictReader(f)] == [5, 10, 12]
