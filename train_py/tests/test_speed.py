"""The training speed options: each keeps the maths (checked against the plain path or a
float64 reference), and each bad setting fails or falls back as documented."""

import pytest
import torch
import torch.nn.functional as F

from monolift_train import checkpoint as ckpt_io
from monolift_train import norm_kernel
from monolift_train import train as train_mod
from monolift_train.config import ConfigError, from_dict
from monolift_train.fused import group_norm_relu_max_pool
from monolift_train.model import BasicBlock, MonoLift
from monolift_train.train import TrainingError, resolve_precision, speed_options, train

from conftest import tiny_dict


def _reference(x, groups, w, b, eps):
    return F.max_pool2d(F.relu(F.group_norm(x, groups, w, b, eps)), 3, 2, 1)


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


def _assert_same_outputs_and_gradients(ref, opt, x):
    """Both paths' outputs, and every parameter's gradient of one loss over them, agree."""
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


@pytest.mark.parametrize("option", ["fused_stem", "channels_last", "one_encoder_call"])
def test_each_layout_option_gives_the_plain_paths_outputs_and_gradients(tmp_path, option):
    plain = {"fused_stem": False, "channels_last": False, "one_encoder_call": False, "fused_norm": False}
    cfg, ref = _model(tmp_path, **plain)
    _, opt = _model(tmp_path, **{**plain, option: True})
    assert getattr(opt.encoder, option, getattr(opt, option, None)) is True
    x = _inputs(cfg)
    _assert_same_outputs_and_gradients(ref, opt, x)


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


# --- train.fused_norm: the C++ GroupNorm kernels (norm_kernel.py) ---


def _gn_reference(x, groups, w, b, eps, relu, skip):
    y = F.group_norm(x, groups, w, b, eps)
    if skip is not None:
        y = y + skip
    return F.relu(y) if relu else y


def _laid_out(x, layout):
    return x.contiguous(memory_format=torch.channels_last if layout == "nhwc" else torch.contiguous_format)


def _is_laid_out(y, layout):
    return y.is_contiguous(memory_format=torch.channels_last) if layout == "nhwc" else y.is_contiguous()


@pytest.mark.parametrize("layout", ["nchw", "nhwc"])
@pytest.mark.parametrize("relu,with_skip", [(False, False), (True, False), (True, True)])
@pytest.mark.parametrize("shape", [(3, 8, 5, 7), (2, 16, 6, 6)])
def test_group_norm_kernel_matches_torch_in_float64(relu, with_skip, shape, layout):
    # NCHW maps take one task per (sample, group), channels-last ones one per sample; a
    # channels-last x keeps its layout (the skip, given NCHW here, is laid out as x)
    assert norm_kernel.available(), norm_kernel._why
    g = torch.Generator().manual_seed(4)
    x = _laid_out(torch.randn(*shape, generator=g, dtype=torch.float64) * 2 + 0.5, layout).requires_grad_()
    w = torch.randn(shape[1], generator=g, dtype=torch.float64, requires_grad=True)
    b = torch.randn(shape[1], generator=g, dtype=torch.float64, requires_grad=True)
    skip = torch.randn(*shape, generator=g, dtype=torch.float64, requires_grad=True) if with_skip else None
    y = norm_kernel.group_norm_act(x, 4, w, b, 1e-5, relu=relu, skip=skip)
    y_ref = _gn_reference(x, 4, w, b, 1e-5, relu, skip)
    assert y.dtype == torch.float64 and _is_laid_out(y, layout)
    if relu:  # the ReLU really cuts: both signs occur
        assert 0.2 < (y_ref > 0).double().mean() < 0.8
    torch.testing.assert_close(y, y_ref, rtol=0, atol=1e-12)
    inputs = (x, w, b) + ((skip,) if with_skip else ())
    dy = torch.randn(y.shape, generator=g, dtype=torch.float64)
    for name, a, e in zip(
        ("x", "weight", "bias", "skip"), torch.autograd.grad(y, inputs, dy), torch.autograd.grad(y_ref, inputs, dy)
    ):
        torch.testing.assert_close(a, e, rtol=0, atol=1e-11, msg=name)
    assert torch.autograd.gradcheck(
        lambda *t: norm_kernel.group_norm_act(t[0], 4, t[1], t[2], 1e-5, relu=relu, skip=t[3] if with_skip else None),
        inputs,
    )


