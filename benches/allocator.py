"""monolift-run's heap, side by side: ours (recycling free lists), the system's (glibc malloc,
`--recycle-heap false`) and mimalloc (a build with `--features mimalloc`).

All three run the same artifact on the same stdin frames, unpaced, streaming, 1 and 2
threads, interleaved `--repeats` times (this machine drifts). Per run: the step's p50 and p99
(the runtime's summary) and, from the kernel (wait4's rusage), minor page faults and context
switches. Each configuration runs twice, with `--steps` and with 3 × `--steps` frames: the
difference divided by the extra steps is what one more step costs, with loading and the
first steps cancelled out. A step that reuses memory the process holds adds no page faults;
one that gives pages back and touches them again adds some.

usage: .venv/bin/python benches/allocator.py --artifact DIR [--steps 100] [--repeats 3] [--out DIR]
       [--recycling BIN] [--mimalloc BIN]
Without --recycling/--mimalloc it builds both (`cargo build --release -p monolift-runtime`,
then with `--features mimalloc`), copies them to OUT, and leaves target/release as the default
build.
"""

import argparse
import json
import os
import shutil
import statistics
import subprocess
import tempfile
from pathlib import Path

from runtime_latency import first_instruction, stdin_frames

ROOT = Path(__file__).resolve().parents[1]
BIN = ROOT / "target/release/monolift-run"


def build(out: Path) -> dict:
    bins = {}
    for name, features in (("mimalloc", ["--features", "mimalloc"]), ("recycling", [])):
        subprocess.run(["cargo", "build", "--release", "-p", "monolift-runtime", *features], cwd=ROOT, check=True)
        dst = out / f"monolift-run-{name}"
        shutil.copy2(BIN, dst)
        bins[name] = dst
    return bins


def one_run(binary, extra_args, artifact, frames, instruction, threads):
    """(summary, rusage) of one unpaced streaming run over `frames`."""
    with tempfile.TemporaryDirectory() as tmp:
        summary = Path(tmp) / "summary.json"
        err = Path(tmp) / "stderr"
        args = [str(binary), "run", "--artifact", str(artifact), "--source", "stdin", "--instruction", instruction]
        args += ["--rate", "0", "--mode", "streaming", "--threads", str(threads), "--summary-json", str(summary)]
        args += extra_args
        with open(err, "wb") as e:
            p = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=e)
            p.stdin.write(frames)
            p.stdin.close()
            _, status, usage = os.wait4(p.pid, 0)
            p.returncode = os.waitstatus_to_exitcode(status)
        if p.returncode:
            raise SystemExit(f"{binary} failed ({p.returncode}): {err.read_text()[-400:]}")
        return json.loads(summary.read_text()), usage


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--artifact", required=True, type=Path)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", default="1,2")
    p.add_argument("--out", type=Path, default=ROOT / "out/allocator")
    p.add_argument("--recycling", type=Path)
    p.add_argument("--mimalloc", type=Path)
    a = p.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    if a.recycling and a.mimalloc:
        bins = {"recycling": a.recycling, "mimalloc": a.mimalloc}
    elif a.recycling or a.mimalloc:
        raise SystemExit("give both --recycling and --mimalloc, or neither (then both are built)")
    else:
        bins = build(a.out)
    configs = {
        "recycling": (bins["recycling"], []),
        "glibc": (bins["recycling"], ["--recycle-heap", "false"]),
        "mimalloc": (bins["mimalloc"], []),
    }
    m = json.loads((a.artifact / "manifest.json").read_text())
    instr = first_instruction(m)
    h, w = m["image"]["height"], m["image"]["width"]
    short, long_ = a.steps, 3 * a.steps
    frames = {n: stdin_frames(h, w, n) for n in (short, long_)}
    threads = [int(t) for t in a.threads.split(",")]
    raw = {(b, t): [] for b in configs for t in threads}
    for rep in range(a.repeats):
        for t in threads:
            for b, (binary, extra_args) in configs.items():
                runs = {n: one_run(binary, extra_args, a.artifact, frames[n], instr, t) for n in (short, long_)}
                (_, u_short), (s_long, u_long) = runs[short], runs[long_]
                extra = long_ - short
                raw[(b, t)].append(
                    {
                        "p50_ms": s_long["p50_ms"],
                        "p99_ms": s_long["p99_ms"],
                        "faults_per_step": (u_long.ru_minflt - u_short.ru_minflt) / extra,
                        "ctx_switches_per_step": (
                            u_long.ru_nvcsw + u_long.ru_nivcsw - u_short.ru_nvcsw - u_short.ru_nivcsw
                        )
                        / extra,
                        "peak_rss_mb": u_long.ru_maxrss / 1024,
                    }
                )
                r = raw[(b, t)][-1]
                print(
                    f"[{rep + 1}/{a.repeats}] {b:<9} {t}t: p50 {r['p50_ms']:.2f} ms, "
                    f"{r['faults_per_step']:.1f} faults/step, peak RSS {r['peak_rss_mb']:.0f} MB",
                    flush=True,
                )
    med = {k: {f: statistics.median(r[f] for r in v) for f in v[0]} for k, v in raw.items()}
    lines = [
        f"monolift-run streaming on {a.artifact} ({w}x{h}, H = {m['history']}), {a.repeats} interleaved "
        f"repeats, medians; per-step costs from {short} vs {long_} steps.",
        "",
        "| heap | threads | p50 ms | p99 ms | p50 / ours | page faults per step | context switches per step "
        "| peak RSS MB |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for t in threads:
        for b in configs:
            r = med[(b, t)]
            ratio = r["p50_ms"] / med[("recycling", t)]["p50_ms"]
            lines.append(
                f"| {b} | {t} | {r['p50_ms']:.2f} | {r['p99_ms']:.2f} | {ratio:.3f} | {r['faults_per_step']:.1f} "
                f"| {r['ctx_switches_per_step']:.1f} | {r['peak_rss_mb']:.0f} |"
            )
    md = "\n".join(lines) + "\n"
    print(md)
    (a.out / "allocator.md").write_text(md)
    (a.out / "allocator.json").write_text(
        json.dumps(
            {
                "median": {f"{b} {t}t": v for (b, t), v in med.items()},
                "runs": {f"{b} {t}t": v for (b, t), v in raw.items()},
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
