"""Training-only GroupNorm kernels in C++ (``csrc/group_norm.cpp``): the encoder stages'
``relu(GroupNorm(x))``, ``relu(GroupNorm(x) + skip)`` and ``GroupNorm(x)``, and the stem's
``max_pool2d(relu(GroupNorm(x)), 3, 2, 1)``, as one autograd op each, forward and backward,
on the CPU.

Why: in a TriKD step at 96x96 torch's GroupNorm forward and backward were ~25% of the time
and the casts around it under bf16 autocast another 6-9% (README, "Training speed"). Torch
reads and writes the whole map for the GroupNorm, again for the ReLU (and the add), and
under autocast casts the bf16 convolution output to fp32 first. Here one task per
(sample, group) owns a contiguous run of c/G*h*w values, small enough to stay in L1/L2, so
forward reads x once from memory and writes y once; backward reads x and dy and writes dx
(and the residual's gradient). bf16 inputs are read as bf16; sums are in fp32 (fp64 for
fp64 maps).

Layout: the uint8 HWC frames become channels-last-strided float maps, so the stem
convolution writes channels-last (NHWC) maps, and so does every convolution fed one. The
kernels keep the layout they are given (NHWC maps: one task per sample, every inner loop
over one pixel's contiguous channels), so the whole encoder runs channels-last without a
transposing copy; an NCHW-only kernel cost two copies of the stem's map per encoder call and
put the stages' convolutions on oneDNN's slower NCHW path (README, "Training speed"). What it must not do: change a parameter, a state_dict key or the exported
graph. Export, inference and evaluation use the plain modules (``model.BasicBlock`` takes
this path only while training with ``train.fused_norm``).

The extension is compiled on first use with torch's C++ extension loader (needs a C++
compiler and the ``ninja`` package; ~1 min once, cached under ``TORCH_EXTENSIONS_DIR``,
default ``~/.cache/torch_extensions``, by a name that carries the CPU's flags, since it is
built with ``-march=native``). If it cannot be built, :func:`available` says why, once, and
training uses the plain modules.

The stem (with ``train.fused_stem``): the pool is separable (a first maximum along the rows,
then down the columns: torch's choice among ties, the first in row-major window order), taken
over z = a*x + b per channel, so negative gammas need no special case (``fused.py``'s
torch-ops version, the fallback, pools the minimum for those); backward puts dz at the kept
positions of the maxima and reads x once more. Its output is fp32, as autocast's GroupNorm.

Output dtypes, as the plain path under autocast would give them: ``relu(GroupNorm(x))``
feeds only the next convolution, so a bf16 x gives a bf16 y (what autocast's cast before
that convolution makes of the fp32 value); a GroupNorm whose output joins the residual
stream returns fp32 (fp64 for fp64 x), as autocast's fp32 GroupNorm does.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
from pathlib import Path

import torch

SOURCE = Path(__file__).with_name("csrc") / "group_norm.cpp"
_ext = None
_why: str | None = None


def _cpu_tag() -> str:
    """A short hash of this CPU's model and flags: a -march=native build is only for it."""
    text = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("model name", "flags")):
                text += line
                if line.startswith("flags"):
                    break
    except OSError:
        text = os.uname().machine
    return hashlib.sha256(text.encode()).hexdigest()[:10]


def _load():
    global _ext, _why
    if _ext is not None or _why is not None:
        return _ext
    try:
        from torch.utils import cpp_extension

        if shutil.which("ninja") is None:  # the PyPI package's binary, when its bin/ is not on PATH
            import ninja

            os.environ["PATH"] = ninja.BIN_DIR + os.pathsep + os.environ.get("PATH", "")
        src_hash = hashlib.sha256(SOURCE.read_bytes()).hexdigest()[:10]
        _ext = cpp_extension.load(
            name=f"monolift_group_norm_{src_hash}_{_cpu_tag()}",
            sources=[str(SOURCE)],
            # -fopenmp: at::parallel_for is OpenMP in torch's CPU builds, inlined from its
            # headers; without it the kernel runs on one thread.
            extra_cflags=["-O3", "-march=native", "-fopenmp", "-ffp-contract=off"],
            extra_ldflags=["-fopenmp"],
            verbose=False,
        )
    except Exception as e:  # no compiler, no ninja, a build error
        _why = f"{type(e).__name__}: {str(e).strip().splitlines()[-1] if str(e).strip() else ''}"
        _ext = None
    return _ext


