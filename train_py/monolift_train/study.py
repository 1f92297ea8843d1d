"""The paper's studies as one command each: train, compile and evaluate every variant with
the same data, the same training seeds and the same unseen evaluation episodes.

``ablation`` (paper Figure 5a): full TriKD, w/o spatial, w/o temporal, w/o action, and
w/o TriKD (the RGB-only student). ``transfer`` (Figure 5b): an RT-1-style discretised head
(``model.head = "discrete"``) alone and with the spatial and temporal distillation.
``rgbd``: the RGB+Depth baseline (the teacher alone, ``loss.variant = "rgbd"``, deployed as
an ``rgbd-sensor`` artifact that gets the simulator's depth with every frame) beside
MonoLift and RGB-only. ``depth-quality`` (Figure 5c): MonoLift trained on heatmaps from
simulator depth and from Depth Anything V2 vits / vitb / vitl, for the variants whose local
weights exist under ``--depth-weights DIR`` (``DIR/vits`` ...); the others are skipped and
listed as such in the results. Each (variant, seed) is one ``monolift-compile build``
into ``OUT/<variant>-seed<S>/`` with ``--set`` overrides, then the closed-loop evaluator on
its artifact. The demonstrations are fixed (``data.seed`` = the config's), so seeds vary
only the training; evaluation episodes come from the same seed for every run. Both
stages resume, so an interrupted study continues where it stopped.

Results: ``OUT/study.json`` and ``OUT/study.md`` (per variant: pooled success with a 95%
Wilson interval, the seed-level averages beside it, per task), ``OUT/study.png``, and one
appended row per study in ``results/log.jsonl`` (``MONOLIFT_RESULTS_LOG`` overrides; command,
config hash, git commit, summary).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from . import config as config_mod
from .evaluate import evaluate, wilson

REPO = Path(__file__).resolve().parents[2]

STUDIES: dict[str, list[tuple[str, list[str]]]] = {
    "ablation": [
        ("trikd", []),
        ("wo-spatial", ["loss.spatial=false"]),
        ("wo-temporal", ["loss.temporal=false"]),
        ("wo-action", ["loss.action=false"]),
        ("rgb-only", ["loss.variant=rgb-only"]),
    ],
    # paper Figure 5b: TriKD's spatial and temporal branches on another policy family, an
    # RT-1-style discretised head (per-dimension bins, cross-entropy); no action branch.
    "transfer": [
        ("rt1", ["loss.variant=rgb-only", "model.head=discrete"]),
        ("rt1-trikd", ["model.head=discrete", "loss.action=false"]),
    ],
    # The RGB+Depth baseline needs depth at inference: the build packages it for sensor
    # depth and the evaluator sends the simulator's depth with each frame.
    "rgbd": [
        ("trikd", []),
        ("rgb-only", ["loss.variant=rgb-only"]),
        ("rgbd", ["loss.variant=rgbd"]),
    ],
    # paper Figure 5c; the estimator variants are added by ``depth_quality_table``.
    "depth-quality": [
        ("depth-sim", ["data.depth_source=sim"]),
    ],
}
DEPTH_VARIANTS = ("vits", "vitb", "vitl")
LABELS = {"trikd": "MonoLift (TriKD)", "wo-spatial": "w/o spatial", "wo-temporal": "w/o temporal",
          "wo-action": "w/o action", "rgb-only": "w/o TriKD (RGB-only)",
          "rt1": "RT-1 head", "rt1-trikd": "RT-1 head + spatial + temporal",
          "rgbd": "RGB+Depth (depth at inference)", "depth-sim": "simulator depth",
          **{f"depth-{v}": f"Depth Anything V2 {v}" for v in DEPTH_VARIANTS}}


class StudyError(RuntimeError):
    pass


def _git_commit() -> str:
    r = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True)
    dirty = subprocess.run(["git", "status", "--porcelain"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    return (r.stdout.strip() or "unknown") + ("-dirty" if dirty else "")


def depth_quality_table(depth_weights: Path | None) -> tuple[list[tuple[str, list[str]]], dict[str, str]]:
    """Simulator depth, then each Depth Anything V2 variant with local weights in
    ``depth_weights/<variant>`` (config.json + model.safetensors); the rest are skipped, with
    the reason."""
    table = list(STUDIES["depth-quality"])
    skipped = {}
    for v in DEPTH_VARIANTS:
        d = Path(depth_weights) / v if depth_weights else None
        if d is not None and (d / "config.json").is_file():
            table.append((f"depth-{v}", [f"data.depth_source=depth-anything-v2:{d.resolve()}"]))
        else:
            skipped[f"depth-{v}"] = (f"no local weights at {d}" if d is not None else
                                     "no --depth-weights DIR given") + " (weights are never downloaded)"
    return table, skipped


def run_study(name: str, config_path: str, out: Path, seeds: list[int], episodes: int,
              variants: list[str] | None = None, sets: list[str] | None = None,
              compiler: str | None = None, runtime: str | None = None, workers: int | None = None,
              log: Path | None = None, depth_weights: Path | None = None) -> dict:
    if name not in STUDIES:
        raise StudyError(f"unknown study {name!r}; known: {sorted(STUDIES)}")
    table, skipped = STUDIES[name], {}
    if name == "depth-quality":
        table, skipped = depth_quality_table(depth_weights)
        for v, why in skipped.items():
            print(f"== study {name}: skipping {v}: {why}", flush=True)
    elif depth_weights:
        raise StudyError(f"--depth-weights is for the depth-quality study, not {name!r}")
    if variants:
        unknown = [v for v in variants if v not in dict(table)]
        if unknown:
            raise StudyError(f"{name}: unknown variants {unknown}; known: {[v for v, _ in table]}")
        table = [(v, s) for v, s in table if v in variants]
    if not seeds:
        raise StudyError("give at least one training seed (--seeds 0,1,2)")
    base = config_mod.override(config_mod.load(config_path), sets or [])
    common = list(sets or []) + [f"data.seed={base.data_seed}"]
    compiler = compiler or str(REPO / "target/release/monolift-compile")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    runs = []
    for v, vsets in table:
        for s in seeds:
            d = out / f"{v}-seed{s}"
            all_sets = common + vsets + [f"train.seed={s}"]
            print(f"== study {name}: {v} seed {s} ({time.time() - t0:.0f} s so far) -> {d}", flush=True)
            cmd = [compiler, "build", "--config", str(config_path), "--out", str(d)]
            for a in all_sets:
                cmd += ["--set", a]
            r = subprocess.run(cmd, cwd=REPO)
            if r.returncode:
                raise StudyError(f"{v} seed {s}: build failed (exit {r.returncode}): {' '.join(cmd)}")
            # Evaluate with the base config: the same episodes for every variant and seed.
            res = evaluate(d / "artifact", base, d / "eval", episodes, runtime=runtime, workers=workers)
            runs.append({"variant": v, "seed": s, "sets": all_sets, "average": res["average"],
                         "per_task": {t: x["rate"] for t, x in res["per_task"].items()},
                         "successes": {t: [x["success"], x["episodes"]] for t, x in res["per_task"].items()}})
    summary = summarise(runs, [v for v, _ in table])
    result = {"study": name, "config": str(config_path), "config_sha256": base.sha256(), "seeds": seeds,
              "episodes_per_task": episodes, "tasks": base.data.tasks, "runs": runs, "summary": summary,
              "skipped": skipped,
              "git_commit": _git_commit(), "seconds": round(time.time() - t0)}
    (out / "study.json").write_text(json.dumps(result, indent=2))
    (out / "study.md").write_text(markdown(result))
    plot(result, out / "study.png")
    log = Path(log or os.environ.get("MONOLIFT_RESULTS_LOG") or REPO / "results/log.jsonl")
    log.parent.mkdir(parents=True, exist_ok=True)
    row = {"time": time.strftime("%Y-%m-%dT%H:%M:%S"), "study": name, "command": " ".join(sys.argv),
           "config": str(config_path), "config_sha256": base.sha256(), "git_commit": result["git_commit"],
           "out": str(out), "summary": {v: {"pooled": x["pooled"], "ci95": x["ci95"], "seed_rates": x["seed_rates"]}
                                        for v, x in summary.items()}, "skipped": skipped}
    with open(log, "a") as f:
        f.write(json.dumps(row) + "\n")
    return result


def summarise(runs: list[dict], order: list[str]) -> dict:
    """Per variant: pooled success over seeds and tasks (Wilson interval), seed-level means."""
    out = {}
    for v in order:
        rs = [r for r in runs if r["variant"] == v]
        k = sum(s for r in rs for s, _ in r["successes"].values())
        n = sum(m for r in rs for _, m in r["successes"].values())
        seed_rates = [r["average"]["rate"] for r in rs]
        tasks = sorted({t for r in rs for t in r["per_task"]})
        out[v] = {"pooled": k / n if n else 0.0, "ci95": list(wilson(k, n)), "success": k, "episodes": n,
                  "seed_rates": seed_rates, "seed_mean": float(np.mean(seed_rates)) if rs else 0.0,
                  "seed_std": float(np.std(seed_rates)) if rs else 0.0,
                  "per_task": {t: float(np.mean([r["per_task"][t] for r in rs])) for t in tasks}}
    return out


def markdown(r: dict) -> str:
    s = r["summary"]
    tasks = sorted({t for v in s.values() for t in v["per_task"]})
    lines = [f"Study `{r['study']}` on `{r['config']}` (config {r['config_sha256'][:12]}, commit {r['git_commit'][:12]}); "
             f"seeds {r['seeds']}, {r['episodes_per_task']} episodes per task and seed.", "",
             "| variant | pooled success (95% CI) | per seed | " + " | ".join(tasks) + " |",
             "| --- | --- | --- | " + " | ".join("---" for _ in tasks) + " |"]
    for v, x in s.items():
        lo, hi = x["ci95"]
        lines.append(f"| {LABELS.get(v, v)} | {x['success']}/{x['episodes']} = {x['pooled']:.0%} ({lo:.0%}–{hi:.0%}) | "
                     + ", ".join(f"{q:.0%}" for q in x["seed_rates"]) + " | "
                     + " | ".join(f"{x['per_task'][t]:.0%}" for t in tasks) + " |")
    for v, why in r.get("skipped", {}).items():
        lines.append(f"| {LABELS.get(v, v)} | not run: {why} | | " + " | ".join("" for _ in tasks) + " |")
    return "\n".join(lines) + "\n"


def plot(r: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = r["summary"]
    names = list(s)
    fig, ax = plt.subplots(figsize=(1.6 * len(names) + 2, 3.6))
    x = np.arange(len(names))
    vals = [s[v]["pooled"] for v in names]
    err = np.array([[s[v]["pooled"] - s[v]["ci95"][0] for v in names], [s[v]["ci95"][1] - s[v]["pooled"] for v in names]])
    ax.bar(x, vals, yerr=err, capsize=4, color=["#d6532b"] + ["#4c72b0"] * (len(names) - 1))
    for i, v in enumerate(names):
        ax.scatter([i] * len(s[v]["seed_rates"]), s[v]["seed_rates"], color="k", s=12, zorder=3)
    ax.set_xticks(x, [LABELS.get(v, v) for v in names], rotation=15)
    ax.set_ylim(0, 1)
    ax.set_ylabel("success rate")
    ax.set_title(f"{r['study']}: pooled success, 95% CI; dots: seeds")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
