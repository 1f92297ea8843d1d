"""Per-step latency of monolift-run on an artifact: tract and ort, streaming and full
window, 1 and 2 threads, on the same frames (fed through stdin, unpaced). Prints the
runtime's own p50/p99 for each, side by side, and the ratios to streaming ort.

usage: .venv/bin/python benches/runtime_latency.py --artifact DIR [--steps 200]
(ort needs monolift-run built with --features ort and ORT_DYLIB_PATH set)
"""

import argparse
import json
import os
import subprocess
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def stdin_frames(h, w, steps, seed=0):
    """`steps` random frames in the runtime's stdin framing (MLF1)."""
    g = np.random.default_rng(seed)
    return b"".join(
        b"MLF1"
        + w.to_bytes(4, "little")
        + h.to_bytes(4, "little")
        + g.integers(0, 256, (h, w, 3), dtype=np.uint8).tobytes()
        for _ in range(steps)
    )


def monolift_run(artifact, frames, instruction, backend, mode, threads, env=None, actions=None):
    """One unpaced monolift-run over `frames`: its summary (p50_ms, p99_ms, ...), or None and
    the error's tail. `env`: the environment (default this process's); `actions`: a list that
    gets the run's actions (its stdout's JSON lines)."""
    with tempfile.NamedTemporaryFile(suffix=".json") as s:
        r = subprocess.run(
            [
                str(ROOT / "target/release/monolift-run"),
                "run",
                "--artifact",
                str(artifact),
                "--source",
                "stdin",
                "--instruction",
                instruction,
                "--rate",
                "0",
                "--mode",
                mode,
                "--backend",
                backend,
                "--threads",
                str(threads),
                "--summary-json",
                s.name,
            ],
            input=frames,
            capture_output=True,
            env=os.environ if env is None else env,
        )
        if r.returncode:
            return None, r.stderr.decode()[-300:]
        if actions is not None:
            actions.extend(json.loads(x) for x in r.stdout.decode().splitlines() if x.startswith("{"))
        return json.loads(Path(s.name).read_text()), None


def first_instruction(m):
    if not m["instructions"]:
        raise SystemExit("artifact has no instruction table (export from a checkpoint)")
    return sorted(m["instructions"])[0]


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--artifact", required=True)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--backends", default="tract,ort")
    a = p.parse_args()
    m = json.loads((Path(a.artifact) / "manifest.json").read_text())
    instr = first_instruction(m)
    frames = stdin_frames(m["image"]["height"], m["image"]["width"], a.steps)
    rows = []
    for backend in a.backends.split(","):
        for mode in ("streaming", "full"):
            for threads in (1, 2):
                summ, err = monolift_run(a.artifact, frames, instr, backend, mode, threads)
                if summ is None:
                    print(f"{backend} {mode} x{threads}: failed: {err}")
                    continue
                rows.append((backend, mode, threads, summ["p50_ms"], summ["p99_ms"]))
    base = {t: r[3] for r in rows for t in (1, 2) if r[0] == "ort" and r[1] == "streaming" and r[2] == t}
    print("| backend | mode | threads | p50 ms | p99 ms | p50 / streaming ort |")
    print("| --- | --- | --- | --- | --- | --- |")
    for b, mo, t, p50, p99 in rows:
        ratio = f"{p50 / base[t]:.2f}" if t in base else "-"
        print(f"| {b} | {mo} | {t} | {p50:.2f} | {p99:.2f} | {ratio} |")


if __name__ == "__main__":
    main()
