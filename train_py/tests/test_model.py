import math

import pytest
import torch
from torch import nn

from monolift_train import config
from monolift_train.config import from_dict
from monolift_train.model import DualPathFusion, MonoLift, MultiHeadAttention, group_norm_edge, parameter_breakdown

from conftest import REPO, tiny_dict


def _inputs(cfg, b=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    m = cfg.model
    shape = (b, m.history, m.image_size, m.image_size, 3)
    rgb = torch.randint(0, 256, shape, generator=g, dtype=torch.uint8)
    dep = torch.randint(0, 256, shape, generator=g, dtype=torch.uint8)
    return rgb, dep, torch.randn(b, m.lang_dim, generator=g)


def test_shapes(tmp_path):
    cfg = from_dict(tiny_dict(tmp_path))
    m = MonoLift(cfg).eval()
    out = m(*_inputs(cfg))
    n, d, h = cfg.model.tokens_per_frame, cfg.model.d_model, cfg.model.history
    for path in ("student", "teacher"):
        assert out[path]["spa"].shape == (2 * h, n, d)
        assert out[path]["tem"].shape == (2, h, d)
        assert out[path]["mean"].shape == (2, 4)
        assert (out[path]["std"] > 0).all()


def test_mt15_deployed_student_is_8_5m():
    cfg = config.load(REPO / "models/metaworld-mt15.toml")
    parts = parameter_breakdown(MonoLift(cfg))
    assert 8.1e6 <= parts["deployed_student"] <= 8.9e6, parts
    # The breakdown adds up and the fusion attention is the only teacher-only module.
    listed = sum(v for k, v in parts.items() if k not in ("deployed_student", "teacher_only", "total"))
    assert listed == parts["deployed_student"]
    assert parts["total"] == parts["deployed_student"] + parts["teacher_only"]
    d = cfg.model.d_model
    assert parts["teacher_only"] == 4 * (d * d + d)


def test_no_two_parameters_start_equal(tmp_path):
    # Every module initialises its own weights (regression guard for deep-copied layers,
    # which the ONNX exporter would merge behind Identity nodes).
    cfg = from_dict(tiny_dict(tmp_path, model={"decoder_layers": 3}))
    m = MonoLift(cfg)
    mats = [p for n, p in m.named_parameters() if p.dim() >= 2]
    for i in range(len(mats)):
        for j in range(i + 1, len(mats)):
            if mats[i].shape == mats[j].shape:
                assert not torch.equal(mats[i], mats[j])


def test_student_ignores_depth_and_teacher_uses_it(tmp_path):
    cfg = from_dict(tiny_dict(tmp_path))
    m = MonoLift(cfg).eval()
    rgb, dep, instr = _inputs(cfg)
    a = m(rgb, dep, instr)
    b = m(rgb, 255 - dep, instr)
    assert torch.equal(a["student"]["mean"], b["student"]["mean"])
    assert not torch.allclose(a["teacher"]["mean"], b["teacher"]["mean"])


def test_decoder_is_causal_over_frames(tmp_path):
    cfg = from_dict(tiny_dict(tmp_path))
    m = MonoLift(cfg).eval()
    rgb, _, instr = _inputs(cfg)
    changed = rgb.clone()
    changed[:, -1] = 255 - changed[:, -1]  # only the newest frame differs
    t1 = m.student(rgb, instr)["tem"]
    t2 = m.student(changed, instr)["tem"]
    h = cfg.model.history
    assert torch.allclose(t1[:, : h - 1], t2[:, : h - 1], atol=1e-6)
    assert not torch.allclose(t1[:, -1], t2[:, -1])


def test_attention_matches_torch_multihead_attention():
    torch.manual_seed(0)
    d, heads = 16, 4
    ours = MultiHeadAttention(d, heads)
    ref = nn.MultiheadAttention(d, heads, batch_first=True)
    with torch.no_grad():
        ref.in_proj_weight.copy_(torch.cat([ours.q.weight, ours.k.weight, ours.v.weight]))
        ref.in_proj_bias.copy_(torch.cat([ours.q.bias, ours.k.bias, ours.v.bias]))
        ref.out_proj.weight.copy_(ours.out.weight)
        ref.out_proj.bias.copy_(ours.out.bias)
    x, mem = torch.randn(2, 5, d), torch.randn(2, 7, d)
    mask = torch.zeros(5, 7)
    mask[:, 4:] = -1e9
    want, _ = ref(x, mem, mem, attn_mask=mask)
    assert torch.allclose(ours(x, mem, mask), want, atol=1e-5)


def test_fusion_formula_by_hand():
    # With the out-projection zeroed and its bias set to c, MHSA outputs c at every token,
    # so F_spa^T = 1/2 (c + (F_rgb + F_dep) / 2) exactly.
    torch.manual_seed(0)
    fus = DualPathFusion(8, 2)
    c = torch.arange(8, dtype=torch.float32) / 10
    with torch.no_grad():
        fus.attn.out.weight.zero_()
        fus.attn.out.bias.copy_(c)
    f_rgb, f_dep = torch.randn(3, 4, 8), torch.randn(3, 4, 8)
    want = 0.5 * (c + 0.5 * (f_rgb + f_dep))
    assert torch.allclose(fus(f_rgb, f_dep), want, atol=1e-6)


def test_fusion_split_halves_mean():
    # General case against an explicit computation of concat -> MHSA -> halves -> mean.
    torch.manual_seed(1)
    fus = DualPathFusion(8, 2)
    f_rgb, f_dep = torch.randn(2, 3, 8), torch.randn(2, 3, 8)
    cat = torch.cat([f_rgb, f_dep], 1)
    attn = fus.attn(cat, cat)
    want = 0.5 * (0.5 * (attn[:, :3] + attn[:, 3:]) + 0.5 * (f_rgb + f_dep))
    assert torch.allclose(fus(f_rgb, f_dep), want, atol=1e-6)


def test_rgb_only_has_no_teacher(tmp_path):
    cfg = from_dict(tiny_dict(tmp_path, loss={"variant": "rgb-only"}))
    m = MonoLift(cfg)
    assert m.fusion is None and parameter_breakdown(m)["teacher_only"] == 0
    rgb, dep, instr = _inputs(cfg)
    assert set(m(rgb, None, instr)) == {"student"}


def test_discrete_head_by_hand(tmp_path):
    from monolift_train.model import DiscreteHead

    cfg = from_dict(
        tiny_dict(
            tmp_path,
            model={"head": "discrete", "action_bins": 3, "action_dim": 2, "head_layers": 1, "min_std": 1e-6},
            loss={"action": False},
        )
    )
    h = DiscreteHead(cfg.model)
    h.set_action_range([-1.0, 0.0], [1.0, 4.0])  # centres (-1, 0, 1) and (0, 2, 4)
    assert h.centres.tolist() == [[-1.0, 0.0, 1.0], [0.0, 2.0, 4.0]]
    lin = h.mlp[0]
    with torch.no_grad():  # logits independent of the input: dim 0 -> (0, ln 3, 0), dim 1 -> (5, 0, 0)
        lin.weight.zero_()
        lin.bias.copy_(torch.tensor([0.0, math.log(3.0), 0.0, 5.0, 0.0, 0.0]))
    mode, std, logits = h(torch.randn(2, cfg.model.d_model))
    assert logits.shape == (2, 2, 3)
    # dim 0: p = (1, 3, 1)/5, mode = centre 0 = 0.0; E = 0, var = (1 + 1)/5 = 0.4
    # dim 1: p = (e^5, 1, 1)/(e^5 + 2), mode = 0.0; E = 6/(e^5+2); var = Σ p (c - E)^2
    p1 = torch.tensor([math.exp(5), 1.0, 1.0]) / (math.exp(5) + 2)
    c1 = torch.tensor([0.0, 2.0, 4.0])
    e1 = (p1 * c1).sum()
    assert mode[0].tolist() == [0.0, 0.0]
    assert std[0, 0].item() == pytest.approx(math.sqrt(0.4), rel=1e-5)
    assert std[0, 1].item() == pytest.approx(((p1 * (c1 - e1) ** 2).sum()).sqrt().item(), rel=1e-4)


def test_discrete_head_refuses_the_action_kl(tmp_path):
    with pytest.raises(config.ConfigError, match="loss.action"):
        from_dict(tiny_dict(tmp_path, model={"head": "discrete"}))
    with pytest.raises(config.ConfigError, match="model.head"):
        from_dict(tiny_dict(tmp_path, model={"head": "bins"}))


def test_the_exported_group_norm_is_f_group_norm():
    # Offsets and scales far from a normalised input, a per-channel affine far from (1, 0):
    # the per-channel scale/shift form the export writes must still equal F.group_norm.
    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, 16, 5, 7, generator=g) * 4.0 + torch.linspace(-20, 30, 16).reshape(1, 16, 1, 1)
    w, b = torch.randn(16, generator=g) * 2, torch.randn(16, generator=g)
    want = torch.nn.functional.group_norm(x, 4, w, b, 1e-5)
    got = group_norm_edge(x, 4, w, b, 1e-5)
    assert (got - want).abs().max() < 2e-5
    # And it is not the ungrouped (per-channel) or unscaled form.
    assert (group_norm_edge(x, 16, w, b, 1e-5) - want).abs().max() > 0.1


def test_for_one_seed_every_variant_starts_from_the_same_shared_weights(tmp_path):
    from monolift_train.config import from_dict

    from conftest import tiny_dict

    models, after = {}, {}
    for v in ("rgb-only", "trikd", "rgbd"):
        torch.manual_seed(5)
        models[v] = MonoLift(from_dict(tiny_dict(tmp_path, loss={"variant": v})))
        after[v] = torch.rand(3)  # the global generator is left where RGB-only leaves it
    ref = dict(models["rgb-only"].named_parameters())
    for v in ("trikd", "rgbd"):
        named = dict(models[v].named_parameters())
        for k, p in ref.items():
            assert torch.equal(named[k], p), (v, k)
        assert torch.equal(after[v], after["rgb-only"]), v
    fusion = {k: p for k, p in models["trikd"].named_parameters() if k.startswith("fusion.")}
    assert fusion and all(torch.equal(p, dict(models["rgbd"].named_parameters())[k]) for k, p in fusion.items())
    # the state_dict keeps its order: encoder, fusion, decoder, head
    keys = [k.split(".")[0] for k in models["trikd"].state_dict()]
    assert list(dict.fromkeys(keys)) == ["encoder", "fusion", "decoder", "head"]
