"""Issue 18's runtime targets, side by side in one run: the streaming step of a float32
artifact and of the int8 artifact `monolift-compile quantize` made from it, on tract and
onnxruntime, 1 and 2 threads, on the same frames. Every configuration runs `--repeats`
times, interleaved with the others (this machine drifts); the table gives the median over
repeats of each run's p50 and p99, the ratio int8 / fp32 of those medians per backend and
thread count (target <= 0.5 on the best backend), and the verify figures the int8 manifest
records (max and mean |diff| against float32, action units).

usage: .venv/bin/python benches/precision.py --fp32 ARTIFACT --int8 ARTIFACT-INT8
       [--steps 60] [--repeats 3] [--mode streaming] [--out DIR]
(ort needs monolift-run built with --features ort and ORT_DYLIB_PATH set)
"""

import argparse
import json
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
    runs = {c: [] for c in configs}
    for r in range(a.repeats):
        for c in configs:
            backend, prec, threads = c
            summ, err = monolift_run(arts[prec], framed, name, backend, a.mode, threads)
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
    best_fp32 = min(med[(b, "fp32", t)][0] for b in backends for t in (1, 2))
    best_int8 = min(med[(b, "int8", t)][0] for b in backends for t in (1, 2))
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
    best = best_int8 / best_fp32
    lines += [
        "",
        f"Best int8 / best fp32 (any backend, any thread count): {best:.2f} (target <= {TARGET}: "
        f"{'met' if best <= TARGET else 'not met'}).",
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
                    "checks": checks,
                },
                indent=2,
            )
        )


if __name__ == "__main__":
    main()