def available(warn: bool = True) -> bool:
    """Whether the kernels are built (building them on the first call); with ``warn``, says
    once on stderr why not."""
    ok = _load() is not None
    if not ok and warn and not getattr(available, "_warned", False):
        print(
            f"warning: train.fused_norm: the C++ GroupNorm kernel is unavailable ({_why}); plain GroupNorm",
            file=sys.stderr,
        )
        available._warned = True
    return ok


def _acc_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float64 if dtype == torch.float64 else torch.float32


def _layout(x: torch.Tensor) -> torch.memory_format:
    """The layout the kernels keep for x: channels-last (NHWC) if x is laid out so (and not
    also NCHW-contiguous, as a 1-channel or 1x1 map is), else NCHW."""
    if not x.is_contiguous() and x.is_contiguous(memory_format=torch.channels_last):
        return torch.channels_last
    return torch.contiguous_format


class _GroupNormAct(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, weight, bias, skip, groups: int, eps: float, relu: bool, out_dtype: torch.dtype):
        ext = _load()
        y, mean, rstd = ext.forward(x, weight, bias, skip, groups, eps, relu, out_dtype)
        keep_out = relu and skip is not None
        ctx.save_for_backward(x, weight, bias, mean, rstd, y if keep_out else None)
        ctx.groups, ctx.relu, ctx.has_skip = groups, relu, skip is not None
        return y

    @staticmethod
    def backward(ctx, dy):
        x, weight, bias, mean, rstd, out = ctx.saved_tensors
        dx, dw, db, dskip = _load().backward(
            dy, x, weight, bias, mean, rstd, out, ctx.groups, ctx.relu, ctx.has_skip and ctx.needs_input_grad[3]
        )
        return dx, dw.to(weight.dtype), db.to(bias.dtype), (dskip if ctx.has_skip else None), None, None, None, None


def group_norm_act(
    x: torch.Tensor,
    groups: int,
    weight: torch.Tensor,
    bias: torch.Tensor,
    eps: float,
    *,
    relu: bool,
    skip: torch.Tensor | None = None,
    out_dtype: torch.dtype | None = None,
) -> torch.Tensor:
    """``relu?(group_norm(x) (+ skip))`` through the C++ kernel; x [n, c, h, w] (fp32, fp64
    or bf16), NCHW or channels-last, weight and bias [c]; y in x's layout (made contiguous
    in it). ``out_dtype`` defaults to fp32 (fp64 for fp64 x); bf16 only for bf16 x without
    a skip. A skip is cast to the output dtype and x's layout."""
    out = out_dtype or _acc_dtype(x.dtype)
    layout = _layout(x)
    x = x.contiguous(memory_format=layout)
    if skip is not None:
        skip = skip.to(out).contiguous(memory_format=layout)
    return _GroupNormAct.apply(x, weight, bias, skip, groups, eps, relu, out)


class _StemGroupNormReluMaxPool(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, weight, bias, groups: int, eps: float):
        y, pos, mean, rstd = _load().stem_forward(x, weight, bias, groups, eps)
        ctx.save_for_backward(x, pos, weight, bias, mean, rstd)
        ctx.groups = groups
        return y

    @staticmethod
    def backward(ctx, dy):
        x, pos, weight, bias, mean, rstd = ctx.saved_tensors
        dx, dw, db = _load().stem_backward(dy, x, pos, weight, bias, mean, rstd, ctx.groups)
        return dx, dw.to(weight.dtype), db.to(bias.dtype), None, None


def stem_group_norm_relu_max_pool(
    x: torch.Tensor, groups: int, weight: torch.Tensor, bias: torch.Tensor, eps: float
) -> torch.Tensor:
    """``max_pool2d(relu(group_norm(x)), 3, 2, 1)`` through the C++ kernel; x [n, c, h, w]
    (fp32, fp64 or bf16), NCHW or channels-last, weight and bias [c]. Returns fp32 (fp64 for
    fp64 x), as autocast's fp32 GroupNorm would (``fused.group_norm_relu_max_pool``'s
    contract), in x's layout."""
    return _StemGroupNormReluMaxPool.apply(x.contiguous(memory_format=_layout(x)), weight, bias, groups, eps)
