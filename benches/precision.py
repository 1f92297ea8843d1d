"""Issue 18's runtime targets, side by side in one run: the streaming step of a float32
artifact and of the int8 artifact `monolift-compile quantize` made from it, on tract and
onnxruntime, 1 and 2 threads, on the same frames. Every configuration runs `--repeats`
times, interleaved with the others (this machine drifts); the table gives the median over
repeats of each run's p50 and p99, the ratio int8 / fp32 of those medians per backend and
thread count (target <= 0.5 on the best backend), and the verify figures the int8 manifest
records (max and mean |diff| against float32, action units).

`--bf16-kernels` adds tract running the float32 artifact with bf16 products in our kernels
(`MONOLIFT_TRACT_KERNELS=bf16`, AVX-512-BF16), and the actions' |diff| from float32 on
tract of bf16 and int8 over the same frames (first repeat, 1 thread).

usage: .venv/bin/python benches/precision.py --fp32 ARTIFACT --int8 ARTIFACT-INT8
       [--steps 60] [--repeats 3] [--mode streaming] [--bf16-kernels] [--out DIR]
(ort needs monolift-run built with --features ort and ORT_DYLIB_PATH set)
"""

import argparse
import json
import os
import platform
from pathlib import Path

import numpy as np
from runtime_latency import first_instruction, monolift_run, stdin_frames

TARGET = 0.5


