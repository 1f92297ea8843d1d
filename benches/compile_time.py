"""Compiler speed on the mt15 model (8.5M parameters): strip + split + package, and verify,
as `monolift-compile` runs them. Median of several runs.

usage: .venv/bin/python benches/compile_time.py [--runs 5] [--config models/metaworld-mt15.toml]
"""

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def timed(cmd):
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--config", default=str(ROOT / "models/metaworld-mt15.toml"))
    a = p.parse_args()
    exe = str(ROOT / "target/release/monolift-compile")
    with tempfile.TemporaryDirectory() as d:
        subprocess.run(
            [sys.executable, "-m", "monolift_train", "export", "--config", a.config, "--out", d],
            check=True,
            stdout=subprocess.DEVNULL,
        )
        joint, art = Path(d) / "joint.onnx", Path(d) / "artifact"
        pack = [timed([exe, "package", str(joint), "-o", str(art), "--no-verify"]) for _ in range(a.runs)]
        ver = [timed([exe, "verify", str(art)]) for _ in range(a.runs)]
        size = joint.stat().st_size
    mp, mv = statistics.median(pack), statistics.median(ver)
    print(f"mt15 joint graph ({size / 1e6:.1f} MB at export): median of {a.runs}")
    print(f"  strip + split + package: {mp:.2f} s   (runs: {', '.join(f'{x:.2f}' for x in pack)})")
    print(f"  verify (tract, golden batch of 2 + streaming pair): {mv:.2f} s")
    print(f"  total: {mp + mv:.2f} s (target <= 5 s)")


if __name__ == "__main__":
    main()
