"""Training-side instruments of issue 16: per-term gradient norms, provenance and
byte-for-byte reproducible checkpoints."""

import csv
import hashlib
import json

import numpy as np
import pytest
import torch

from monolift_train import checkpoint as ckpt_io
from monolift_train.config import from_dict
from monolift_train.losses import monolift_loss
from monolift_train.model import MonoLift
from monolift_train.provenance import git_state
from monolift_train.train import SHARED_MODULES, term_grad_norms, term_weights, train

from conftest import tiny_dict

TERMS = ("actor_student", "actor_teacher", "spatial", "temporal", "action")


def test_each_terms_gradient_norm_equals_its_own_backward(tmp_path):
    cfg = from_dict(tiny_dict(tmp_path), "tiny")
    torch.manual_seed(0)
    model = MonoLift(cfg)
    b, h, s = 4, cfg.model.history, cfg.model.image_size
    rgb = torch.randint(0, 256, (b, h, s, s, 3), dtype=torch.uint8)
    heat = torch.randint(0, 256, (b, h, s, s, 3), dtype=torch.uint8)
    instr, target = torch.randn(b, cfg.model.lang_dim), torch.randn(b, cfg.model.action_dim)
    k = 0.5
    weights = term_weights(cfg.loss, k)
    _, parts = monolift_loss(model(rgb, heat, instr), target, cfg.loss, h, scale=k)
    got = term_grad_norms(model, parts, weights)
    assert set(got) == {f"gn_{m}_{t}" for m in SHARED_MODULES for t in TERMS}
    for t in TERMS:  # by hand: a fresh forward, that term alone (weighted), .backward()
        model.zero_grad(set_to_none=True)
        _, p = monolift_loss(model(rgb, heat, instr), target, cfg.loss, h, scale=k)
        (weights[t] * p[t]).backward()
        for m in SHARED_MODULES:
            want = np.sqrt(
                sum(float(q.grad.pow(2).sum()) for q in getattr(model, m).parameters() if q.grad is not None)
            )
            assert got[f"gn_{m}_{t}"] == pytest.approx(want, rel=1e-5, abs=1e-9), (m, t)
    # L_SD reaches the encoder only (the teacher side is detached, the decoder is after it)
    assert got["gn_decoder_spatial"] == 0.0 and got["gn_encoder_spatial"] > 0


def _state(path):
    return ckpt_io.load(path)["model"]


def test_gradient_norm_logging_leaves_training_unchanged_and_fills_metrics(tiny):
    cfg, tmp = tiny
    on = cfg.replace(train={"steps": 6, "log_every": 2, "out_dir": str(tmp / "on")})
    off = cfg.replace(train={"steps": 6, "log_every": 2, "out_dir": str(tmp / "off"), "grad_norms": False})
    a, b = _state(train(on)), _state(train(off))
    for n in a:
        assert torch.equal(a[n], b[n]), n
    with open(tmp / "on/metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [2, 4, 6]
    for r in rows:
        assert float(r["gn_encoder_actor_student"]) > 0 and float(r["gn_decoder_actor_teacher"]) > 0
        assert float(r["distill_scale"]) == 1.0
    with open(tmp / "off/metrics.csv") as f:
        assert not any(k.startswith("gn_") for k in next(csv.DictReader(f)))


def test_the_same_commit_config_and_seed_give_the_same_checkpoint_bytes(tiny):
    cfg, tmp = tiny
    cfg = cfg.replace(train={"steps": 8})
    first = hashlib.sha256(train(cfg).read_bytes()).hexdigest()
    second = hashlib.sha256(train(cfg, fresh=True).read_bytes()).hexdigest()
    assert first == second
    third = hashlib.sha256(train(cfg.replace(train={"seed": 1}), fresh=True).read_bytes()).hexdigest()
    assert third != first


def test_a_run_records_the_commit_it_was_built_from(tiny):
    cfg, tmp = tiny
    cfg = cfg.replace(train={"steps": 4})
    last = train(cfg, stop_after=2)
    here = git_state()
    seg = ckpt_io.load(last)["provenance"]
    assert seg == [{"from_step": 0, "commit": here["commit"], "clean": here["clean"]}]
    prov = json.loads((tmp / "run/provenance.json").read_text())
    assert prov["segments"] == seg and prov["dirty"] == here["dirty"]
    # a resume from the same commit and tree state adds no segment; one from another does
    train(cfg, resume=True)
    assert ckpt_io.load(last)["step"] == 4 and ckpt_io.load(last)["provenance"] == seg
    state = ckpt_io.load(last)
    state["provenance"] = [{"from_step": 0, "commit": "0" * 40, "clean": True}]
    ckpt_io.save_atomic(state, last)
    train(cfg.replace(train={"steps": 4}), resume=True)  # nothing left to train: the segments are rewritten
    assert json.loads((tmp / "run/provenance.json").read_text())["segments"] == [
        {"from_step": 0, "commit": "0" * 40, "clean": True},
        {"from_step": 4, **{k: here[k] for k in ("commit", "clean")}},
    ]