def cpu_flags():
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return []
    line = next((x for x in text.splitlines() if x.startswith("flags")), "")
    have = set(line.split(":", 1)[-1].split())
    return [f for f in ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "amx_int8", "amx_bf16") if f in have]


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--fp32", required=True, help="the float32 artifact")
    p.add_argument("--int8", required=True, help="the int8 artifact quantize made from it")
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--mode", default="streaming", choices=("streaming", "full"))
    p.add_argument("--backends", default="tract,ort")
    p.add_argument("--bf16-kernels", action="store_true", help="add tract with bf16 products on the fp32 artifact")
    p.add_argument("--out", help="write precision.md and precision.json here")
    a = p.parse_args()
    arts = {"fp32": Path(a.fp32), "int8": Path(a.int8)}
    m = json.loads((arts["int8"] / "manifest.json").read_text())
    if m.get("precision") != "int8":
        raise SystemExit(f"{arts['int8']}: not an int8 artifact (precision {m.get('precision', 'fp32')})")
    h, (ih, iw) = m["history"], (m["image"]["height"], m["image"]["width"])
    name = first_instruction(m)
    framed = stdin_frames(ih, iw, a.warmup + a.steps)
    backends = a.backends.split(",")
    configs = [(b, prec, t) for b in backends for t in (1, 2) for prec in ("fp32", "int8")]
    if a.bf16_kernels:
        configs += [("tract", "bf16", t) for t in (1, 2)]
    envs = {"bf16": {**os.environ, "MONOLIFT_TRACT_KERNELS": "bf16"}}
    runs = {c: [] for c in configs}
    acts = {}
    for r in range(a.repeats):
        for c in configs:
            backend, prec, threads = c
            got = acts.setdefault((backend, prec), []) if r == 0 and threads == 1 else None
            art = arts["fp32" if prec == "bf16" else prec]
            summ, err = monolift_run(art, framed, name, backend, a.mode, threads, envs.get(prec), got)
            if summ is None:
                raise SystemExit(f"monolift-run {backend} {prec} x{threads}: {err}")
            runs[c].append((summ["p50_ms"], summ["p99_ms"]))
            print(
                f"repeat {r + 1}/{a.repeats} {backend:<6} {prec} {threads} thread(s): p50 {runs[c][-1][0]:7.2f} ms",
                flush=True,
            )
    med = {c: (float(np.median([x[0] for x in v])), float(np.median([x[1] for x in v]))) for c, v in runs.items()}
    ratios = []
    for b in backends:
        for t in (1, 2):
            ratios.append(
                {"backend": b, "threads": t, "int8_over_fp32": med[(b, "int8", t)][0] / med[(b, "fp32", t)][0]}
            )
            if (b, "bf16", t) in med:
                ratios[-1]["bf16_over_fp32"] = med[(b, "bf16", t)][0] / med[(b, "fp32", t)][0]
    # the actions' distance from float32 on the same backend and frames (first repeat, 1 thread)
    drift = {}
    for (b, prec), v in acts.items():
        ref = acts.get((b, "fp32"))
        if prec != "fp32" and ref and len(ref) == len(v):
            d = np.abs(np.array([x["action"] for x in v]) - np.array([x["action"] for x in ref]))
            drift[f"{b} {prec}"] = {"max_abs_diff": float(d.max()), "mean_abs_diff": float(d.mean())}
    best_fp32 = min(med[(b, "fp32", t)][0] for b in backends for t in (1, 2))
    best_int8 = min(med[(b, "int8", t)][0] for b in backends for t in (1, 2))
    best_bf16 = min((v[0] for (b, pr, t), v in med.items() if pr == "bf16"), default=None)
    checks = m["quantization"]["checks"]
    cal = m["quantization"]["calibration"]
    lines = [
        f"{a.mode.capitalize()} step of {arts['fp32']} and {arts['int8']} ({h} frames of {ih}x{iw}); "
        f"{a.steps} steps after {a.warmup}, median of {a.repeats} interleaved runs. "
        f"CPU: {platform.processor() or platform.machine()}, flags {' '.join(cpu_flags()) or 'none of note'}.",
        f"Calibration: {cal['windows']} windows ({cal['frames']} frames) of {cal['file']}, {cal['method']}"
        + (f" {cal['percentile']}" if cal.get("percentile") else "")
        + ".",
        "",
        "| backend | threads | fp32 p50 ms | int8 p50 ms | int8 / fp32 | fp32 p99 | int8 p99 | int8 p50 of each run |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in ratios:
        b, t = r["backend"], r["threads"]
        each = " / ".join(f"{x[0]:.2f}" for x in runs[(b, "int8", t)])
        lines.append(
            f"| {b} | {t} | {med[(b, 'fp32', t)][0]:.2f} | {med[(b, 'int8', t)][0]:.2f} | {r['int8_over_fp32']:.2f} | "
            f"{med[(b, 'fp32', t)][1]:.2f} | {med[(b, 'int8', t)][1]:.2f} | {each} |"
        )
    if a.bf16_kernels:
        lines += [
            "",
            "tract with bf16 products in our kernels (`MONOLIFT_TRACT_KERNELS=bf16`, the float32 artifact):",
            "",
            "| threads | fp32 p50 ms | bf16 p50 ms | bf16 / fp32 | bf16 p99 | bf16 p50 of each run |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        for r in ratios:
            if "bf16_over_fp32" in r:
                t = r["threads"]
                each = " / ".join(f"{x[0]:.2f}" for x in runs[("tract", "bf16", t)])
                lines.append(
                    f"| {t} | {med[('tract', 'fp32', t)][0]:.2f} | {med[('tract', 'bf16', t)][0]:.2f} | "
                    f"{r['bf16_over_fp32']:.2f} | {med[('tract', 'bf16', t)][1]:.2f} | {each} |"
                )
    if drift:
        lines += ["", "| actions vs fp32 on the same backend (1 thread, first repeat) | max abs diff | mean abs diff |"]
        lines += ["| --- | --- | --- |"]
        lines += [f"| {k} | {v['max_abs_diff']:.4f} | {v['mean_abs_diff']:.4f} |" for k, v in sorted(drift.items())]
    best = best_int8 / best_fp32
    lines += [
        "",
        f"Best int8 / best fp32 (any backend, any thread count): {best:.2f} (target <= {TARGET}: "
        f"{'met' if best <= TARGET else 'not met'})."
        + (f" Best bf16 / best fp32: {best_bf16 / best_fp32:.2f}." if best_bf16 else ""),
        "",
        "| verify (vs fp32, action units) | backend | max abs diff | mean abs diff | tolerance |",
        "| --- | --- | --- | --- | --- |",
    ]
    for c in checks:
        lines.append(
            f"| {c['output']} | {c['backend']} | {c['max_abs_diff']:.4f} | {c['mean_abs_diff']:.4f} | {c['tolerance']} |"
        )
    text = "\n".join(lines)
    print("\n" + text)
    if a.out:
        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "precision.md").write_text(text + "\n")
        rows = [
            {"backend": b, "precision": pr, "threads": t, "p50_runs": [x[0] for x in v]}
            | {"p50_ms": med[(b, pr, t)][0], "p99_ms": med[(b, pr, t)][1]}
            for (b, pr, t), v in runs.items()
        ]
        (out / "precision.json").write_text(
            json.dumps(
                {
                    "fp32": str(arts["fp32"]),
                    "int8": str(arts["int8"]),
                    "mode": a.mode,
                    "steps": a.steps,
                    "repeats": a.repeats,
                    "cpu_flags": cpu_flags(),
                    "rows": rows,
                    "ratios": ratios,
                    "best_ratio": best,
                    "best_bf16_ratio": best_bf16 / best_fp32 if best_bf16 else None,
                    "action_drift": drift,
                    "checks": checks,
                },
                indent=2,
            )
        )


if __name__ == "__main__":
    main()
