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
both modes, so the ratio is what a queue of units would gain. `--side-by-side-only` keeps only
(b), with and without `--with-env`: what an environment (an allocator, an ISA limit) does to lanes.

usage: .venv/bin/python benches/parallel_training.py --config models/hard.toml
       [--set loss.distill_start=0 ...] [--steps 150] [--jobs 2] [--cores 2] [--repeats 1]
       [--with-env KEY=VALUE ...] [--side-by-side-only] [--first K] [--python .venv/bin/python] [--cwd DIR] [--keep-logs DIR] [--out results/parallel-training]
"""

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TQDM_RATE = re.compile(r"(\d+)/\d+ \[[^\]]*?([\d.]+)(it/s|s/it)")


def steady_rate(log: Path) -> float | None:
    """Steps/s in a training log after its start: the median of tqdm's smoothed rates over the
    second half of its updates (its closing line, an average since the start, left out)."""
    hits = TQDM_RATE.findall(log.read_text(errors="replace").replace("\r", "\n"))[:-1]
    rates = [float(x) if unit == "it/s" else 1.0 / float(x) for _, x, unit in hits[len(hits) // 2 :]]
    return statistics.median(rates) if rates else None


def run_mode(args, mode: dict, work: Path, rep: int) -> dict:
    jobs = mode["jobs"]
    threads = max(args.cores // jobs, 1)
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads), PYTHONUNBUFFERED="1")
    env.update(mode["env"])
    procs = []
    t0 = time.perf_counter()
    for j in range(jobs):
        name = f"r{rep}-{mode['name']}-j{j}"
        cmd = [args.python, "-m", "monolift_train", "train", "--config", args.config, "--fresh"]
        cmd += ["--steps", str(args.steps), "--out-dir", str(work / name), "--set", f"train.seed={1000 + j}"]
        for s in args.set:
            cmd += ["--set", s]
        log = open(work / f"{name}.log", "w")
        procs.append((subprocess.Popen(cmd, cwd=args.cwd, env=env, stdout=log, stderr=subprocess.STDOUT), log))
    for p, log in procs:
        rc = p.wait()
        log.close()
        if rc != 0:
            sys.exit(f"parallel_training: a training process exited {rc}; see {log.name}")
    wall = time.perf_counter() - t0
    steady = [steady_rate(Path(log.name)) for _, log in procs]
    return {
        "mode": mode["name"],
        "jobs": jobs,
        "threads": threads,
        "env": mode["env"],
        "wall_s": wall,
        "steps_per_s": jobs * args.steps / wall,
        "steady_steps_per_s": sum(steady) if all(x is not None for x in steady) else None,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", required=True)
    ap.add_argument("--set", action="append", default=[], help="SECTION.KEY=VALUE for every process")
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--cores", type=int, default=os.cpu_count())
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument(
        "--with-env",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="also both modes with this in the environment (e.g. LD_PRELOAD=libtcmalloc_minimal.so.4)",
    )
    ap.add_argument("--first", type=int, default=0, help="the mode the first repeat starts with (they rotate)")
    ap.add_argument(
        "--side-by-side-only",
        action="store_true",
        help="only the --jobs K modes (with and without --with-env): the ratio of an environment for lanes",
    )
    ap.add_argument("--python", default=sys.executable)
    ap.add_argument("--cwd", default=".")
    ap.add_argument("--keep-logs", default=None, help="run in this directory (kept) instead of a temporary one")
    ap.add_argument("--out", default=None, help="write OUT.json and OUT.md")
    args = ap.parse_args()
    if args.jobs < 2 or args.cores < args.jobs:
        sys.exit("parallel_training: --jobs must be >= 2 and <= --cores")
    extra = dict(x.split("=", 1) for x in args.with_env)
    modes = [{"name": "1run", "jobs": 1, "env": {}}, {"name": f"{args.jobs}runs", "jobs": args.jobs, "env": {}}]
    if extra:
        modes += [{**m, "name": m["name"] + "-env", "env": extra} for m in modes]
    if args.side_by_side_only:
        if not extra:
            sys.exit("parallel_training: --side-by-side-only compares --with-env against none; give --with-env")
        modes = [m for m in modes if m["jobs"] > 1]
    rows = []
    with tempfile.TemporaryDirectory(prefix="parallel-training-") as tmp:
        if args.keep_logs:
            tmp = args.keep_logs
            Path(tmp).mkdir(parents=True, exist_ok=True)
        for rep in range(args.repeats):
            k = (rep + args.first) % len(modes)
            for mode in modes[k:] + modes[:k]:  # rotated: each mode goes first in turn
                r = run_mode(args, mode, Path(tmp), rep)
                r["repeat"] = rep
                rows.append(r)
                print(
                    f"repeat {rep}: {mode['name']} ({mode['jobs']} x {r['threads']} thread(s)): {r['wall_s']:.1f} s, "
                    f"{r['steps_per_s']:.3f} steps/s in all, steady {r['steady_steps_per_s']}",
                    flush=True,
                )

    def med(name, key):
        xs = [r[key] for r in rows if r["mode"] == name and r[key] is not None]
        return statistics.median(xs) if xs else float("nan")

    # ratios against the first mode: one run, or the side-by-side runs without --with-env
    base, base_steady = med(modes[0]["name"], "steps_per_s"), med(modes[0]["name"], "steady_steps_per_s")
    lines = [
        f"# Parallel training: {args.jobs} runs side by side vs one ({args.cores} cores)",
        "",
        f"`{args.config}` {' '.join('--set ' + s for s in args.set)}, {args.steps} steps per process from "
        f"scratch, {args.repeats} repeat(s), modes rotated; whole processes' wall time, and tqdm's steady rate "
        "(the start left out) summed over a mode's processes.",
        "",
        "| mode | runs x threads | environment | steps/s in all (median) | ratio | steady steps/s | ratio |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for m in modes:
        w, st = med(m["name"], "steps_per_s"), med(m["name"], "steady_steps_per_s")
        env = " ".join(f"{k}={v}" for k, v in m["env"].items()) or "-"
        lines.append(
            f"| {m['name']} | {m['jobs']} x {max(args.cores // m['jobs'], 1)} | {env} | {w:.3f} | {w / base:.2f} | "
            f"{st:.3f} | {st / base_steady:.2f} |"
        )
    print("\n".join(lines))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out + ".json").write_text(json.dumps({"rows": rows, "args": vars(args)}, indent=1))
        Path(args.out + ".md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
