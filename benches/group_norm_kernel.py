"""The encoder stages' GroupNorms, torch's modules against our C++ kernels
(`monolift_train/norm_kernel.py`, `train.fused_norm`), forward + backward through autograd
as training runs them, at the shapes of a TriKD encoder call at 96x96 (batch 32 x H 3 = 96
frames; stages 32 x 24², 64 x 12², 128 x 6²), for float32 and bfloat16 maps.

Three ops per shape: `relu(GN(x))` (norm1 of a block), `relu(GN(x) + skip)` (norm2 and the
residual) and `GN(x)` (the projected shortcut); and the stem's `max_pool2d(relu(GN(x)), 3, 2, 1)`
on 32 x 48², where "plain" is `fused.py`'s torch-ops op (`train.fused_stem` without the kernel,
on a bf16 map after autocast's cast to fp32, as the encoder runs it). Plain is what `BasicBlock.forward` runs under
autocast: a bf16 map is cast to fp32 for torch's GroupNorm (autocast's fp32 list) and the
norm1 output cast back to bf16 for the next convolution. Repeats alternate plain and
kernel in one process; the table gives medians and kernel / plain. Each in both layouts: NCHW
maps, and channels-last (NHWC) maps, the layout the encoder's convolutions write (the frames
arrive so), where the kernels take one task per sample and keep the layout.

usage: PYTHONPATH=train_py .venv/bin/python benches/group_norm_kernel.py [--threads 1,2]
       [--layouts nchw,nhwc] [--repeats 7] [--iters 5] [--out results/group-norm-kernel]
"""

import argparse
import json
import statistics
import time
from pathlib import Path

import torch
import torch.nn.functional as F

from monolift_train import norm_kernel
from monolift_train.fused import group_norm_relu_max_pool

SHAPES = [(96, 32, 24, 24), (96, 64, 12, 12), (96, 128, 6, 6)]
STEM = (96, 32, 48, 48)
GROUPS, EPS = 8, 1e-5


def plain(op, x, w, b, skip):
    if op == "stem":
        return group_norm_relu_max_pool(x.float(), GROUPS, w, b, EPS)
    y = F.group_norm(x.float(), GROUPS, w, b, EPS)  # autocast: fp32 GroupNorm on a cast copy
    if op == "relu":
        return F.relu(y).to(x.dtype)  # the cast before the next (bf16) convolution
    if op == "relu+skip":
        return F.relu(y + skip)
    return y


def kernel(op, x, w, b, skip):
    if op == "stem":
        return norm_kernel.stem_group_norm_relu_max_pool(x, GROUPS, w, b, EPS)
    if op == "relu":
        return norm_kernel.group_norm_act(x, GROUPS, w, b, EPS, relu=True, out_dtype=x.dtype)
    if op == "relu+skip":
        return norm_kernel.group_norm_act(x, GROUPS, w, b, EPS, relu=True, skip=skip)
    return norm_kernel.group_norm_act(x, GROUPS, w, b, EPS, relu=False)


def timed(fn, op, x, w, b, skip, g, iters):
    t0 = time.perf_counter()
    for _ in range(iters):
        y = fn(op, x, w, b, skip)
        y.backward(g)
    return (time.perf_counter() - t0) / iters * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--layouts", default="nchw,nhwc")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if not norm_kernel.available():
        raise SystemExit("group_norm_kernel: the C++ kernel did not build (see the warning)")
    rows = []
    for threads in [int(t) for t in args.threads.split(",")]:
        torch.set_num_threads(threads)
        for layout, dtype in [(lay, d) for lay in args.layouts.split(",") for d in (torch.float32, torch.bfloat16)]:
            fmt = {"nchw": torch.contiguous_format, "nhwc": torch.channels_last}[layout]
            for shape, op in [(s, op) for s in SHAPES for op in ("relu", "relu+skip", "gn")] + [(STEM, "stem")]:
                torch.manual_seed(0)
                x = torch.randn(shape).to(dtype).contiguous(memory_format=fmt).requires_grad_()
                # the stem's gammas as training has them (init 1, positive): fused.py's torch-ops op
                # takes a slower path for negative ones
                w = (torch.rand(shape[1]) + 0.5 if op == "stem" else torch.randn(shape[1])).requires_grad_()
                b = torch.randn(shape[1]).requires_grad_()
                skip = torch.randn(shape).contiguous(memory_format=fmt).requires_grad_() if op == "relu+skip" else None
                out_dtype = dtype if op == "relu" else torch.float32
                out_shape = (shape[0], shape[1], shape[2] // 2, shape[3] // 2) if op == "stem" else shape
                g = torch.randn(out_shape).to(out_dtype).contiguous(memory_format=fmt)
                times = {"plain": [], "kernel": []}
                for rep in range(args.repeats):
                    order = ("plain", "kernel") if rep % 2 == 0 else ("kernel", "plain")
                    for name in order:
                        fn = plain if name == "plain" else kernel
                        times[name].append(timed(fn, op, x, w, b, skip, g, args.iters))
                p, k = statistics.median(times["plain"]), statistics.median(times["kernel"])
                rows.append(
                    {
                        "threads": threads,
                        "layout": layout,
                        "dtype": str(dtype).removeprefix("torch."),
                        "shape": list(shape),
                        "op": op,
                        "plain_ms": p,
                        "kernel_ms": k,
                    }
                )
                print(
                    f"{threads}t {layout} {dtype} {shape} {op}: plain {p:.2f} ms, kernel {k:.2f} ms, {k / p:.2f}x",
                    flush=True,
                )
    lines = [
        "# GroupNorm: torch's modules against the C++ kernels (`train.fused_norm`)",
        "",
        f"Forward + backward through autograd, medians of {args.repeats} alternated repeats x {args.iters}; "
        "plain as under autocast (bf16 maps cast to fp32 and the relu output back); for the stem, plain is "
        "`fused.py`'s torch-ops op.",
        "",
        "| threads | layout | map dtype | shape | op | plain ms | kernel ms | kernel / plain |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        lines.append(
            f"| {r['threads']} | {r['layout']} | {r['dtype']} | {'x'.join(map(str, r['shape']))} | {r['op']} | "
            f"{r['plain_ms']:.2f} | {r['kernel_ms']:.2f} | {r['kernel_ms'] / r['plain_ms']:.2f} |"
        )
    print("\n".join(lines))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out + ".json").write_text(json.dumps({"rows": rows, "args": vars(args)}, indent=1))
        Path(args.out + ".md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
