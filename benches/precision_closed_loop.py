"""Issue 18's closed-loop check: does quantisation change what the policy does? The reduced
protocol's TriKD and RGB-only artifacts of one training seed, each as packaged (float32) and
quantised (`monolift-compile quantize`, calibrated on the training demonstrations: the config's,
the same for every training seed), driven
through `monolift-run` on each backend over the same evaluation episodes. Success of each
low-precision run is set against the 95% Wilson interval of the float32 run of its backend
(of tract where float32 was not run on it), and the episodes are paired: how many flipped
from success to failure and back (float32 on ort against float32 on tract gives the same
figures for the backends' rounding alone).

Precisions: `int8` (the default quantisation: S8S8 onnxruntime graphs, tract's QLinear graphs),
`int8u8` (onnxruntime graphs with uint8 activations, `--ort-activations u8`; tract's graphs are
the same as int8's), `bf16` (tract only: the float32 graphs with bf16 products, `--precision
bf16`).

usage: .venv/bin/python benches/precision_closed_loop.py [--config models/reduced.toml]
       [--out out/precision] [--seed 0] [--episodes 25] [--variants trikd,rgb-only]
       [--runs fp32:tract,fp32:ort,int8:tract,int8:ort] [--table-only] [--no-build] [--tolerance T]

Resumable: `monolift-compile build` skips its finished stages, a quantised artifact already
there is kept, and `eval` keeps the finished episodes of the same artifact. A quantisation that
verify refuses (exit 3: a graph over the tolerance) is a result too: its figures go to
OUT/VARIANT-seedS/quantize-refused.txt (int8; quantize-refused-PRECISION.txt for the others) and
into the table, and that variant's runs at that precision are skipped. Writes OUT/table.md and
OUT/table.json. The ort runs need monolift-run and monolift-compile built with the `ort`
feature; ORT_DYLIB_PATH defaults to the onnxruntime of .venv.
"""

import argparse
import json
import os
import re
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "train_py"))

from monolift_train.evaluate import wilson  # noqa: E402

RUNS = "fp32:tract,fp32:ort,int8:tract,int8:ort"
# precision -> (its artifact directory, quantize's options, the file a refusal is written to)
PRECISIONS = {
    "int8": ("artifact-int8", [], "quantize-refused.txt"),
    "int8u8": ("artifact-int8u8", ["--ort-activations", "u8"], "quantize-refused-int8u8.txt"),
    "bf16": ("artifact-bf16", ["--precision", "bf16"], "quantize-refused-bf16.txt"),
}


def environment() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO / "train_py")
    env.setdefault("MUJOCO_GL", "egl")
    env.setdefault("MONOLIFT_PYTHON_BIN", str(REPO / ".venv/bin/python"))
    if "ORT_DYLIB_PATH" not in env:
        libs = sorted((REPO / ".venv/lib").glob("python3*/site-packages/onnxruntime/capi/libonnxruntime.so.1.*"))
        if libs:
            env["ORT_DYLIB_PATH"] = str(libs[0])
    return env


REFUSED = "quantize-refused.txt"
# quantize's verify lines: "[quantize] int8 tract   streaming mean      max |diff| 6.354e-2  q95 3.1e-2  ..."
# (bf16 for a bf16 quantisation; the gate's quantile and its figure since the quantile gate;
# before it, the max was gated)
VERIFY_LINE = re.compile(
    r"^\[quantize\] (?:int8|bf16) (\w+)\s+(.+?)\s+max \|diff\| (\S+)\s+(?:(q[\d.]+|max) (\S+)\s+)?.*\s(ok|FAILED)$"
)


def sh(cmd: list, env: dict, refusable: bool = False) -> subprocess.CompletedProcess:
    """Run CMD; with REFUSABLE, exit 3 (nothing packaged) is returned with its stderr, not raised."""
    cmd = [str(c) for c in cmd]
    print("+ " + " ".join(cmd), file=sys.stderr, flush=True)
    if not refusable:
        return subprocess.run(cmd, check=True, env=env, cwd=REPO)
    r = subprocess.run(cmd, env=env, cwd=REPO, stderr=subprocess.PIPE, text=True)
    sys.stderr.write(r.stderr)
    if r.returncode not in (0, 3):
        raise subprocess.CalledProcessError(r.returncode, cmd, stderr=r.stderr)
    return r


