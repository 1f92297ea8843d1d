"""Which calibration method keeps int8 closest to float32? Each given float32 student artifact
is quantised (`monolift-compile quantize`) once per activation-range method (minmax,
percentile, entropy), every other setting at its default except the check windows, and the
verify figures quantize prints for each backend (max and mean |diff| of the action mean and
std, streaming and full window, on windows the calibration did not see) are tabulated side by
side, with whether verify packaged the graphs and how long quantize took.

usage: .venv/bin/python benches/calibration_methods.py --artifacts DIR[,DIR...]
       [--config models/reduced.toml] [--out out/calibration] [--methods minmax,percentile,entropy]
       [--check-windows 64] [--table-only]

Each artifact is labelled by its parent directory's name (out/precision/trikd-seed0/artifact:
trikd-seed0). Resumable: a (label, method) pair with OUT/LABEL/METHOD/verify.txt is not run
again. Writes OUT/table.md and OUT/table.json. Needs monolift-compile built with the `ort`
feature for the ort graphs; ORT_DYLIB_PATH defaults to the onnxruntime of .venv.
"""

import argparse
import json
import re
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benches"))

from precision_closed_loop import VERIFY_LINE, environment, sh  # noqa: E402

METHODS = "minmax,percentile,entropy"
VERIFY = "verify.txt"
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


def table(out: Path, labels: list[str], methods: list[str]) -> tuple[str, list[dict]]:
    rows = []
    for label in labels:
        for method in methods:
            f = out / label / method / VERIFY
            if not f.exists():
                continue
            r = read_verify(f)
            rows.append(
                {"artifact": label, "method": method, "packaged": r["packaged"], "seconds": r["seconds"]}
                | {f"{b} {o}": list(v) for (b, o), v in sorted(r["checks"].items())}
            )
    backends = sorted({k.split(" ", 1)[0] for r in rows for k in r if k.endswith(OUTPUTS)})
    cols = [f"{b} {o}" for b in backends for o in OUTPUTS]
    lines = [
        "| artifact | method | "
        + " | ".join(f"{c}: max (mean) abs diff" for c in cols)
        + " | packaged (verify) | quantize s |",
        "| --- | --- | " + " | ".join("---" for _ in cols) + " | --- | --- |",
    ]
    for r in rows:
        cells = [f"{r[c][0]:.4f} ({r[c][1]:.4f})" if c in r else "" for c in cols]
        pk = "yes" if r["packaged"] else "no (exit 3)"
        secs = f"{r['seconds']:.0f}" if r["seconds"] is not None else ""
        lines.append(f"| {r['artifact']} | {r['method']} | " + " | ".join(cells) + f" | {pk} | {secs} |")
    return "\n".join(lines) + "\n", rows


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--artifacts", required=True, help="float32 student artifact directories, comma-separated")
    p.add_argument("--config", default="models/reduced.toml", help="its data.path is the calibration set")
    p.add_argument("--out", default="out/calibration")
    p.add_argument("--methods", default=METHODS)
    p.add_argument("--check-windows", type=int, default=64)
    p.add_argument("--table-only", action="store_true", help="write the table of what is there; run nothing")
    a = p.parse_args()
    out = Path(a.out) if Path(a.out).is_absolute() else REPO / a.out
    arts = [Path(x) if Path(x).is_absolute() else REPO / x for x in a.artifacts.split(",") if x]
    labels = [d.parent.name for d in arts]
    if len(set(labels)) != len(labels):
        raise SystemExit(f"--artifacts: two share a parent directory name ({labels}); labels must differ")
    methods = [m for m in a.methods.split(",") if m]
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
                d = out / label / method
                if (d / VERIFY).exists():
                    continue
                d.mkdir(parents=True, exist_ok=True)
                t0 = time.perf_counter()
                r = sh(
                    [compile_bin, "quantize", art, "-o", d / "artifact-int8", "--calibration", calibration]
                    + ["--method", method, "--check-windows", a.check_windows],
                    env,
                    refusable=True,
                )
                secs = time.perf_counter() - t0
                lines = [x for x in r.stderr.splitlines() if x.startswith(("[quantize] int8", "error:"))]
                (d / VERIFY).write_text("\n".join(lines + [f"rc {r.returncode}", f"seconds {secs:.1f}"]) + "\n")
    md, rows = table(out, labels, methods)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(md)
    (out / "table.json").write_text(json.dumps(rows, indent=2) + "\n")
    print(md, end="")


if __name__ == "__main__":
    main()
