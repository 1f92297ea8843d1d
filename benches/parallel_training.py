"""Is this machine's training throughput higher with one run on every core, or with several
runs side by side, each on its share of the cores? A study of many units (issue 16) only
needs the total.

Each repeat runs, one after the other, (a) `--jobs 1`: one `monolift_train train` process
with `OMP_NUM_THREADS = --cores`, and (b) `--jobs K` processes at once with
`OMP_NUM_THREADS = cores / K`, every process training the same config for `--steps` steps
from scratch in its own directory (distinct `train.seed`s in (b)). The threads go through the
environment, as torch's default, so the config (and its hash) is the one a study unit runs.
Repeats alternate (a) and (b) (this host drifts between hours); the table gives each mode's
median wall time and total steps/s over all its processes, and the ratio (b) / (a). Wall time
is the whole process (imports, data load, the steps, the final checkpoint), the same for
both modes, so the ratio is what a queue of units would gain.

usage: .venv/bin/python benches/parallel_training.py --config models/hard.toml
       [--set loss.distill_start=0 ...] [--steps 150] [--jobs 2] [--cores 2] [--repeats 1]
       [--first 0|1] [--python .venv/bin/python] [--cwd DIR] [--keep-logs DIR] [--out results/parallel-training]
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def run_mode(args, jobs: int, work: Path, rep: int) -> dict:
    threads = max(args.cores // jobs, 1)
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads), PYTHONUNBUFFERED="1")
    procs = []
    t0 = time.perf_counter()
    for j in range(jobs):
        d = work / f"r{rep}-k{jobs}-j{j}"
        cmd = [args.python, "-m", "monolift_train", "train", "--config", args.config, "--fresh"]
        cmd += ["--steps", str(args.steps), "--out-dir", str(d), "--set", f"train.seed={1000 + j}"]
        for s in args.set:
            cmd += ["--set", s]
        log = open(work / f"r{rep}-k{jobs}-j{j}.log", "w")
        procs.append((subprocess.Popen(cmd, cwd=args.cwd, env=env, stdout=log, stderr=subprocess.STDOUT), log, d))
    walls = []
    for p, log, d in procs:
        rc = p.wait()
        walls.append(time.perf_counter() - t0)
        log.close()
        if rc != 0:
            sys.exit(f"parallel_training: a training process exited {rc}; see {log.name}")
    wall = max(walls)
    return {"jobs": jobs, "threads": threads, "wall_s": wall, "steps_per_s": jobs * args.steps / wall}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", required=True)
    ap.add_argument("--set", action="append", default=[], help="SECTION.KEY=VALUE for every process")
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--cores", type=int, default=os.cpu_count())
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--first", type=int, choices=(0, 1), default=0, help="1: the side-by-side mode runs first")
    ap.add_argument("--python", default=sys.executable)
    ap.add_argument("--cwd", default=".")
    ap.add_argument("--keep-logs", default=None, help="run in this directory (kept) instead of a temporary one")
    ap.add_argument("--out", default=None, help="write OUT.json and OUT.md")
    args = ap.parse_args()
    if args.jobs < 2 or args.cores < args.jobs:
        sys.exit("parallel_training: --jobs must be >= 2 and <= --cores")
    rows = []
    with tempfile.TemporaryDirectory(prefix="parallel-training-") as tmp:
        if args.keep_logs:
            tmp = args.keep_logs
            Path(tmp).mkdir(parents=True, exist_ok=True)
        for rep in range(args.repeats):
            order = (1, args.jobs) if (rep + args.first) % 2 == 0 else (args.jobs, 1)
            for jobs in order:
                r = run_mode(args, jobs, Path(tmp), rep)
                r["repeat"] = rep
                rows.append(r)
                print(
                    f"repeat {rep}: {jobs} job(s) x {r['threads']} thread(s): {r['wall_s']:.1f} s, "
                    f"{r['steps_per_s']:.3f} steps/s in all",
                    flush=True,
                )
    med = {k: statistics.median(r["steps_per_s"] for r in rows if r["jobs"] == k) for k in (1, args.jobs)}
    ratio = med[args.jobs] / med[1]
    lines = [
        f"# Parallel training: {args.jobs} runs side by side vs one ({args.cores} cores)",
        "",
        f"`{args.config}` {' '.join('--set ' + s for s in args.set)}, {args.steps} steps per process from "
        f"scratch, {args.repeats} repeat(s) alternated; wall time of whole processes.",
        "",
        "| mode | threads per run | median steps/s in all |",
        "| --- | --- | --- |",
        f"| 1 run | {args.cores} | {med[1]:.3f} |",
        f"| {args.jobs} runs | {max(args.cores // args.jobs, 1)} | {med[args.jobs]:.3f} |",
        "",
        f"**{args.jobs} runs / 1 run: {ratio:.2f}×** total training throughput.",
    ]
    print("\n".join(lines))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out + ".json").write_text(json.dumps({"rows": rows, "ratio": ratio, "args": vars(args)}, indent=1))
        Path(args.out + ".md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
