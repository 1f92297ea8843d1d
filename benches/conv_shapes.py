"""The encoder's convolutions alone, at the shapes of one TriKD encoder call (96 frames: batch
32 x H 3) at 96x96: forward, and forward + backward (the input's gradient, except for the stem,
whose input is the frames, and the weight's), in fp32 and bf16, NCHW and channels-last, as
oneDNN runs them under torch. Medians of --repeats calls after two warm-up calls; the totals
are what one encoder call's convolutions cost (a TriKD step makes two: the RGB frames and the
heatmaps).

usage: .venv/bin/python benches/conv_shapes.py [--frames 96] [--size 96] [--repeats 7]
       [--threads 0] [--out results/conv-shapes]
"""

import argparse
import json
import statistics
import time
from pathlib import Path

import torch
import torch.nn.functional as F

# name, c_in, c_out, kernel, stride, input size as a fraction of the image (models/reduced.toml's encoder)
SHAPES = [
    ("stem 7x7/2", 3, 32, 7, 2, 1),
    ("stage 1 conv1", 32, 32, 3, 1, 4),
    ("stage 1 conv2", 32, 32, 3, 1, 4),
    ("stage 2 conv1 /2", 32, 64, 3, 2, 4),
    ("stage 2 conv2", 64, 64, 3, 1, 8),
    ("stage 2 shortcut 1x1/2", 32, 64, 1, 2, 4),
    ("stage 3 conv1 /2", 64, 128, 3, 2, 8),
    ("stage 3 conv2", 128, 128, 3, 1, 16),
    ("stage 3 shortcut 1x1/2", 64, 128, 1, 2, 8),
    ("projection 1x1", 128, 128, 1, 1, 16),
]
MODES = [("fp32", torch.float32, False), ("fp32 cl", torch.float32, True), ("bf16", torch.bfloat16, False)]
MODES += [("bf16 cl", torch.bfloat16, True)]


def median_ms(f, repeats):
    f()
    f()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(ts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=96)
    ap.add_argument("--size", type=int, default=96)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    rows, totals = [], {m: 0.0 for m, _, _ in MODES}
    for name, ci, co, k, s, frac in SHAPES:
        h = a.size // frac
        gflop = 2 * a.frames * (h // s) ** 2 * co * ci * k * k / 1e9
        row = {"conv": name, "input": [a.frames, ci, h, h], "gflop_forward": gflop}
        for mode, dtype, cl in MODES:
            fmt = torch.channels_last if cl else torch.contiguous_format
            torch.manual_seed(0)
            w = torch.randn(co, ci, k, k).contiguous(memory_format=fmt)
            x = torch.randn(a.frames, ci, h, h).to(dtype).contiguous(memory_format=fmt)
            x.requires_grad_(name != SHAPES[0][0])
            wq = w.to(dtype).requires_grad_()

            def fwd():
                with torch.no_grad():
                    F.conv2d(x, wq, None, s, k // 2)

            def fwd_bwd():
                y = F.conv2d(x, wq, None, s, k // 2)
                y.backward(torch.ones_like(y))

            f_ms, fb_ms = median_ms(fwd, a.repeats), median_ms(fwd_bwd, a.repeats)
            row[mode] = {"forward_ms": f_ms, "forward_backward_ms": fb_ms}
            totals[mode] += fb_ms
        rows.append(row)
        print(name, {m: round(row[m]["forward_backward_ms"], 1) for m, _, _ in MODES}, flush=True)
    lines = [
        f"Convolutions of one encoder call ({a.frames} frames, {a.size}x{a.size}), {torch.get_num_threads()} threads, "
        f"median of {a.repeats} (`benches/conv_shapes.py`): forward / forward + backward, ms.",
        "",
        "| convolution | GFLOP fwd | " + " | ".join(m for m, _, _ in MODES) + " |",
        "| --- | --- | " + " | ".join("---" for _ in MODES) + " |",
    ]
    for r in rows:
        cells = [f"{r[m]['forward_ms']:.1f} / {r[m]['forward_backward_ms']:.1f}" for m, _, _ in MODES]
        lines.append(f"| {r['conv']} | {r['gflop_forward']:.2f} | " + " | ".join(cells) + " |")
    lines.append("| all, forward + backward | | " + " | ".join(f"{totals[m]:.0f}" for m, _, _ in MODES) + " |")
    print("\n".join(lines))
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out + ".json").write_text(json.dumps({"rows": rows, "totals_ms": totals, "args": vars(a)}, indent=1))
        Path(a.out + ".md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
