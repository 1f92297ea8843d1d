import math

import pytest
import torch

from monolift_train.config import from_dict
from monolift_train.losses import (
    action_distillation,
    central_difference,
    gaussian_nll,
    monolift_loss,
    spatial_distillation,
    temporal_distillation,
)
from monolift_train.model import MonoLift

from conftest import tiny_dict


def test_gaussian_nll_by_hand():
    # One sample, two dims: N(1 | 0, 1) and N(0 | 0, 2).
    mean = torch.tensor([[0.0, 0.0]])
    std = torch.tensor([[1.0, 2.0]])
    target = torch.tensor([[1.0, 0.0]])
    want = (0.5 + 0.5 * math.log(2 * math.pi)) + (math.log(2.0) + 0.5 * math.log(2 * math.pi))
    assert gaussian_nll(mean, std, target).item() == pytest.approx(want, rel=1e-6)


def test_kl_of_two_known_gaussians():
    # KL(N(1, 1) || N(0, 2^2)) = log 2 + (1 + 1) / 8 - 1/2
    kl = action_distillation(torch.tensor([[1.0]]), torch.tensor([[1.0]]), torch.tensor([[0.0]]), torch.tensor([[2.0]]))
    assert kl.item() == pytest.approx(math.log(2.0) + 0.25 - 0.5, rel=1e-6)
    same = action_distillation(
        torch.tensor([[0.3, -1.0]]), torch.tensor([[0.5, 2.0]]), torch.tensor([[0.3, -1.0]]), torch.tensor([[0.5, 2.0]])
    )
    assert same.item() == pytest.approx(0.0, abs=1e-7)


def test_kl_direction_is_teacher_to_student():
    # KL(T||S) != KL(S||T) for these; the loss must be the former.
    mt, st, ms, ss = (torch.tensor([[0.0]]), torch.tensor([[1.0]]), torch.tensor([[0.0]]), torch.tensor([[3.0]]))
    forward = math.log(3.0) + 1.0 / 18.0 - 0.5
    assert action_distillation(mt, st, ms, ss).item() == pytest.approx(forward, rel=1e-6)


def test_central_difference_by_hand():
    f = torch.tensor([[[0.0], [1.0], [4.0], [9.0]]])  # t^2 at t = 0..3
    g = central_difference(f)
    assert g.squeeze().tolist() == [2.0, 4.0]  # (4-0)/2, (9-1)/2
    with pytest.raises(ValueError, match="H >= 3"):
        central_difference(torch.zeros(1, 2, 1))


def test_temporal_distillation_by_hand():
    s = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [2.0, 2.0]]])  # G^S at t=1: (1, 1)
    t = torch.tensor([[[0.0, 0.0], [0.0, 0.0], [0.0, 2.0]]])  # G^T at t=1: (0, 1)
    assert temporal_distillation(s, t).item() == pytest.approx(1.0)


def test_spatial_distillation_by_hand():
    # B = 1, H = 2, N = 2, D = 2. Frame 0 differs by (1, 1) at token 0 -> ||.||^2 = 2, mean
    # over N = 1; frame 1 differs by (0, 3) at token 1 -> 9 / 2 = 4.5. Mean over H: 2.75.
    s = torch.zeros(2, 2, 2)
    t = torch.zeros(2, 2, 2)
    s[0, 0] = torch.tensor([1.0, 1.0])
    t[1, 1] = torch.tensor([0.0, 3.0])
    assert spatial_distillation(s, t, history=2).item() == pytest.approx(2.75)


def _out_and_target(tmp_path, **loss):
    cfg = from_dict(tiny_dict(tmp_path, loss=loss))
    torch.manual_seed(0)
    m = MonoLift(cfg)
    h, s = cfg.model.history, cfg.model.image_size
    rgb = torch.randint(0, 256, (2, h, s, s, 3), dtype=torch.uint8)
    dep = torch.randint(0, 256, (2, h, s, s, 3), dtype=torch.uint8)
    return cfg, m, m(rgb, dep, torch.randn(2, 384)), torch.randn(2, 4)


def test_total_is_weighted_sum_of_parts(tmp_path):
    cfg, _, out, target = _out_and_target(tmp_path, lambda_spatial=0.5, lambda_temporal=2.0, lambda_action=0.25)
    loss, parts = monolift_loss(out, target, cfg.loss, cfg.model.history)
    assert set(parts) == {"actor_student", "actor_teacher", "spatial", "temporal", "action"}
    want = (
        parts["actor_student"]
        + parts["actor_teacher"]
        + 0.5 * parts["spatial"]
        + 2.0 * parts["temporal"]
        + 0.25 * parts["action"]
    )
    assert loss.item() == pytest.approx(want.item(), rel=1e-6)


