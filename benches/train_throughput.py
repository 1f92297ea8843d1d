"""Training throughput: samples/s of the real training step (batch draw and augmentation,
forward, loss, backward, clipping, AdamW) for each variant, image size and speed option,
side by side in one process. Every configuration keeps its own model and optimiser alive
and runs `--steps` steps per repeat; repeats are interleaved round-robin over all
configurations (this host drifts 1.3-1.9x between hours), and the table gives the median
over repeats and each configuration's ratio to `today` (the fp32 path with every option off)
of the same variant and size.

Configurations: `today` (train.precision fp32, fused_stem/fused_norm/channels_last/
one_encoder_call/compile off), `defaults` (TrainConfig's defaults), and for the `--ablate` variant and size
each option switched on alone from `today` and switched over alone from `defaults`.

Then `--profile`: where one TriKD step's time goes at the `--profile-size`, with the
defaults and with `today`: the batch draw, the encoder forward+backward on the RGB frames
and on the heatmaps alone, the optimiser alone, the rest (fusion, decoder, head, losses);
and a torch.profiler table of the step's operators.

usage: .venv/bin/python benches/train_throughput.py [--config models/reduced.toml]
       [--variants rgb-only,rgbd,trikd] [--sizes 64,96,128] [--repeats 5] [--steps 3]
       [--ablate trikd@96] [--compile] [--profile] [--out results/train-throughput]
"""

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from monolift_train import config as config_mod
from monolift_train.dataset import Demos
from monolift_train.model import MonoLift
from monolift_train.train import Step, draw_batch, resolve_precision, speed_options
from monolift_train.windows import Windows

TODAY = {
    "precision": "fp32",
    "fused_stem": False,
    "fused_norm": False,
    "channels_last": False,
    "one_encoder_call": False,
    "compile": False,
}
OPTIONS = {
    "precision": ("fp32", "bf16"),
    "fused_stem": (False, True),
    "fused_norm": (False, True),
    "channels_last": (False, True),
    "one_encoder_call": (False, True),
    "compile": (False, True),
}


def random_windows(size: int, history: int, demos: int = 12, steps: int = 60, seed: int = 0) -> Windows:
    """Random frames, heatmaps and actions in the training layout: throughput does not
    depend on what the pixels show."""
    rng = np.random.default_rng(seed)
    n = demos * steps
    d = Demos(
        path=Path("<random>"),
        camera="bench",
        demo_names=[f"demo_{i}" for i in range(demos)],
        tasks=["bench"] * demos,
        instructions=[f"task {i % 3}" for i in range(demos)],
        offsets=np.arange(0, n + 1, steps, dtype=np.int64),
        rgb=rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8),
        heatmap=rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8),
        actions=rng.normal(size=(n, 4)).astype(np.float32),
        action_mean=np.zeros(4, np.float32),
        action_std=np.ones(4, np.float32),
        action_low=-np.ones(4, np.float32),
        action_high=np.ones(4, np.float32),
    )
    emb = {t: rng.normal(size=384).astype(np.float32) for t in set(d.instructions)}
    return Windows(d, history, emb)


class Runner:
    """One configuration: its config, model, optimiser, step and data."""

    def __init__(self, base: config_mod.Config, variant: str, size: int, train: dict, windows: Windows):
        self.cfg = base.replace(model={"image_size": size}, loss={"variant": variant}, train=train)
        torch.manual_seed(0)
        self.model = speed_options(self.cfg, MonoLift(self.cfg)).train()
        self.opt = torch.optim.AdamW(self.model.parameters(), lr=self.cfg.train.lr)
        precision = resolve_precision(self.cfg, torch.device("cpu"))
        self.step_fn = Step(self.cfg, self.model, self.model, self.opt, torch.device("cpu"), precision)
        self.windows = windows
        self.k = 0

    def batch(self):
        rgb, heat, instr, target = draw_batch(self.cfg, self.windows, 0, self.k)
        return (
            torch.from_numpy(rgb),
            None if heat is None else torch.from_numpy(heat),
            torch.from_numpy(instr),
            torch.from_numpy(target),
        )

    def steps(self, n: int) -> float:
        """Seconds for n steps."""
        t0 = time.perf_counter()
        for _ in range(n):
            # a step inside the distillation ramp's end: every loss term is on
            step = self.cfg.loss.distill_start + self.cfg.loss.distill_ramp + self.k
            self.step_fn(*self.batch(), step)
            self.k += 1
        return time.perf_counter() - t0


