"""The training speed options: each keeps the maths (checked against the plain path or a
float64 reference), and each bad setting fails or falls back as documented."""

import pytest
import torch
import torch.nn.functional as F

from monolift_train import checkpoint as ckpt_io
from monolift_train import train as train_mod
from monolift_train.config import ConfigError, from_dict
from monolift_train.fused import group_norm_relu_max_pool
from monolift_train.model import MonoLift
from monolift_train.train import TrainingError, resolve_precision, speed_options, train

from conftest import tiny_dict


def _reference(x, groups, w, b, eps):
    return F.max_pool2d(F.relu(F.group_norm(x, groups, w, b, eps)), 3, 2, 1)


@pytest.mark.parametrize("channels_last", [False, True])
@pytest.mark.parametrize("shape", [(3, 8, 11, 10), (2, 8, 12, 12)])
def test_fused_stem_matches_group_norm_relu_max_pool_in_float64(channels_last, shape):
    g = torch.Generator().manual_seed(1)
    x = torch.randn(*shape, generator=g, dtype=torch.float64) * 2 + 0.5
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    x.requires_grad_()
    # negative gammas on some channels: those pool the minimum of x (see fused.py)
    w = torch.tensor([1.0, -0.5, 2.0, -1.5, 0.3, 1.1, -0.01, 0.7], dtype=torch.float64, requires_grad=True)
    b = torch.randn(8, generator=g, dtype=torch.float64, requires_grad=True)
    y = group_norm_relu_max_pool(x, 4, w, b, 1e-5)
    y_ref = _reference(x, 4, w, b, 1e-5)
    assert y.shape == y_ref.shape
    torch.testing.assert_close(y, y_ref, rtol=0, atol=1e-12)
    dy = torch.randn(y.shape, generator=g, dtype=torch.float64)
    got = torch.autograd.grad(y, (x, w, b), dy)
    want = torch.autograd.grad(y_ref, (x, w, b), dy)
    for name, a, e in zip(("x", "weight", "bias"), got, want):
        torch.testing.assert_close(a, e, rtol=0, atol=1e-11, msg=name)


def test_fused_stem_in_bf16_stays_close_to_float32():
    g = torch.Generator().manual_seed(2)
    x = torch.randn(4, 16, 24, 24, generator=g)
    w, b = torch.rand(16, generator=g) + 0.5, torch.randn(16, generator=g)
    y = group_norm_relu_max_pool(x.bfloat16(), 8, w, b, 1e-5)
    assert y.dtype == torch.float32
    # bf16 keeps 8 bits of mantissa: the input rounding alone is ~0.4% of each value
    torch.testing.assert_close(y, _reference(x, 8, w, b, 1e-5), rtol=0.02, atol=0.02)


def _model(tmp_path, **train):
    cfg = from_dict(tiny_dict(tmp_path, train=train))
    torch.manual_seed(0)
    return cfg, speed_options(cfg, MonoLift(cfg)).train()


def _inputs(cfg, b=3):
    g = torch.Generator().manual_seed(3)
    s, h = cfg.model.image_size, cfg.model.history
    rgb = torch.randint(0, 256, (b, h, s, s, 3), generator=g, dtype=torch.uint8)
    heat = torch.randint(0, 256, (b, h, s, s, 3), generator=g, dtype=torch.uint8)
    return rgb, heat, torch.randn(b, 384, generator=g)


@pytest.mark.parametrize("option", ["fused_stem", "channels_last", "one_encoder_call"])
def test_each_layout_option_gives_the_plain_paths_outputs_and_gradients(tmp_path, option):
    plain = {"fused_stem": False, "channels_last": False, "one_encoder_call": False}
    cfg, ref = _model(tmp_path, **plain)
    _, opt = _model(tmp_path, **{**plain, option: True})
    assert getattr(opt.encoder, option, getattr(opt, option, None)) is True
    x = _inputs(cfg)
    out_ref, out = ref(*x), opt(*x)
    for path in ("student", "teacher"):
        for key in ("spa", "tem", "mean", "std"):
            torch.testing.assert_close(out[path][key], out_ref[path][key], rtol=1e-4, atol=1e-5)

    def loss(o):
        return sum(o[p][k].pow(2).mean() for p in o for k in ("spa", "mean", "std"))

    loss(out_ref).backward()
    loss(out).backward()
    for (name, p_ref), p in zip(ref.named_parameters(), opt.parameters()):
        torch.testing.assert_close(p.grad, p_ref.grad, rtol=1e-3, atol=1e-5, msg=name)