def test_distillation_warm_up(tmp_path):
    # 2 steps off, then a ramp over 3 steps: factors 0, 0, 1/4, 2/4, 3/4, 1, 1.
    cfg, _, out, target = _out_and_target(tmp_path, lambda_spatial=0.5, distill_start=2, distill_ramp=3)
    assert [cfg.loss.distill_scale(s) for s in range(7)] == [0, 0, 0.25, 0.5, 0.75, 1, 1]
    assert cfg.loss.distill_scale(None) == 1
    for step, k in [(0, 0.0), (3, 0.5), (9, 1.0)]:
        loss, parts = monolift_loss(out, target, cfg.loss, cfg.model.history, step)
        want = (
            parts["actor_student"]
            + parts["actor_teacher"]
            + k * (0.5 * parts["spatial"] + parts["temporal"] + 0.1 * parts["action"])
        )
        assert loss.item() == pytest.approx(want.item(), rel=1e-6)


def test_branches_can_be_disabled(tmp_path):
    cfg, _, out, target = _out_and_target(tmp_path, spatial=False, action=False)
    _, parts = monolift_loss(out, target, cfg.loss, cfg.model.history)
    assert set(parts) == {"actor_student", "actor_teacher", "temporal"}


def _grad_of_fusion(tmp_path, detach: bool, term: str):
    cfg, m, out, target = _out_and_target(tmp_path, detach_teacher=detach)
    _, parts = monolift_loss(out, target, cfg.loss, cfg.model.history)
    parts[term].backward()
    fusion = [p.grad for p in m.fusion.parameters()]
    encoder = [p.grad for p in m.encoder.parameters()]
    return fusion, encoder


@pytest.mark.parametrize("term", ["spatial", "temporal", "action"])
def test_distillation_does_not_reach_the_teacher_when_detached(tmp_path, term):
    fusion, encoder = _grad_of_fusion(tmp_path, True, term)
    assert all(g is None for g in fusion)  # no gradient through the teacher path
    assert any(g is not None and g.abs().sum() > 0 for g in encoder)  # the student still learns


@pytest.mark.parametrize("term", ["spatial", "temporal", "action"])
def test_without_detach_gradient_reaches_the_teacher(tmp_path, term):
    fusion, _ = _grad_of_fusion(tmp_path, False, term)
    assert any(g is not None and g.abs().sum() > 0 for g in fusion)


def test_variant_terms(tmp_path):
    for variant, want in (("rgb-only", {"actor_student"}), ("rgbd", {"actor_teacher"})):
        cfg = from_dict(tiny_dict(tmp_path, loss={"variant": variant}))
        m = MonoLift(cfg)
        h, s = cfg.model.history, cfg.model.image_size
        x = torch.zeros(1, h, s, s, 3, dtype=torch.uint8)
        _, parts = monolift_loss(m(x, x, torch.zeros(1, 384)), torch.zeros(1, 4), cfg.loss, h)
        assert set(parts) == want


def test_spatial_distillation_frame_norm_by_hand():
    # F = 2 frames (B = 1, H = 2), N = 1, D = 1. Student over frames (1, 3): mean 2, std 1 ->
    # (-1, 1). Teacher (10, 0): mean 5, std 5 -> (1, -1). Per frame (±2)^2 = 4 -> 4 (up to
    # the 1e-5 in the variance).
    s = torch.tensor([[[1.0]], [[3.0]]])
    t = torch.tensor([[[10.0]], [[0.0]]])
    assert spatial_distillation(s, t, history=2, norm="frame").item() == pytest.approx(4.0, rel=1e-4)
    assert spatial_distillation(s, t, history=2).item() == pytest.approx((81 + 9) / 2)
    # Scale-free: multiplying the student by 0.1 leaves it unchanged, where Eq. 2 as written
    # rewards the shrink (the collapse the option exists for).
    assert spatial_distillation(s * 0.1, 4 * t, 2, "frame").item() == pytest.approx(4.0, rel=1e-3)
    # A collapsed (constant) student scores D per token against a varying teacher.
    assert spatial_distillation(torch.ones(2, 1, 1), t, 2, "frame").item() == pytest.approx(1.0, rel=1e-4)
    # So does a fixed spatial pattern, varying over the N tokens but the same in every frame
    # (the escape left open by statistics over all tokens of the batch).
    pattern = torch.tensor([[[1.0], [-1.0]]]).repeat(2, 1, 1)  # (F=2, N=2, D=1)
    teacher = torch.tensor([[[1.0], [2.0]], [[-1.0], [0.0]]])
    assert spatial_distillation(pattern, teacher, 2, "frame").item() == pytest.approx(1.0, rel=1e-4)
    with pytest.raises(ValueError, match="spatial norm"):
        spatial_distillation(s, t, 2, "layer")


def test_binned_cross_entropy_by_hand():
    from monolift_train.losses import binned_cross_entropy

    centres = torch.tensor([[-1.0, 0.0, 1.0]])  # A = 1, K = 3
    logits = torch.tensor([[[0.0, 0.0, math.log(2.0)]]])  # p = (1, 1, 2) / 4
    # target 0.8 -> nearest bin 2 (centre 1.0): -log(2/4) = ln 2; target -0.4 -> bin 1: ln 4
    got = binned_cross_entropy(logits.repeat(2, 1, 1), centres, torch.tensor([[0.8], [-0.4]]))
    assert got.item() == pytest.approx((math.log(2) + math.log(4)) / 2, rel=1e-6)