def label(train: dict) -> str:
    diff = [f"{k}={v}" for k, v in train.items() if TODAY.get(k) != v]
    return "today" if not diff else " ".join(diff)


def configurations(base, variants, sizes, ablate, with_compile):
    defaults = {k: getattr(base.train, k) for k in TODAY}
    if not with_compile:
        defaults["compile"] = False
    out = []
    for v in variants:
        for s in sizes:
            out.append((v, s, "today", dict(TODAY)))
            out.append((v, s, "defaults", dict(defaults)))
    if ablate:
        v, s = ablate
        for k, (off, on) in OPTIONS.items():
            if k == "compile" and not with_compile:
                continue
            if k == "one_encoder_call" and v != "trikd":
                continue
            out.append((v, s, f"today + {k}={on}", {**TODAY, k: on}))
            if defaults[k] == on:
                out.append((v, s, f"defaults - {k} ({k}={off})", {**defaults, k: off}))
            else:
                out.append((v, s, f"defaults + {k}={on}", {**defaults, k: on}))
    uniq: dict[tuple, list] = {}  # one runner per distinct setting; its names joined
    for v, s, name, train in out:
        key = (v, s, json.dumps(train, sort_keys=True))
        if key in uniq:
            uniq[key][2] += f" = {name}"
        else:
            uniq[key] = [v, s, name, train]
    return [tuple(x) for x in uniq.values()]


def region_profile(base, size: int, train: dict, windows: Windows, reps: int) -> dict:
    """Milliseconds per TriKD step in each region, each timed alone (median of reps)."""
    r = Runner(base, "trikd", size, train, windows)
    r.steps(2)
    m = r.model
    dtype = torch.bfloat16 if r.step_fn.dtype is not None else torch.float32

    def med(f):
        f()
        ts = []
        for _ in range(reps):
            t0 = time.perf_counter()
            f()
            ts.append(time.perf_counter() - t0)
        return 1e3 * float(np.median(ts))

    rgb, heat, instr, target = r.batch()

    def enc(x):
        def f():
            with torch.autocast("cpu", dtype=dtype, enabled=dtype != torch.float32):
                y = m.encoder(x)
            y.float().sum().backward()
            m.zero_grad(set_to_none=True)

        return f

    def opt():
        for p in m.parameters():
            p.grad = torch.zeros_like(p)
        r.opt.step()

    out = {
        "data (batch draw + augmentation)": med(lambda: r.batch()),
        "encoder fwd+bwd, RGB frames": med(enc(rgb)),
        "encoder fwd+bwd, heatmaps": med(enc(heat)),
        "optimiser (AdamW + zero_grad)": med(opt),
    }
    out["whole step"] = med(lambda: r.steps(1))
    out["rest (fusion, decoder, head, losses, clipping)"] = out["whole step"] - sum(
        v for k, v in out.items() if k != "whole step"
    )
    return out


