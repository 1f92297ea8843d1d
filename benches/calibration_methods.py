"""Which calibration method keeps int8 closest to float32? Each given float32 student artifact
is quantised (`monolift-compile quantize`) once per activation-range method (minmax,
percentile, entropy) and calibration frame budget, every other setting at its default except
the check windows, and the verify figures for each backend (max and mean |diff| of the action
mean, streaming and full window, on windows the calibration did not see) are tabulated side by
side, with whether verify packaged the graphs and how long quantize took.

usage: .venv/bin/python benches/calibration_methods.py --artifacts DIR[,DIR...]
       [--config models/reduced.toml] [--out out/calibration] [--methods minmax,percentile,entropy]
       [--frames 4096[,256,...]] [--check-windows 64 | --common-windows 64] [--table-only]

With --check-windows (the default) each quantisation is judged on the windows it held out
itself, by quantize's own verify. With --common-windows N every quantisation of an artifact is
judged on the same N windows: those the largest budget held out (quantize's draw is one seeded
permutation, calibration first, check next, so they lie outside every smaller budget's
calibration too). quantize then runs with its gate off (--tolerance 1e6, one check window of
its own) and `monolift-compile verify --windows` gives the figures (max |diff| only); packaged
is then whether every max is within 0.05, the default tolerance.

Each artifact is labelled by its parent directory's name (out/precision/trikd-seed0/artifact:
trikd-seed0); its runs go to OUT/LABEL/METHOD-fFRAMES (--frames: quantize's default budget
unless given).
Resumable: a run with its verify.txt (and, with --common-windows, common.json) is not run
again. Writes OUT/table.md and OUT/table.json. Needs monolift-compile built with the `ort`
feature for the ort graphs; ORT_DYLIB_PATH defaults to the onnxruntime of .venv.
"""

import argparse
import json
import re
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benches"))
sys.path.insert(0, str(REPO / "train_py"))

from precision_closed_loop import VERIFY_LINE, environment, sh  # noqa: E402

from monolift_train.quantize import DEFAULT_FRAMES  # noqa: E402

METHODS = "minmax,percentile,entropy"
VERIFY = "verify.txt"
COMMON = "common.json"
TOLERANCE = 0.05  # quantize's default
# verify --json's int8 checks: "int8 tract streaming mean vs fp32 (action units)"
COMMON_WHAT = re.compile(r"^int8 (\w+) (.+?) vs fp32")
SECONDS = re.compile(r"^seconds (\S+)$")
OUTPUTS = ("streaming mean", "full window mean")


def read_verify(path: Path) -> dict:
    """{"packaged", "seconds", "checks": {(backend, output): (max, mean)}} from a verify.txt."""
    checks, seconds, packaged = {}, None, None
    for line in path.read_text().splitlines():
        m = VERIFY_LINE.match(line.strip())
        if m:
            backend, output = m.group(1), m.group(2).strip()
            mean = float(re.search(r"\smean (\S+)\s", line).group(1))
            checks[(backend, output)] = (float(m.group(3)), mean)
        elif line.startswith("rc "):
            packaged = line.split()[1] == "0"
        elif s := SECONDS.match(line):
            seconds = float(s.group(1))
    return {"packaged": packaged, "seconds": seconds, "checks": checks}


def read_common(path: Path) -> dict:
    """{(backend, output): (max, None)} from `verify --json` on the common windows."""
    checks = {}
    for c in json.loads(path.read_text())["checks"]:
        m = COMMON_WHAT.match(c["what"])
        if m:
            checks[(m.group(1), m.group(2))] = (c["max_abs_diff"], None)
    return checks


def run_dir(out: Path, label: str, method: str, frames: int) -> Path:
    return out / label / f"{method}-f{frames}"