def refusal(run_dir: Path, name: str = REFUSED) -> dict:
    """backend -> {"max": largest max |diff| of its checks, "gated": largest gate statistic
    (None for lines of the max gate), "gate": its label, "over": whether any check was over
    the tolerance}, from the verify lines of a refused quantisation; {} if none was refused."""
    f = run_dir / name
    if not f.exists():
        return {}
    out = {}
    for line in f.read_text().splitlines():
        m = VERIFY_LINE.match(line.strip())
        if m:
            backend, diff, label, gated, failed = m.group(1), float(m.group(3)), m.group(4), m.group(5), m.group(6)
            r = out.setdefault(backend, {"max": 0.0, "gated": None, "gate": label or "max", "over": False})
            r["max"] = max(r["max"], diff)
            if gated is not None:
                r["gated"] = max(r["gated"] or 0.0, float(gated))
            r["over"] = r["over"] or failed == "FAILED"
    return out


def episodes(run_dir: Path) -> dict:
    """(task, episode) -> success of the finished episodes in an eval directory."""
    log = run_dir / "episodes.jsonl"
    if not log.exists():
        return {}
    rows = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    return {(r["task"], r["episode"]): bool(r["success"]) for r in rows if not r.get("error")}


def verify_error(artifact: Path, backend: str) -> tuple[float | None, float | None, str]:
    """The largest max |diff| of the action mean (streaming or full window) that quantize
    recorded for BACKEND, the largest gate statistic of those checks (None for a manifest of
    the max gate) and the gate's label (q95, max)."""
    try:
        m = json.loads((artifact / "manifest.json").read_text())
    except OSError:
        return None, None, "max"
    q = m.get("quantization") or {}
    checks = [c for c in q.get("checks", []) if c["backend"] == backend and c["output"].endswith("mean")]
    quantile = q.get("gate_quantile")
    label = "max" if quantile is None or quantile >= 1 else f"q{quantile * 100:g}"
    gated = [c["quantile_abs_diff"] for c in checks if c.get("quantile_abs_diff") is not None]
    return (
        max(c["max_abs_diff"] for c in checks) if checks else None,
        max(gated) if gated else None,
        label,
    )


def verify_cell(r: dict) -> str:
    """'0.0635' (the max gate), or '0.0635 (q95 0.0310)'."""
    if r.get("verify_max_abs_diff") is None:
        return ""
    cell = f"{r['verify_max_abs_diff']:.4f}"
    if r.get("verify_gated") is not None:
        cell += f" ({r['gate']} {r['verify_gated']:.4f})"
    return cell


def compare(reference: dict, other: dict) -> dict:
    """Success of OTHER against the Wilson interval of REFERENCE, on the episodes both ran."""
    both = sorted(set(reference) & set(other))
    k_ref = sum(reference[e] for e in both)
    k = sum(other[e] for e in both)
    n = len(both)
    lo, hi = wilson(k_ref, n)
    return {
        "episodes": n,
        "reference_success": k_ref,
        "success": k,
        "reference_ci95": [lo, hi],
        "inside": n > 0 and lo <= k / n <= hi,
        "lost": sum(reference[e] and not other[e] for e in both),
        "gained": sum(other[e] and not reference[e] for e in both),
    }