def op_table(base, size: int, train: dict, windows: Windows, rows: int = 25) -> str:
    from torch.profiler import ProfilerActivity, profile

    r = Runner(base, "trikd", size, train, windows)
    r.steps(2)
    with profile(activities=[ProfilerActivity.CPU]) as p:
        r.steps(3)
    return p.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="models/reduced.toml")
    p.add_argument("--variants", default="rgb-only,rgbd,trikd")
    p.add_argument("--sizes", default="64,96,128")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--steps", type=int, default=3, help="steps per repeat")
    p.add_argument("--ablate", default="trikd@96", help="VARIANT@SIZE for the per-option rows ('' for none)")
    p.add_argument("--compile", action="store_true", help="include torch.compile (minutes of compiling)")
    p.add_argument("--profile", action="store_true")
    p.add_argument("--profile-size", type=int, default=96)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--out", help="write OUT.md and OUT.json")
    a = p.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    base = config_mod.load(a.config)
    variants = [v for v in a.variants.split(",") if v]
    sizes = [int(s) for s in a.sizes.split(",") if s]
    ablate = None
    if a.ablate:
        v, _, s = a.ablate.partition("@")
        ablate = (v, int(s))
    confs = configurations(base, variants, sizes, ablate, a.compile)
    data = {s: random_windows(s, base.model.history) for s in {c[1] for c in confs} | {a.profile_size}}
    print(
        f"train_throughput: {len(confs)} configurations, batch {base.train.batch_size}, H {base.model.history}, "
        f"{torch.get_num_threads()} threads, {a.repeats} repeats x {a.steps} steps",
        file=sys.stderr,
    )
    runners = []
    for v, s, name, train in confs:
        t0 = time.perf_counter()
        r = Runner(base, v, s, train, data[s])
        r.steps(2)  # warm-up (and compilation)
        runners.append((v, s, name, train, r))
        print(f"  ready: {v}@{s} {name} ({time.perf_counter() - t0:.1f} s)", file=sys.stderr, flush=True)
    times = {i: [] for i in range(len(runners))}
    for rep in range(a.repeats):
        for i, (*_, r) in enumerate(runners):
            times[i].append(r.steps(a.steps) / a.steps)
        print(f"  repeat {rep + 1}/{a.repeats}", file=sys.stderr, flush=True)
    rows = []
    for i, (v, s, name, train, r) in enumerate(runners):
        ms = 1e3 * float(np.median(times[i]))
        rows.append(
            {
                "variant": v,
                "size": s,
                "config": name,
                "train": train,
                "step_ms": ms,
                "samples_per_s": base.train.batch_size * 1e3 / ms,
                "repeats_ms": [round(1e3 * t, 1) for t in times[i]],
            }
        )
    for row in rows:
        ref = next(
            x
            for x in rows
            if x["variant"] == row["variant"] and x["size"] == row["size"] and x["config"].startswith("today")
        )
        row["x_today"] = ref["step_ms"] / row["step_ms"]
    lines = [
        f"Training throughput (`benches/train_throughput.py --config {a.config}`), batch "
        f"{base.train.batch_size}, H {base.model.history}, {torch.get_num_threads()} threads, median of "
        f"{a.repeats} interleaved repeats x {a.steps} steps.",
        "",
        "| variant | size | configuration | ms / step | samples/s | x today |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for row in rows:
        lines.append(
            f"| {row['variant']} | {row['size']} | {row['config']} | {row['step_ms']:.0f} | "
            f"{row['samples_per_s']:.0f} | {row['x_today']:.2f} |"
        )
    result = {"rows": rows, "threads": torch.get_num_threads(), "config": a.config}
    if a.profile:
        defaults = next(t for v, s, n, t, _ in runners if n.startswith("defaults"))
        for name, train in (("defaults", defaults), ("today", TODAY)):
            reg = region_profile(base, a.profile_size, train, data[a.profile_size], a.repeats)
            result[f"regions_{name}"] = reg
            lines += [
                "",
                f"Where a TriKD step's time goes at {a.profile_size}x{a.profile_size}, `{name}` "
                f"({label(train)}); each region timed alone, median of {a.repeats}:",
                "",
                "| region | ms |",
                "| --- | --- |",
            ]
            lines += [f"| {k} | {v:.1f} |" for k, v in reg.items()]
        lines += [
            "",
            f"torch.profiler, 3 TriKD steps at {a.profile_size}x{a.profile_size}, `defaults`:",
            "",
            "```",
            op_table(base, a.profile_size, defaults, data[a.profile_size]),
            "```",
        ]
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out + ".md").write_text(text)
        Path(a.out + ".json").write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