@pytest.mark.parametrize("layout", ["nchw", "nhwc"])
def test_group_norm_kernel_on_bf16_maps_is_the_autocast_path(layout):
    # Under autocast the plain path casts the bf16 convolution output to fp32 for torch's
    # GroupNorm and the relu output back to bf16 for the next convolution; the kernel reads and
    # writes bf16 and computes in fp32: the same values up to the fp32 sums' order.
    g = torch.Generator().manual_seed(5)
    x = _laid_out(torch.randn(4, 32, 12, 12, generator=g).bfloat16(), layout).requires_grad_()
    w, b = (torch.rand(32, generator=g) + 0.5).requires_grad_(), torch.randn(32, generator=g).requires_grad_()
    y = norm_kernel.group_norm_act(x, 8, w, b, 1e-5, relu=True, out_dtype=torch.bfloat16)
    xf = x.detach().float().requires_grad_()
    y_ref = F.relu(F.group_norm(xf, 8, w, b, 1e-5))
    assert y.dtype == torch.bfloat16 and _is_laid_out(y, layout)
    # one bf16 ulp at most (the fp32 value rounds the same way unless it sits on a tie)
    torch.testing.assert_close(y.float(), y_ref.bfloat16().float(), rtol=2**-7, atol=1e-6)
    assert (y.float() == y_ref.bfloat16().float()).float().mean() > 0.99
    dy = torch.randn(y.shape, generator=g).bfloat16()
    got = torch.autograd.grad(y, (x, w, b), dy)
    want = torch.autograd.grad(y_ref, (xf, w, b), dy.float())
    assert got[0].dtype == torch.bfloat16 and _is_laid_out(got[0], layout)
    torch.testing.assert_close(got[0].float(), want[0].bfloat16().float(), rtol=2**-7, atol=1e-3)
    for a, e in zip(got[1:], want[1:]):
        torch.testing.assert_close(a, e, rtol=1e-5, atol=1e-5)
    # with a residual the output is fp32 (the residual stream), as autocast's fp32 GroupNorm gives it
    skip = torch.randn(4, 32, 12, 12, generator=g)
    out = norm_kernel.group_norm_act(x, 8, w, b, 1e-5, relu=True, skip=skip)
    assert out.dtype == torch.float32 and _is_laid_out(out, layout)
    torch.testing.assert_close(out, F.relu(F.group_norm(xf, 8, w, b, 1e-5) + skip), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("layout", ["nchw", "nhwc"])
def test_group_norm_kernel_is_the_same_on_one_and_two_threads(layout):
    # one task per (sample, group) or per sample, each summed in a fixed order: the thread
    # count changes nothing
    g = torch.Generator().manual_seed(6)
    x = _laid_out(torch.randn(8, 16, 9, 9, generator=g), layout).requires_grad_()
    w, b = torch.randn(16, generator=g, requires_grad=True), torch.randn(16, generator=g, requires_grad=True)
    dy = torch.randn(8, 16, 9, 9, generator=g)
    before = torch.get_num_threads()
    outs = []
    try:
        for t in (1, 2):
            torch.set_num_threads(t)
            y = norm_kernel.group_norm_act(x, 4, w, b, 1e-5, relu=True)
            s = norm_kernel.stem_group_norm_relu_max_pool(x, 4, w, b, 1e-5)
            outs.append(
                (y, *torch.autograd.grad(y, (x, w, b), dy), s, *torch.autograd.grad(s, (x, w, b), dy[..., ::2, ::2]))
            )
    finally:
        torch.set_num_threads(before)
    for a, e in zip(*outs):
        assert torch.equal(a, e)


def test_group_norm_kernel_refuses_bad_input():
    x = torch.randn(2, 6, 4, 4)
    with pytest.raises(RuntimeError, match="must divide into 4 groups"):
        norm_kernel.group_norm_act(x, 4, torch.ones(6), torch.zeros(6), 1e-5, relu=True)
    with pytest.raises(RuntimeError, match=r"must be \[N, C, H, W\]"):
        norm_kernel.group_norm_act(torch.randn(2, 8, 4), 4, torch.ones(8), torch.zeros(8), 1e-5, relu=True)
    with pytest.raises(RuntimeError, match="is not built"):
        norm_kernel.group_norm_act(
            torch.randn(2, 8, 4, 4), 4, torch.ones(8), torch.zeros(8), 1e-5, relu=True, out_dtype=torch.bfloat16
        )


@pytest.mark.parametrize("fused_stem,channels_last", [(False, False), (True, False), (True, True)])
def test_fused_norm_gives_the_plain_paths_outputs_and_gradients(tmp_path, fused_stem, channels_last):
    plain = {"fused_stem": False, "channels_last": False, "one_encoder_call": False, "fused_norm": False}
    cfg, ref = _model(tmp_path, **plain)
    _, opt = _model(tmp_path, **{**plain, "fused_norm": True, "fused_stem": fused_stem, "channels_last": channels_last})
    blocks = [m for m in opt.modules() if isinstance(m, BasicBlock)]
    assert blocks and all(b.fused_norm for b in blocks)
    assert opt.encoder.stem_kernel and opt.encoder.fused_stem == fused_stem
    # the tiny model has a block with a projected shortcut (8 -> 16 channels, stride 2)
    assert any(b.shortcut is not None for b in blocks)
    x = _inputs(cfg)
    # The frames arrive NHWC, so the stem convolution writes channels-last maps; the kernels
    # keep that layout, so every convolution of the encoder reads and writes channels-last
    # (no transposing copies), with or without train.channels_last.
    layouts = []
    convs = [m for m in opt.encoder.modules() if isinstance(m, torch.nn.Conv2d)]
    hooks = [
        c.register_forward_hook(
            lambda m, i, o: layouts.append(
                i[0].is_contiguous(memory_format=torch.channels_last)
                and o.is_contiguous(memory_format=torch.channels_last)
            )
        )
        for c in convs
    ]
    _assert_same_outputs_and_gradients(ref, opt, x)
    for h in hooks:
        h.remove()
    assert len(layouts) >= 2 * len(convs) and all(layouts)
    # evaluation and export run the plain modules
    opt.eval()
    ref.eval()
    torch.testing.assert_close(opt(*x)["student"]["mean"], ref(*x)["student"]["mean"], rtol=0, atol=0)


def test_fused_norm_without_the_kernel_warns_once_and_trains_plain(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(norm_kernel, "_ext", None)
    monkeypatch.setattr(norm_kernel, "_why", "RuntimeError: no C++ compiler (test)")
    monkeypatch.setattr(norm_kernel.available, "_warned", False, raising=False)
    _, m1 = _model(tmp_path, fused_norm=True)
    _, m2 = _model(tmp_path, fused_norm=True)
    assert not any(getattr(b, "fused_norm", False) for m in (m1, m2) for b in m.modules() if isinstance(b, BasicBlock))
    err = capsys.readouterr().err
    assert err.count("the C++ GroupNorm kernel is unavailable (RuntimeError: no C++ compiler (test))") == 1


@pytest.mark.parametrize("op", ["torch-ops", "kernel"])
@pytest.mark.parametrize("channels_last", [False, True])
@pytest.mark.parametrize("shape", [(3, 8, 11, 10), (2, 8, 12, 12), (2, 8, 7, 9), (1, 8, 1, 1), (2, 8, 2, 3)])
def test_fused_stem_matches_group_norm_relu_max_pool_in_float64(op, channels_last, shape):
    # fused.py's torch-ops op and the C++ kernel (train.fused_norm); even and odd sizes (the
    # kernel's even-width rows take one flattened loop), a 1x1 map, negative gammas (the
    # torch-ops op pools the minimum of x for those, see fused.py)
    fn = group_norm_relu_max_pool if op == "torch-ops" else norm_kernel.stem_group_norm_relu_max_pool
    g = torch.Generator().manual_seed(1)
    x = torch.randn(*shape, generator=g, dtype=torch.float64) * 2 + 0.5
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    x.requires_grad_()
    w = torch.tensor([1.0, -0.5, 2.0, -1.5, 0.3, 1.1, -0.01, 0.7], dtype=torch.float64, requires_grad=True)
    b = torch.randn(8, generator=g, dtype=torch.float64, requires_grad=True)
    y = fn(x, 4, w, b, 1e-5)
    y_ref = _reference(x, 4, w, b, 1e-5)
    assert y.shape == y_ref.shape and y.dtype == torch.float64
    if op == "kernel":  # channels-last maps keep their layout (a 1x1 map is both)
        assert _is_laid_out(y, "nhwc" if channels_last else "nchw")
    torch.testing.assert_close(y, y_ref, rtol=0, atol=1e-12)
    dy = torch.randn(y.shape, generator=g, dtype=torch.float64)
    got = torch.autograd.grad(y, (x, w, b), dy)
    want = torch.autograd.grad(y_ref, (x, w, b), dy)
    for name, a, e in zip(("x", "weight", "bias"), got, want):
        torch.testing.assert_close(a, e, rtol=0, atol=1e-11, msg=name)
    # the gradients are checked against autograd's above; fast mode (one random projection of
    # the Jacobian) keeps fused.py's scatter-based op from taking ~10 s a shape
    assert torch.autograd.gradcheck(lambda *t: fn(t[0], 4, t[1], t[2], 1e-5), (x, w, b), fast_mode=True)


@pytest.mark.parametrize("layout", ["nchw", "nhwc"])
def test_stem_kernel_breaks_ties_as_max_pool_does(layout):
    # equal values in a window: the gradient goes to the first in row-major order, as torch's
    x = torch.zeros(1, 2, 4, 4, dtype=torch.float64)
    x[0, :, :2, :2] = torch.tensor([[3.0, 3.0], [3.0, 1.0]])
    x[0, :, 2:, 2:] = torch.tensor([[-2.0, 5.0], [5.0, 5.0]])
    x = _laid_out(x, layout).requires_grad_()
    w = torch.ones(2, dtype=torch.float64, requires_grad=True)
    b = torch.zeros(2, dtype=torch.float64, requires_grad=True)
    y = norm_kernel.stem_group_norm_relu_max_pool(x, 1, w, b, 1e-5)
    y_ref = _reference(x, 1, w, b, 1e-5)
    dy = torch.rand(y.shape, dtype=torch.float64)
    (gx,) = torch.autograd.grad(y, (x,), dy)
    (gx_ref,) = torch.autograd.grad(y_ref, (x,), dy)
    torch.testing.assert_close(gx, gx_ref, rtol=0, atol=1e-12)


@pytest.mark.parametrize("layout", ["nchw", "nhwc"])
def test_stem_kernel_on_bf16_maps_stays_close_to_float32(layout):
    g = torch.Generator().manual_seed(8)
    x = _laid_out(torch.randn(4, 16, 24, 24, generator=g), layout)
    w, b = torch.rand(16, generator=g) + 0.5, torch.randn(16, generator=g)
    y = norm_kernel.stem_group_norm_relu_max_pool(x.bfloat16(), 8, w, b, 1e-5)
    assert y.dtype == torch.float32 and _is_laid_out(y, layout)
    # as the torch-ops version: the bf16 input rounding alone is ~0.4% of each value
    torch.testing.assert_close(y, _reference(x, 8, w, b, 1e-5), rtol=0.02, atol=0.02)
    # and exactly the plain ops on the same bf16 values in fp32, but for the sums' order
    torch.testing.assert_close(y, _reference(x.bfloat16().float(), 8, w, b, 1e-5), rtol=1e-5, atol=1e-5)