def table(out: Path, variants: list[str], seed: int, runs: list[tuple[str, str]]) -> tuple[str, list[dict]]:
    rows = []
    for v in variants:
        d = out / f"{v}-seed{seed}"
        done = {(p, b): episodes(d / f"eval-{p}-{b}") for p, b in runs}
        refused = {
            p: refusal(d, PRECISIONS[p][2]) for p in PRECISIONS if not (d / PRECISIONS[p][0] / "manifest.json").exists()
        }
        for p, b in runs:
            eps = done[(p, b)]
            if refused.get(p):
                r = refused[p].get(b, {"max": None, "gated": None, "gate": "max", "over": False})
                rows.append(
                    {"variant": v, "seed": seed, "precision": p, "backend": b, "not_packaged": True}
                    | {"verify_max_abs_diff": r["max"], "verify_gated": r["gated"], "gate": r["gate"]}
                    | {"over_tolerance": r["over"]}
                )
                continue
            k, n = sum(eps.values()), len(eps)
            lo, hi = wilson(k, n)
            tasks = sorted({t for t, _ in eps})
            row = {
                "variant": v,
                "seed": seed,
                "precision": p,
                "backend": b,
                "success": k,
                "episodes": n,
                "ci95": [lo, hi],
                "per_task": {t: sum(s for (tt, _), s in eps.items() if tt == t) for t in tasks},
            }
            worst, gated, gate = verify_error(d / PRECISIONS[p][0], b) if p != "fp32" else (None, None, "max")
            row |= {"verify_max_abs_diff": worst, "verify_gated": gated, "gate": gate}
            # a low-precision run against the float32 run of its backend (of tract if float32
            # was not run on it); float32 on ort against float32 on tract (how often the
            # backends' rounding alone flips an episode)
            if p != "fp32":
                ref_backend = b if done.get(("fp32", b)) else "tract"
            else:
                ref_backend = "tract" if b != "tract" else None
            ref = done.get(("fp32", ref_backend)) if ref_backend else None
            if ref:
                row["against"] = {"reference": f"fp32 {ref_backend}"} | compare(ref, eps)
            rows.append(row)
    lines = [
        "| variant | precision | backend | success | 95% Wilson | per task | verify: max abs diff of the mean "
        "(the gate's statistic) "
        "| against its reference (int8, bf16: fp32 on its backend; fp32 ort: fp32 tract): inside the reference's "
        "interval? successes lost / gained, same episodes |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        if r.get("not_packaged"):
            ver = verify_cell(r)
            why = "over the tolerance" if r["over_tolerance"] else "within, but another backend's was not"
            lines.append(
                f"| {r['variant']} seed {r['seed']} | {r['precision']} | {r['backend']} | not packaged: verify refused it "
                f"(this backend {why}) | | | {ver} | |"
            )
            continue
        n = r["episodes"]
        rate = f"{r['success']}/{n} = {r['success'] / n:.0%}" if n else "—"
        ci = f"{r['ci95'][0]:.0%}–{r['ci95'][1]:.0%}" if n else "—"
        per = ", ".join(f"{t.removesuffix('-v3')} {s}" for t, s in r["per_task"].items())
        ver = verify_cell(r)
        c = r.get("against")
        against = f"{'yes' if c['inside'] else 'NO'}; {c['lost']} / {c['gained']}" if c else ""
        lines.append(
            f"| {r['variant']} seed {r['seed']} | {r['precision']} | {r['backend']} | {rate} | {ci} | {per} | {ver} | {against} |"
        )
    return "\n".join(lines) + "\n", rows


def data_command(python, config, data_seed: int) -> list:
    """`monolift_train data` of CONFIG's demonstrations at DATA_SEED: kept when the file holds them."""
    return [python, "-m", "monolift_train", "data", "--config", config, "--set", f"data.seed={data_seed}"]


def build_command(compile_bin, config, d, variant: str, seed: int, data_seed: int) -> list:
    """`monolift-compile build` of VARIANT at training seed SEED into D, the demonstrations pinned
    to DATA_SEED. Without the pin a config with no `data.seed` takes `train.seed`, and seed 1's
    build would collect other demonstrations into the same file: the seeds would train on
    different demonstrations and every later quantisation would calibrate on the last written."""
    return [compile_bin, "build", "--config", config, "--out", d] + [
        "--set",
        f"loss.variant={variant}",
        "--set",
        f"train.seed={seed}",
        "--set",
        f"data.seed={data_seed}",
    ]


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="models/reduced.toml")
    p.add_argument("--out", default="out/precision")
    p.add_argument("--seed", type=int, default=0, help="training seed")
    p.add_argument("--episodes", type=int, default=25, help="evaluation episodes per task")
    p.add_argument("--variants", default="trikd,rgb-only")
    p.add_argument("--runs", default=RUNS, help="PRECISION:BACKEND pairs")
    p.add_argument("--table-only", action="store_true", help="write the table of what is there; run nothing")
    p.add_argument(
        "--tolerance",
        type=float,
        default=None,
        help="quantize's --tolerance (default: its own); e.g. 1 to drive a student the gate refuses",
    )
    p.add_argument(
        "--no-build",
        action="store_true",
        help="use OUT/VARIANT-seedS/artifact as it is (a rebuilt compiler would repackage it, and a "
        "copied directory without its build stamps would rebuild from the data up)",
    )
    a = p.parse_args()
    out = (REPO / a.out) if not Path(a.out).is_absolute() else Path(a.out)
    variants = [v for v in a.variants.split(",") if v]
    runs = []
    for r in a.runs.split(","):
        prec, _, backend = r.partition(":")
        if prec not in ("fp32", *PRECISIONS) or backend not in ("tract", "ort"):
            raise SystemExit(f"--runs: {r!r} is not PRECISION:BACKEND (fp32|{'|'.join(PRECISIONS)} : tract|ort)")
        if prec == "bf16" and backend == "ort":
            raise SystemExit("--runs: bf16:ort: onnxruntime has no bf16 CPU kernels (bf16 artifacts are tract's)")
        runs.append((prec, backend))
    if not a.table_only:
        from monolift_train.config import load
        from monolift_train.paths import resolve

        cfg = load(a.config)
        calibration = resolve(cfg.data.path)
        env = environment()
        compile_bin, python = REPO / "target/release/monolift-compile", REPO / ".venv/bin/python"
        # Every training seed trains on the config's demonstrations (as `study ablation` does),
        # and quantize calibrates on that file: collect it (again, if another collection has
        # been written over it) before anything reads it.
        sh(data_command(python, a.config, cfg.data_seed), env)
        for v in variants:
            d = out / f"{v}-seed{a.seed}"
            if a.no_build:
                if not (d / "artifact" / "manifest.json").exists():
                    raise SystemExit(f"--no-build: {d / 'artifact'} is not an artifact")
            else:
                sh(build_command(compile_bin, a.config, d, v, a.seed, cfg.data_seed), env)
            for prec, (art_name, options, refused_name) in PRECISIONS.items():
                art = d / art_name
                if not any(p == prec for p, _ in runs) or (art / "manifest.json").exists():
                    continue
                backends = sorted({b for p, b in runs if p == prec})
                r = sh(
                    [compile_bin, "quantize", d / "artifact", "-o", art, "--calibration", calibration]
                    + ["--backends", ",".join(backends), *options]
                    + (["--tolerance", a.tolerance] if a.tolerance is not None else []),
                    env,
                    refusable=True,
                )
                if r.returncode == 3:
                    keep = ("[quantize] int8", "[quantize] bf16", "error:")
                    lines = [x for x in r.stderr.splitlines() if x.startswith(keep)]
                    (d / refused_name).write_text("\n".join(lines) + "\n")
                    print(f"{v} seed {a.seed}: {prec} not packaged (verify refused it); its {prec} runs are skipped")
                else:
                    (d / refused_name).unlink(missing_ok=True)
            for prec, backend in runs:
                art = d / PRECISIONS[prec][0] if prec != "fp32" else d / "artifact"
                if prec != "fp32" and not (art / "manifest.json").exists():
                    continue
                sh(
                    [python, "-m", "monolift_train", "eval", "--config", a.config, "--artifact", art]
                    + ["--episodes", a.episodes, "--backend", backend, "--out", d / f"eval-{prec}-{backend}"],
                    env,
                )
    md, rows = table(out, variants, a.seed, runs)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(md)
    (out / "table.json").write_text(json.dumps(rows, indent=2))
    print(md)


if __name__ == "__main__":
    main()