def table(out: Path, labels: list[str], methods: list[str], budgets: list[int]) -> tuple[str, list[dict]]:
    rows = []
    for label in labels:
        for method in methods:
            for frames in budgets:
                d = run_dir(out, label, method, frames)
                if not (d / VERIFY).exists():
                    continue
                r = read_verify(d / VERIFY)
                common = (d / COMMON).exists()
                if common:
                    r["checks"] = read_common(d / COMMON)
                    r["packaged"] = all(v[0] <= TOLERANCE for v in r["checks"].values())
                rows.append(
                    {"artifact": label, "method": method, "frames": frames, "common_windows": common}
                    | {"packaged": r["packaged"], "seconds": r["seconds"]}
                    | {f"{b} {o}": list(v) for (b, o), v in sorted(r["checks"].items())}
                )
    backends = sorted({k.split(" ", 1)[0] for r in rows for k in r if k.endswith(OUTPUTS)})
    cols = [f"{b} {o}" for b in backends for o in OUTPUTS]
    lines = [
        "| artifact | method | frames | "
        + " | ".join(f"{c}: max (mean) abs diff" for c in cols)
        + " | packaged (verify) | quantize s |",
        "| --- | --- | --- | " + " | ".join("---" for _ in cols) + " | --- | --- |",
    ]
    for r in rows:
        cells = [
            "" if c not in r else f"{r[c][0]:.4f}" + (f" ({r[c][1]:.4f})" if r[c][1] is not None else "") for c in cols
        ]
        if r["common_windows"]:
            pk = f"{'yes' if r['packaged'] else 'no'} (common windows, max <= {TOLERANCE})"
        else:
            pk = "yes" if r["packaged"] else "no (exit 3)"
        secs = f"{r['seconds']:.0f}" if r["seconds"] is not None else ""
        lines.append(
            f"| {r['artifact']} | {r['method']} | {r['frames']} | " + " | ".join(cells) + f" | {pk} | {secs} |"
        )
    return "\n".join(lines) + "\n", rows


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--artifacts", required=True, help="float32 student artifact directories, comma-separated")
    p.add_argument("--config", default="models/reduced.toml", help="its data.path is the calibration set")
    p.add_argument("--out", default="out/calibration")
    p.add_argument("--methods", default=METHODS)
    p.add_argument("--frames", default=str(DEFAULT_FRAMES), help="calibration frame budgets, comma-separated")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--check-windows", type=int, default=64, help="each run on the windows it held out")
    g.add_argument("--common-windows", type=int, help="every run of an artifact on the same N windows")
    p.add_argument("--table-only", action="store_true", help="write the table of what is there; run nothing")
    a = p.parse_args()
    out = Path(a.out) if Path(a.out).is_absolute() else REPO / a.out
    arts = [Path(x) if Path(x).is_absolute() else REPO / x for x in a.artifacts.split(",") if x]
    labels = [d.parent.name for d in arts]
    if len(set(labels)) != len(labels):
        raise SystemExit(f"--artifacts: two share a parent directory name ({labels}); labels must differ")
    methods = [m for m in a.methods.split(",") if m]
    budgets = sorted({int(f) for f in a.frames.split(",") if f})
    if not a.table_only:
        from monolift_train.config import load
        from monolift_train.paths import resolve

        calibration = resolve(load(a.config).data.path)
        env = environment()
        compile_bin = REPO / "target/release/monolift-compile"
        for art, label in zip(arts, labels):
            if not (art / "manifest.json").exists():
                raise SystemExit(f"{art}: no manifest.json (package or build it first)")
            for method in methods:
                # the largest budget first: with --common-windows its held-out windows judge all
                for frames in sorted(budgets, reverse=True):
                    d = run_dir(out, label, method, frames)
                    if (d / VERIFY).exists():
                        continue
                    d.mkdir(parents=True, exist_ok=True)
                    check = ["--check-windows", a.check_windows]
                    if a.common_windows:
                        check = ["--check-windows", a.common_windows if frames == budgets[-1] else 1]
                        check += ["--tolerance", "1e6"]
                    t0 = time.perf_counter()
                    r = sh(
                        [compile_bin, "quantize", art, "-o", d / "artifact-int8", "--calibration", calibration]
                        + ["--method", method, "--frames", frames]
                        + check,
                        env,
                        refusable=True,
                    )
                    secs = time.perf_counter() - t0
                    lines = [x for x in r.stderr.splitlines() if x.startswith(("[quantize] int8", "error:"))]
                    (d / VERIFY).write_text("\n".join(lines + [f"rc {r.returncode}", f"seconds {secs:.1f}"]) + "\n")
                if a.common_windows:
                    windows = run_dir(out, label, method, budgets[-1]) / "artifact-int8.check.npz"
                    for frames in budgets:
                        d = run_dir(out, label, method, frames)
                        if (d / COMMON).exists() or not (d / "artifact-int8" / "manifest.json").exists():
                            continue
                        cmd = [compile_bin, "verify", d / "artifact-int8", "--windows", windows]
                        cmd += ["--golden", art.parent / "golden.npz", "--json"]
                        r = subprocess.run([str(c) for c in cmd], env=env, cwd=REPO, capture_output=True, text=True)
                        if r.returncode not in (0, 3):
                            raise SystemExit(f"verify {d}: exit {r.returncode}\n{r.stderr}")
                        (d / COMMON).write_text(r.stdout)
    md, rows = table(out, labels, methods, budgets)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(md)
    (out / "table.json").write_text(json.dumps(rows, indent=2) + "\n")
    print(md, end="")


if __name__ == "__main__":
    main()
