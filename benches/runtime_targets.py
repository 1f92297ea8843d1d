"""Issue 5's runtime targets, side by side in one run: monolift-run (tract and ort,
streaming and full window) and PyTorch eager running the same student's full window,
1 and 2 threads, on the same frames. Every configuration runs `--repeats` times,
interleaved with the others (this machine drifts), and the table gives the median over
repeats of each run's p50 and p99. Then the targets as ratios of those medians:

  streaming ort   <= 0.5 x PyTorch eager full window
  streaming tract <= 1.5 x streaming ort

at each thread count and best against best, and the achieved GFLOP/s of a step against a
fp32 matmul peak measured here (torch, 4096^2, 2 threads).

usage: .venv/bin/python benches/runtime_targets.py --checkpoint RUN/last.pt --artifact DIR
       [--steps 60] [--repeats 3] [--out DIR]
(ort needs monolift-run built with --features ort and ORT_DYLIB_PATH set; after
`bash benches/table2.sh`: --checkpoint out/table2/trikd/run/last.pt --artifact out/table2/trikd/artifact)
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from python_latency import load_student, stats, step_flops, torch_full_window_ms
from runtime_latency import first_instruction, monolift_run, stdin_frames

TARGET_ORT_VS_TORCH = 0.5
TARGET_TRACT_VS_ORT = 1.5


def matmul_peak_gflops(threads, n=4096, reps=5):
    """fp32 matmul rate of torch (MKL/oneDNN) on this machine: the best of `reps`."""
    torch.set_num_threads(threads)
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t)
    return 2 * n**3 / best / 1e9


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--artifact", required=True)
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", help="write targets.json and targets.md here")
    a = p.parse_args()
    art = Path(a.artifact)
    m = json.loads((art / "manifest.json").read_text())
    h, (ih, iw) = m["history"], (m["image"]["height"], m["image"]["width"])
    name = first_instruction(m)
    instr = np.asarray(m["instructions"][name], np.float32)[None]
    model = load_student(a.checkpoint)
    n = a.warmup + a.steps
    frames = list(np.random.default_rng(0).integers(0, 256, (n, ih, iw, 3), dtype=np.uint8))
    framed = stdin_frames(ih, iw, n)
    flops = step_flops(model, h, ih, iw, instr)

    configs = [(b, mode, t) for b in ("tract", "ort") for mode in ("streaming", "full") for t in (1, 2)]
    configs += [("pytorch", "full", t) for t in (1, 2)]
    runs = {c: [] for c in configs}
    for r in range(a.repeats):
        for c in configs:
            backend, mode, threads = c
            if backend == "pytorch":
                runs[c].append(stats(torch_full_window_ms(model, frames, h, instr, threads, a.warmup)))
            else:
                summ, err = monolift_run(art, framed, name, backend, mode, threads)
                if summ is None:
                    raise SystemExit(f"monolift-run {backend} {mode} x{threads}: {err}")
                runs[c].append((summ["p50_ms"], summ["p99_ms"]))
            print(
                f"repeat {r + 1}/{a.repeats} {backend:<7} {mode:<9} {threads} thread(s): p50 {runs[c][-1][0]:7.2f} ms",
                flush=True,
            )
    med = {c: (float(np.median([x[0] for x in v])), float(np.median([x[1] for x in v]))) for c, v in runs.items()}

    peak = {t: matmul_peak_gflops(t) for t in (1, 2)}
    rows = []
    for c in configs:
        backend, mode, threads = c
        f = flops["streaming" if mode == "streaming" else "full window"]
        p50, p99 = med[c]
        rows.append(
            {
                "runner": backend,
                "mode": mode,
                "threads": threads,
                "p50_ms": p50,
                "p99_ms": p99,
                "p50_runs": [x[0] for x in runs[c]],
                "gflops": f / p50 / 1e6,
                "of_peak": f / p50 / 1e6 / peak[threads],
            }
        )

    def p50(b, mode, t):
        return med[(b, mode, t)][0]

    def best(b, mode):
        return min((p50(b, mode, t), t) for t in (1, 2))

    targets = []
    for label, num, den, goal in (
        ("streaming ort / PyTorch eager full window", ("ort", "streaming"), ("pytorch", "full"), TARGET_ORT_VS_TORCH),
        ("streaming tract / streaming ort", ("tract", "streaming"), ("ort", "streaming"), TARGET_TRACT_VS_ORT),
    ):
        for t in (1, 2):
            r = p50(*num, t) / p50(*den, t)
            targets.append({"ratio": label, "threads": str(t), "value": r, "target": goal, "met": r <= goal})
        (bn, tn), (bd, td) = best(*num), best(*den)
        r = bn / bd
        targets.append(
            {"ratio": label, "threads": f"best ({tn} vs {td})", "value": r, "target": goal, "met": r <= goal}
        )

    lines = [
        f"Student step, {m['provenance']['variant']} artifact {art} ({h} frames of {ih}x{iw}); "
        f"{a.steps} steps after {a.warmup}, median of {a.repeats} interleaved runs.",
        f"FLOPs per step: full window {flops['full window'] / 1e9:.3f} G, streaming "
        f"{flops['streaming'] / 1e9:.3f} G; fp32 matmul peak here (torch, 4096^2): "
        f"{peak[1]:.0f} GFLOP/s with 1 thread, {peak[2]:.0f} with 2.",
        "",
        "| runner | mode | threads | p50 ms | p99 ms | p50 of each run | GFLOP/s | of peak |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        each = " / ".join(f"{x:.2f}" for x in r["p50_runs"])
        lines.append(
            f"| {r['runner']} | {r['mode']} | {r['threads']} | {r['p50_ms']:.2f} | {r['p99_ms']:.2f} | "
            f"{each} | {r['gflops']:.0f} | {100 * r['of_peak']:.0f}% |"
        )
    lines += ["", "| target | threads | ratio of p50 medians | target | met |", "| --- | --- | --- | --- | --- |"]
    for t in targets:
        lines.append(
            f"| {t['ratio']} | {t['threads']} | {t['value']:.2f} | <= {t['target']} | {'yes' if t['met'] else 'no'} |"
        )
    text = "\n".join(lines)
    print("\n" + text)
    if a.out:
        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "targets.md").write_text(text + "\n")
        (out / "targets.json").write_text(
            json.dumps(
                {
                    "artifact": str(art),
                    "steps": a.steps,
                    "repeats": a.repeats,
                    "flops": flops,
                    "peak_gflops": peak,
                    "rows": rows,
                    "targets": targets,
                },
                indent=2,
            )
        )


if __name__ == "__main__":
    main()
