"""The training GroupNorm kernels' layout, A/B in one process: a TriKD step with the defaults
when the kernels keep the channels-last maps the convolutions write (today's code) against
the same step with the kernels forced onto NCHW maps (a copy of every map into NCHW before each
kernel, and NCHW convolutions after it: the kernels before channels-last support), beside
`today` (fp32, every speed option off) and the defaults + `train.channels_last`.

Every configuration keeps its own model and optimiser; repeats alternate the order of the
configurations (this host drifts 1.3-1.9x between hours and ±30% between runs), and the table
gives medians, each configuration's ratio to `today`, and the median of the per-repeat ratios
of the NCHW-forced step to the layout-keeping one (the two run next to each other in every
repeat).

usage: PYTHONPATH=train_py .venv/bin/python benches/norm_kernel_layout.py [--size 96]
       [--repeats 9] [--steps 3] [--out results/norm-kernel-layout]
"""

import argparse
import json
import statistics
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

import train_throughput as tt  # noqa: E402

from monolift_train import config as config_mod  # noqa: E402
from monolift_train import norm_kernel  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="models/reduced.toml")
    ap.add_argument("--size", type=int, default=96)
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    if not norm_kernel.available():
        raise SystemExit("norm_kernel_layout: the C++ kernel did not build (see the warning)")
    base = config_mod.load(a.config)
    defaults = {k: getattr(base.train, k) for k in tt.TODAY} | {"compile": False}
    keep = norm_kernel._layout

    def nchw(x):
        return torch.contiguous_format

    confs = {
        "today": (dict(tt.TODAY), keep),
        "defaults, kernels forced to NCHW": (dict(defaults), nchw),
        "defaults (kernels keep the layout)": (dict(defaults), keep),
        "defaults + channels_last": (defaults | {"channels_last": True}, keep),
    }
    windows = tt.random_windows(a.size, base.model.history)
    runners = {}
    for name, (train, layout) in confs.items():
        norm_kernel._layout = layout
        runners[name] = tt.Runner(base, "trikd", a.size, train, windows)
        runners[name].steps(2)
    times = {n: [] for n in confs}
    for rep in range(a.repeats):
        order = list(confs) if rep % 2 == 0 else list(confs)[::-1]
        for n in order:
            norm_kernel._layout = confs[n][1]
            times[n].append(1e3 * runners[n].steps(a.steps) / a.steps)
        print(f"  repeat {rep + 1}/{a.repeats}", file=sys.stderr, flush=True)
    norm_kernel._layout = keep
    t0 = statistics.median(times["today"])
    paired = statistics.median(
        f / k for f, k in zip(times["defaults, kernels forced to NCHW"], times["defaults (kernels keep the layout)"])
    )
    lines = [
        f"TriKD step at {a.size}x{a.size} (`benches/norm_kernel_layout.py`), batch {base.train.batch_size}, "
        f"{torch.get_num_threads()} threads, median of {a.repeats} alternated repeats x {a.steps} steps.",
        "",
        "| configuration | ms / step | x today | repeats (ms) |",
        "| --- | --- | --- | --- |",
    ]
    for n, ts in times.items():
        m = statistics.median(ts)
        lines.append(f"| {n} | {m:.0f} | {t0 / m:.2f} | {', '.join(f'{t:.0f}' for t in ts)} |")
    lines += ["", f"Per repeat, NCHW-forced / layout-keeping: median {paired:.2f}x."]
    print("\n".join(lines))
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out + ".json").write_text(json.dumps({"times_ms": times, "paired": paired, "args": vars(a)}, indent=1))
        Path(a.out + ".md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