def test_training_options_do_not_change_the_export(tmp_path):
    # The fused stem is a training path only: in eval mode the plain modules run.
    cfg, m = _model(tmp_path, fused_stem=True)
    m.eval()
    x = _inputs(cfg)
    assert m.encoder.fused_stem
    torch.testing.assert_close(
        m.encoder(x[0]),
        m.encoder.proj(
            m.encoder.stages(
                m.encoder.stem(
                    x[0].reshape(-1, cfg.model.image_size, cfg.model.image_size, 3).permute(0, 3, 1, 2).float() / 127.5
                    - 1.0
                )
            )
        )
        .flatten(2)
        .transpose(1, 2),
    )


def test_bf16_without_support_falls_back_with_one_warning(tmp_path, capsys):
    cfg = from_dict(tiny_dict(tmp_path, train={"precision": "bf16"}))
    assert resolve_precision(cfg, torch.device("cpu"), supported=lambda d: False) == "fp32"
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no bf16 support; training in fp32" in err
    strict = cfg.replace(train={"precision_strict": True})
    with pytest.raises(TrainingError, match="precision_strict"):
        resolve_precision(strict, torch.device("cpu"), supported=lambda d: False)
    assert resolve_precision(cfg, torch.device("cpu"), supported=lambda d: True) == "bf16"


def test_unknown_precision_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="train.precision"):
        from_dict(tiny_dict(tmp_path, train={"precision": "fp16"}))


def test_bf16_training_keeps_fp32_master_weights_and_loss(tiny):
    cfg, tmp = tiny
    cfg = cfg.replace(train={"steps": 3, "precision": "bf16"})
    last = train(cfg)
    state = ckpt_io.load(last)
    assert all(v.dtype == torch.float32 for k, v in state["model"].items() if v.is_floating_point())
    m = speed_options(cfg, MonoLift(cfg))
    step = train_mod.Step(cfg, m, m, torch.optim.AdamW(m.parameters()), torch.device("cpu"), "bf16")
    rgb, heat, instr = _inputs(cfg)
    loss, parts, _ = step(rgb, heat, instr, torch.zeros(3, cfg.model.action_dim), 0)
    assert loss.dtype == torch.float32 and all(v.dtype == torch.float32 for v in parts.values())


def test_a_resume_with_another_precision_is_refused_naming_the_key(tiny):
    cfg, tmp = tiny
    a = cfg.replace(train={"steps": 2, "precision": "fp32"})
    train(a)
    b = a.replace(train={"steps": 4, "precision": "bf16"})
    with pytest.raises(ckpt_io.CheckpointError, match=r"train\.precision 'fp32' -> 'bf16'"):
        train(b, resume=True)
    train(b, resume=True, restart_if_changed=True)  # moved aside, trained from step 0
    assert ckpt_io.load(tmp / "run" / "last.pt")["step"] == 4


def test_a_compile_failure_trains_eagerly_to_the_same_weights(tiny, monkeypatch, capsys):
    cfg, tmp = tiny
    eager = cfg.replace(train={"steps": 4, "compile": False, "out_dir": str(tmp / "eager")})
    train(eager)

    def broken_compile(fn, *a, **k):
        def run(*args, **kwargs):
            raise RuntimeError("inductor: simulated C++ compiler failure")

        return run

    monkeypatch.setattr(torch, "compile", broken_compile)
    # grad_norms off: a logged step runs eagerly (its per-term backward needs the eager
    # graph), and this config logs every step
    comp = cfg.replace(train={"steps": 4, "compile": True, "grad_norms": False, "out_dir": str(tmp / "comp")})
    train(comp)
    err = capsys.readouterr().err
    assert err.count("compiled step failed") == 1 and "training eagerly from step 0" in err
    a, b = ckpt_io.load(tmp / "eager" / "last.pt"), ckpt_io.load(tmp / "comp" / "last.pt")
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k


def test_compiled_training_matches_eager_training(tiny, capsys):
    cfg, tmp = tiny
    runs = {}
    for compiled in (False, True):
        c = cfg.replace(
            train={
                "steps": 3,
                "compile": compiled,
                "precision": "fp32",
                "grad_norms": False,
                "out_dir": str(tmp / f"compile-{compiled}"),
            }
        )
        runs[compiled] = ckpt_io.load(train(c))["model"]
    assert "compiled step failed" not in capsys.readouterr().err  # it really ran compiled
    for k in runs[False]:
        if k.endswith(".k.bias"):
            # A key bias adds the same q.b to every logit of a query row: softmax cancels it,
            # so its gradient is rounding noise, and AdamW turns any noise into lr-sized steps.
            continue
        torch.testing.assert_close(runs[True][k], runs[False][k], rtol=1e-4, atol=1e-5, msg=k)
