"""scripts/spatial_collapse.py: the collapse measures against hand computations."""

from __future__ import annotations

import importlib.util

import pytest
import torch

from conftest import REPO


def _script():
    spec = importlib.util.spec_from_file_location("spatial_collapse", REPO / "scripts/spatial_collapse.py")
    m = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(m)
    return m


def test_image_independent_tokens_chasing_a_larger_target():
    m = _script()
    # every frame the same tokens (3, 4)·k for token k: spread 0; the target 1.1 times them
    tok = torch.tensor([[3.0, 4.0], [6.0, 8.0]])  # (N=2, D=2): norms 5 and 10
    f_s = tok.expand(4, 2, 2).clone()
    r = m.measures(f_s, f_s.clone(), 1.1 * f_s)
    assert r["F_S"] == pytest.approx(7.5) and r["F_dep"] == pytest.approx(7.5)
    assert r["F_T"] == pytest.approx(8.25)
    assert r["spread"] == 0.0
    assert r["beta"] == pytest.approx(1.1)
    # per token ‖0.1·t‖²: 0.25 and 1.0, averaged
    assert r["L_SD"] == pytest.approx(0.625)


def test_tokens_that_follow_the_image():
    m = _script()
    # two frames of one token, (1, 0) and (3, 0): mean (2, 0), std (sqrt 2, 0) (unbiased)
    f_s = torch.tensor([[[1.0, 0.0]], [[3.0, 0.0]]])
    f_t = torch.tensor([[[0.0, 1.0]], [[0.0, 1.0]]])  # orthogonal to the student's: beta 0
    r = m.measures(f_s, f_t, f_t)
    assert r["spread"] == pytest.approx(2**0.5 / 2)
    assert r["beta"] == pytest.approx(0.0)
    assert r["L_SD"] == pytest.approx((2 + 10) / 2)  # 1 + 1 and 9 + 1
