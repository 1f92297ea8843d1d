"""The paper's studies as one command each: train, compile and evaluate every variant with
the same data, the same training seeds and the same unseen evaluation episodes.

``ablation`` (paper Figure 5a): full TriKD, w/o spatial, w/o temporal, w/o action, and
w/o TriKD (the RGB-only student). ``transfer`` (Figure 5b): an RT-1-style discretised head
(``model.head = "discrete"``) alone and with the spatial and temporal distillation.
``hard`` (issue 16's pre-registered study, ``models/hard.toml``): RGB-only, RGB+Depth,
TriKD and ``joint`` (teacher and student trained together, every distillation weight 0:
the control that tells "joint training" from "distillation"; also in ``ablation``).
``pilot``: the hard protocol's task choice, RGB-only alone on a seed kept out of every
table (:func:`run_pilot`). ``rgbd``: the RGB+Depth baseline (the teacher alone, ``loss.variant = "rgbd"``, deployed as
an ``rgbd-sensor`` artifact that gets the simulator's depth with every frame) beside
MonoLift and RGB-only. ``depth-quality`` (Figure 5c): MonoLift trained on heatmaps from
simulator depth and from Depth Anything V2 vits / vitb / vitl, for the variants whose local
weights exist under ``--depth-weights DIR`` (``DIR/vits`` ...); the others are skipped and
listed as such in the results. Each (variant, seed) is one ``monolift-compile build``
into ``OUT/<variant>-seed<S>/`` with ``--set`` overrides, then the closed-loop evaluator on
its artifact. The demonstrations are fixed (``data.seed`` = the config's), so seeds vary
only the training; evaluation episodes come from the same seed for every run. Both
stages resume, so an interrupted study continues where it stopped.

A study's protocol (config, seeds, episodes, variants, overrides) is written to
``OUT/protocol.json`` when it starts; resuming it with another protocol is refused, naming
what changed. Every run records the commit it was trained from and whether the tree was
clean (``run/provenance.json``); a table of runs from several commits or a dirty tree is
refused unless ``allow_mixed``, and then says so.

Results: ``OUT/study.json`` and ``OUT/study.md`` (per variant: pooled success with a 95%
Wilson interval, the seed-level averages beside it, per task; then each variant against
RGB-only, and TriKD against ``joint``, as paired differences over seeds with a t-interval,
a seeds-then-episodes bootstrap and an exact McNemar test: :mod:`.stats`),
``OUT/study.png``, and one appended row per study in ``results/log.jsonl``
(``MONOLIFT_RESULTS_LOG`` overrides; command, config hash, commits, each run's checkpoint
and artifact sha256, summary).

Why one file of ~700 lines: a pre-registered study runs from a frozen commit, and
``scripts/study_units.py`` calls that commit's ``build_and_evaluate``, ``summarise``,
``paired``, ``decide``, ``markdown`` and ``plot`` by these names here; the statistics
themselves live in :mod:`.stats`.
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
from . import stats
from .evaluate import evaluate, wilson
from .paths import REPO
from .provenance import git_state, sha256_file

JOINT = ["loss.spatial=false", "loss.temporal=false", "loss.action=false"]
RGBD_RUN = "{rgbd-run}"
"""In a variant's overrides: the checkpoint of the same seed's ``rgbd`` run of this study
(``OUT/rgbd-seed<S>/run/last.pt``), which the table builds first."""
STUDIES: dict[str, list[tuple[str, list[str]]]] = {
    "ablation": [
        ("trikd", []),
        ("wo-spatial", ["loss.spatial=false"]),
        ("wo-temporal", ["loss.temporal=false"]),
        ("wo-action", ["loss.action=false"]),
        ("rgb-only", ["loss.variant=rgb-only"]),
        ("joint", JOINT),
    ],
    # issue 16: does TriKD beat RGB-only where depth matters (models/hard.toml)?
    "hard": [
        ("rgb-only", ["loss.variant=rgb-only"]),
        ("rgbd", ["loss.variant=rgbd"]),
        ("trikd", []),
        ("joint", JOINT),
    ],
    # issue 16 item 8, exploratory (fresh seeds, never the pre-registered table): TriKD from
    # a teacher trained first (the rgbd run of the same seed) and then frozen.
    "frozen-teacher": [
        ("rgb-only", ["loss.variant=rgb-only"]),
        ("rgbd", ["loss.variant=rgbd"]),
        ("trikd-frozen", [f"loss.teacher_checkpoint={RGBD_RUN}"]),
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
LABELS = {
    "trikd": "MonoLift (TriKD)",
    "wo-spatial": "w/o spatial",
    "wo-temporal": "w/o temporal",
    "wo-action": "w/o action",
    "rgb-only": "w/o TriKD (RGB-only)",
    "rt1": "RT-1 head",
    "rt1-trikd": "RT-1 head + spatial + temporal",
    "rgbd": "RGB+Depth (depth at inference)",
    "joint": "joint, no distillation",
    "trikd-frozen": "TriKD from a frozen teacher",
    "depth-sim": "simulator depth",
    **{f"depth-{v}": f"Depth Anything V2 {v}" for v in DEPTH_VARIANTS},
}


class StudyError(RuntimeError):
    pass


def _git_commit() -> str:
    g = git_state(REPO)
    return g["commit"] + ("" if g["clean"] else "-dirty")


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
            skipped[f"depth-{v}"] = (
                f"no local weights at {d}" if d is not None else "no --depth-weights DIR given"
            ) + " (weights are never downloaded)"
    return table, skipped


def _lock_protocol(out: Path, protocol: dict) -> None:
    """Write OUT/protocol.json, or check that a resumed study keeps it."""
    path = out / "protocol.json"
    if path.exists():
        old, new = json.loads(path.read_text()), dict(protocol)
        for p in (old, new):  # keys added since, at their defaults, are not a change (as a training resume)
            if isinstance(p.get("config"), dict):
                try:
                    p["config"] = config_mod.from_dict(p["config"], str(path)).to_dict()
                except config_mod.ConfigError:
                    pass
        if old != new:
            diff = "; ".join(f"{k}: {a!r} -> {b!r}" for k, a, b in config_mod.changed_keys(old, new))
            raise StudyError(
                f"{path}: this study was started with another protocol (changed: {diff}); "
                f"give another --out for a new study"
            )
        return
    path.write_text(json.dumps(protocol, indent=2, sort_keys=True))


def _outcomes(eval_dir: Path, art_id: str, tasks: list[str], episodes: int) -> list[list[int]]:
    """[task][episode] 0/1 of one run's evaluation (its episodes.jsonl, this artifact)."""
    got = {}
    for line in (eval_dir / "episodes.jsonl").read_text().splitlines():
        r = json.loads(line) if line.strip() else None
        if r and r.get("artifact_sha256") == art_id and not r.get("error"):
            got[(r["task"], r["episode"])] = int(bool(r["success"]))
    missing = [(t, k) for t in tasks for k in range(episodes) if (t, k) not in got]
    if missing:
        raise StudyError(f"{eval_dir}: {len(missing)} episodes missing (first {missing[0]})")
    return [[got[(t, k)] for k in range(episodes)] for t in tasks]


def build_and_evaluate(
    config_path,
    d: Path,
    all_sets: list[str],
    eval_cfg,
    episodes: int,
    compiler: str,
    runtime: str | None,
    workers: int | None,
) -> dict:
    """One (variant, seed): ``monolift-compile build`` into ``d`` (resumes), then the closed
    loop on its artifact with ``eval_cfg`` (the same episodes for every run). Returns the
    run's record: rates, per-episode outcomes, provenance and hashes."""
    cmd = [compiler, "build", "--config", str(config_path), "--out", str(d)]
    for a in all_sets:
        cmd += ["--set", a]
    r = subprocess.run(cmd, cwd=REPO)
    if r.returncode:
        raise StudyError(f"{d.name}: build failed (exit {r.returncode}): {' '.join(cmd)}")
    res = evaluate(d / "artifact", eval_cfg, d / "eval", episodes, runtime=runtime, workers=workers)
    manifest = json.loads((d / "artifact/manifest.json").read_text())
    art_id = manifest.get("manifest_sha256") or sha256_file(d / "artifact/manifest.json")
    prov_path = d / "run/provenance.json"
    segments = json.loads(prov_path.read_text())["segments"] if prov_path.exists() else []
    return {
        "sets": all_sets,
        "average": res["average"],
        "per_task": {t: x["rate"] for t, x in res["per_task"].items()},
        "successes": {t: [x["success"], x["episodes"]] for t, x in res["per_task"].items()},
        "outcomes": _outcomes(d / "eval", art_id, list(res["per_task"]), episodes),
        "provenance": segments,
        # no record: trained before runs recorded their commit
        "commit": segments[0]["commit"] if len(segments) == 1 else ("mixed" if segments else "unknown"),
        "clean": bool(segments) and all(x["clean"] for x in segments) and len(segments) == 1,
        "checkpoint_sha256": sha256_file(d / "run/last.pt"),
        "artifact_sha256": art_id,
    }


def provenance_check(runs: list[dict], allow_mixed: bool) -> dict:
    """The commits of a table's runs: one commit and clean trees, else an error (or, with
    ``allow_mixed``, a note that the table says so)."""
    commits = sorted({r["commit"] for r in runs})
    dirty = [f"{r['variant']}-seed{r['seed']}" for r in runs if not r["clean"]]
    mixed = len(commits) > 1 or bool(dirty)
    if mixed and not allow_mixed:
        raise StudyError(
            f"the runs come from {len(commits)} commit(s) {[c[:12] for c in commits]}"
            + (f" and these were trained from a dirty tree or across commits: {dirty}" if dirty else "")
            + "; rebuild them from one clean commit or pass --allow-mixed (the table then says so)"
        )
    return {"commits": commits, "dirty_runs": dirty, "mixed": mixed}


def run_study(
    name: str,
    config_path: str,
    out: Path,
    seeds: list[int],
    episodes: int,
    variants: list[str] | None = None,
    sets: list[str] | None = None,
    compiler: str | None = None,
    runtime: str | None = None,
    workers: int | None = None,
    log: Path | None = None,
    depth_weights: Path | None = None,
    allow_mixed: bool = False,
) -> dict:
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
    _lock_protocol(
        out,
        {
            "study": name,
            "config": base.to_dict(),
            "seeds": seeds,
            "episodes_per_task": episodes,
            "variants": [[v, s] for v, s in table],
            "sets": list(sets or []),
        },
    )
    t0 = time.time()
    runs = []
    for v, vsets in table:
        for s in seeds:
            d = out / f"{v}-seed{s}"
            teacher = (out / f"rgbd-seed{s}" / "run" / "last.pt").resolve()
            if any(RGBD_RUN in a for a in vsets) and not teacher.is_file():
                raise StudyError(
                    f"{v} seed {s} distils from the rgbd run of seed {s}, and {teacher} does not exist; "
                    f"keep the rgbd variant in the study (it is built first)"
                )
            ss = [a.replace(RGBD_RUN, str(teacher)) for a in vsets]
            print(f"== study {name}: {v} seed {s} ({time.time() - t0:.0f} s so far) -> {d}", flush=True)
            # Evaluate with the base config: the same episodes for every variant and seed.
            rec = build_and_evaluate(
                config_path, d, common + ss + [f"train.seed={s}"], base, episodes, compiler, runtime, workers
            )
            runs.append({"variant": v, "seed": s, **rec})
    prov = provenance_check(runs, allow_mixed)
    order = [v for v, _ in table]
    summary = summarise(runs, order)
    result = {
        "study": name,
        "config": str(config_path),
        "config_sha256": base.sha256(),
        "seeds": seeds,
        "episodes_per_task": episodes,
        "tasks": base.data.tasks,
        "runs": runs,
        "summary": summary,
        "paired": paired(runs, order, seeds),
        "provenance": prov,
        "skipped": skipped,
        "git_commit": _git_commit(),
        "seconds": round(time.time() - t0),
    }
    if name == "hard" and all(k in result["paired"] for k in ("rgbd - rgb-only", "trikd - rgb-only", "trikd - joint")):
        result["decision"] = decide(result["paired"])  # only on the whole pre-registered table
    (out / "study.json").write_text(json.dumps(result, indent=2))
    (out / "study.md").write_text(markdown(result))
    plot(result, out / "study.png")
    log = Path(log or os.environ.get("MONOLIFT_RESULTS_LOG") or REPO / "results/log.jsonl")
    log.parent.mkdir(parents=True, exist_ok=True)
    row = {
        "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "study": name,
        "command": " ".join(sys.argv),
        "config": str(config_path),
        "config_sha256": base.sha256(),
        "git_commit": result["git_commit"],
        "run_commits": prov["commits"],
        "mixed": prov["mixed"],
        "out": str(out),
        "summary": {
            v: {"pooled": x["pooled"], "ci95": x["ci95"], "seed_rates": x["seed_rates"]} for v, x in summary.items()
        },
        "paired": {
            k: {"mean": x["mean"], "t95": x["t95"], "bootstrap95": x["bootstrap95"], "mcnemar_p": x["mcnemar"]["p"]}
            for k, x in result["paired"].items()
        },
        "runs": [
            {
                "variant": r["variant"],
                "seed": r["seed"],
                "commit": r["commit"],
                "clean": r["clean"],
                "checkpoint_sha256": r["checkpoint_sha256"],
                "artifact_sha256": r["artifact_sha256"],
            }
            for r in runs
        ],
        "skipped": skipped,
    }
    if "decision" in result:
        row["decision"] = result["decision"]
    with open(log, "a") as f:
        f.write(json.dumps(row) + "\n")
    return result


def paired(runs: list[dict], order: list[str], seeds: list[int]) -> dict:
    """Each variant against RGB-only, and TriKD against joint, where both are in the study:
    ``"<a> - <b>"`` -> :func:`stats.compare` of their [seed, task, episode] outcomes."""
    by = {(r["variant"], r["seed"]): np.asarray(r["outcomes"]) for r in runs}
    pairs = [(v, "rgb-only") for v in order if v != "rgb-only" and "rgb-only" in order]
    if "trikd" in order and "joint" in order:
        pairs.append(("trikd", "joint"))
    return {
        f"{a} - {b}": stats.compare(np.stack([by[(a, s)] for s in seeds]), np.stack([by[(b, s)] for s in seeds]))
        for a, b in pairs
    }


EVIDENCE_AGAINST_MARGIN = 0.05


def decide(p: dict) -> dict:
    """The hard study's pre-registered rule (results/hard-study.md), on the seed-level
    95% t-intervals: precondition, RGB+Depth - RGB-only above 0; evidence for the method,
    TriKD - RGB-only above 0 (stronger if TriKD - joint is too); evidence against, the
    precondition holds and TriKD - RGB-only is below +5 points; else inconclusive."""

    def lo(k):
        return p[k]["t95"][0]

    def hi(k):
        return p[k]["t95"][1]

    pre = lo("rgbd - rgb-only") > 0
    if lo("trikd - rgb-only") > 0:
        verdict = "evidence for the method" + (" (strong: TriKD also beats joint)" if lo("trikd - joint") > 0 else "")
    elif pre and hi("trikd - rgb-only") < EVIDENCE_AGAINST_MARGIN:
        verdict = "evidence against the method"
    else:
        verdict = "inconclusive"
    return {"precondition": pre, "verdict": verdict}


def summarise(runs: list[dict], order: list[str]) -> dict:
    """Per variant: pooled success over seeds and tasks (Wilson interval), seed-level means."""
    out = {}
    for v in order:
        rs = [r for r in runs if r["variant"] == v]
        k = sum(s for r in rs for s, _ in r["successes"].values())
        n = sum(m for r in rs for _, m in r["successes"].values())
        seed_rates = [r["average"]["rate"] for r in rs]
        tasks = sorted({t for r in rs for t in r["per_task"]})
        out[v] = {
            "pooled": k / n if n else 0.0,
            "ci95": list(wilson(k, n)),
            "success": k,
            "episodes": n,
            "seed_rates": seed_rates,
            "seed_mean": float(np.mean(seed_rates)) if rs else 0.0,
            "seed_std": float(np.std(seed_rates)) if rs else 0.0,
            "per_task": {t: float(np.mean([r["per_task"][t] for r in rs])) for t in tasks},
        }
    return out


def markdown(r: dict) -> str:
    s = r["summary"]
    tasks = sorted({t for v in s.values() for t in v["per_task"]})
    lines = [
        f"Study `{r['study']}` on `{r['config']}` (config {r['config_sha256'][:12]}, commit {r['git_commit'][:12]}); "
        f"seeds {r['seeds']}, {r['episodes_per_task']} episodes per task and seed.",
        "",
        "| variant | pooled success (95% CI) | per seed | " + " | ".join(tasks) + " |",
        "| --- | --- | --- | " + " | ".join("---" for _ in tasks) + " |",
    ]
    for v, x in s.items():
        lo, hi = x["ci95"]
        lines.append(
            f"| {LABELS.get(v, v)} | {x['success']}/{x['episodes']} = {x['pooled']:.0%} ({lo:.0%}–{hi:.0%}) | "
            + ", ".join(f"{q:.0%}" for q in x["seed_rates"])
            + " | "
            + " | ".join(f"{x['per_task'][t]:.0%}" for t in tasks)
            + " |"
        )
    for v, why in r.get("skipped", {}).items():
        lines.append(f"| {LABELS.get(v, v)} | not run: {why} | | " + " | ".join("" for _ in tasks) + " |")
    if r.get("paired"):
        lines += [
            "",
            "Paired over training seeds (a seed's success averaged over the tasks; the same episodes): "
            "mean difference, 95% t-interval, seeds-then-episodes bootstrap 95%, exact McNemar test on the "
            "paired episodes.",
            "",
            "| comparison | per seed | mean | t 95% | bootstrap 95% | McNemar (a only / b only, p) |",
            "| --- | --- | --- | --- | --- | --- |",
        ]

        def pts(x):
            return "n/a" if x != x else f"{100 * x:+.1f}"

        for k, x in r["paired"].items():
            m = x["mcnemar"]
            lines.append(
                f"| {k} | " + ", ".join(pts(q) for q in x["per_seed"]) + f" | {pts(x['mean'])} | "
                f"{pts(x['t95'][0])} to {pts(x['t95'][1])} | {pts(x['bootstrap95'][0])} to "
                f"{pts(x['bootstrap95'][1])} | {m['a_only']} / {m['b_only']}, p = {m['p']:.3g} |"
            )
        lines.append("")
        lines.append("Differences in percentage points.")
    if r.get("decision"):
        d = r["decision"]
        lines += [
            "",
            f"Pre-registered rule: precondition (RGB+Depth - RGB-only above 0) "
            f"{'holds' if d['precondition'] else 'fails'}; verdict: **{d['verdict']}**.",
        ]
    prov = r.get("provenance")
    if prov:
        if prov["mixed"]:
            lines += [
                "",
                f"**Mixed provenance** (--allow-mixed): runs from commits {[c[:12] for c in prov['commits']]}"
                + (f"; trained from a dirty tree or across commits: {prov['dirty_runs']}" if prov["dirty_runs"] else "")
                + ".",
            ]
        else:
            lines += ["", f"Every run trained from commit {prov['commits'][0][:12]}, clean tree."]
    return "\n".join(lines) + "\n"


def plot(r: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = r["summary"]
    names = list(s)
    pairs = r.get("paired") or {}
    if pairs:
        fig, (ax, bx) = plt.subplots(
            1,
            2,
            figsize=(1.6 * len(names) + 2 + 1.4 * len(pairs) + 2, 3.6),
            gridspec_kw={"width_ratios": [len(names) + 1, len(pairs) + 1]},
        )
        xs = np.arange(len(pairs))
        for i, (k, x) in enumerate(pairs.items()):
            lo, hi = x["t95"]
            if lo == lo:
                bx.errorbar(
                    [i - 0.1],
                    [x["mean"]],
                    yerr=[[x["mean"] - lo], [hi - x["mean"]]],
                    fmt="o",
                    color="k",
                    capsize=4,
                    label="t 95%" if i == 0 else None,
                )
            blo, bhi = x["bootstrap95"]
            bx.errorbar(
                [i + 0.1],
                [x["mean"]],
                yerr=[[x["mean"] - blo], [bhi - x["mean"]]],
                fmt="s",
                color="#d6532b",
                capsize=4,
                label="bootstrap 95%" if i == 0 else None,
            )
            bx.scatter([i] * len(x["per_seed"]), x["per_seed"], color="#4c72b0", s=10, zorder=3)
        bx.axhline(0, color="grey", lw=0.8)
        bx.set_xticks(xs, list(pairs), rotation=15)
        bx.set_ylabel("paired difference (success)")
        bx.set_title("paired over seeds; dots: seeds")
        bx.legend(fontsize=7)
    else:
        fig, ax = plt.subplots(figsize=(1.6 * len(names) + 2, 3.6))
    x = np.arange(len(names))
    vals = [s[v]["pooled"] for v in names]
    err = np.array(
        [[s[v]["pooled"] - s[v]["ci95"][0] for v in names], [s[v]["ci95"][1] - s[v]["pooled"] for v in names]]
    )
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


# The pilot's rule (issue 16, fixed before any result): RGB-only alone, one seed that never
# enters a table, PILOT_EPISODES per task; keep PILOT_KEEP tasks with a rate in
# [PILOT_LOW, PILOT_HIGH] (more in range: the PILOT_KEEP closest to PILOT_TARGET, ties in
# config order); fewer: double the steps and rerun, up to PILOT_MAX_STEPS; still fewer: the
# PILOT_KEEP tasks closest to PILOT_TARGET.
PILOT_SEED = 100
PILOT_EPISODES = 20
PILOT_KEEP = 4
PILOT_LOW, PILOT_HIGH, PILOT_TARGET = 0.10, 0.70, 0.40
PILOT_MAX_STEPS = 14000


def closest(rates: dict[str, float], tasks: list[str], keep: int, target: float = PILOT_TARGET) -> list[str]:
    """The ``keep`` tasks whose rate is closest to ``target``; ties (to 1e-9: 0.6 and 0.2 are
    equally far from 0.4 though floating point says otherwise) in the order of ``tasks``."""
    return sorted(tasks, key=lambda t: (round(abs(rates[t] - target), 9), tasks.index(t)))[:keep]


def choose_tasks(
    rates: dict[str, float], tasks: list[str], final: bool, keep: int = PILOT_KEEP
) -> tuple[list[str] | None, str]:
    """One pilot round's decision: (chosen tasks or None to double the steps, the rule used)."""
    in_range = [t for t in tasks if PILOT_LOW <= rates[t] <= PILOT_HIGH]
    if len(in_range) >= keep:
        return closest(rates, in_range, keep), (
            f"{len(in_range)} tasks in {PILOT_LOW:.0%}-{PILOT_HIGH:.0%}"
            + (f"; the {keep} closest to {PILOT_TARGET:.0%}" if len(in_range) > keep else "")
        )
    if final:
        return closest(rates, tasks, keep), (
            f"only {len(in_range)} tasks in range at the last round: the {keep} closest to {PILOT_TARGET:.0%}"
        )
    return None, f"only {len(in_range)} tasks in range"


def run_pilot(
    config_path: str,
    out: Path,
    sets: list[str] | None = None,
    compiler: str | None = None,
    runtime: str | None = None,
    workers: int | None = None,
    log: Path | None = None,
    goal_check_fn=None,
) -> dict:
    """Choose the hard study's tasks: check that every candidate's goal is visible where it
    moves (:mod:`.goals`; hidden goals are dropped), then train, compile and evaluate
    RGB-only (seed ``PILOT_SEED``) on the rest, doubling the steps until the rule above
    picks its tasks. Resumes (each round is one build directory). Writes ``OUT/pilot.json``
    and ``OUT/pilot.md``, and a row in ``results/log.jsonl``."""
    from .render import check_tasks

    base = config_mod.override(config_mod.load(config_path), sets or [])
    cands = list(base.data.tasks)
    if not cands:
        raise StudyError(f"{config_path}: data.tasks is empty; the pilot chooses among them")
    check_tasks(cands)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _lock_protocol(
        out,
        {
            "study": "pilot",
            "config": base.to_dict(),
            "seed": PILOT_SEED,
            "episodes_per_task": PILOT_EPISODES,
            "sets": list(sets or []),
            "rule": [PILOT_KEEP, PILOT_LOW, PILOT_HIGH, PILOT_TARGET, PILOT_MAX_STEPS],
        },
    )
    if goal_check_fn is None:
        from .goals import goal_check as goal_check_fn
    t0 = time.time()
    goals = {t: goal_check_fn(t, base.data.camera, base.model.image_size, base.data_seed) for t in cands}
    for t, g in goals.items():
        print(
            f"== pilot: goal of {t}: {g['verdict']} (spread {g['goal_spread_m']:.3f} m; carriers "
            f"{g['carriers'] or '-'})",
            flush=True,
        )
    tasks = [t for t in cands if goals[t]["verdict"] != "hidden"]
    if len(tasks) < PILOT_KEEP:
        raise StudyError(
            f"only {len(tasks)} of {len(cands)} candidate tasks show their goal "
            f"({ {t: g['verdict'] for t, g in goals.items()} }); the pilot needs {PILOT_KEEP}"
        )
    common = list(sets or []) + [f"data.seed={base.data_seed}", "loss.variant=rgb-only", f"train.seed={PILOT_SEED}"]
    if tasks != cands:  # the dropped tasks' demonstrations stay out of training too
        common += [
            "data.tasks=[" + ", ".join(f'"{t}"' for t in tasks) + "]",
            f"data.path={Path(base.data.path).with_suffix('')}-pilot.hdf5",
        ]
    eval_cfg = base.replace(data={"tasks": tasks})
    compiler = compiler or str(REPO / "target/release/monolift-compile")
    steps, rounds, chosen = base.train.steps, [], None
    while chosen is None:
        d = out / f"rgb-only-seed{PILOT_SEED}-steps{steps}"
        print(f"== pilot: RGB-only, {steps} steps ({time.time() - t0:.0f} s so far) -> {d}", flush=True)
        rec = build_and_evaluate(
            config_path, d, common + [f"train.steps={steps}"], eval_cfg, PILOT_EPISODES, compiler, runtime, workers
        )
        chosen, rule = choose_tasks(rec["per_task"], tasks, final=2 * steps > PILOT_MAX_STEPS)
        rounds.append(
            {
                "steps": steps,
                "per_task": rec["per_task"],
                "successes": rec["successes"],
                "commit": rec["commit"],
                "clean": rec["clean"],
                "checkpoint_sha256": rec["checkpoint_sha256"],
                "artifact_sha256": rec["artifact_sha256"],
                "rule": rule,
            }
        )
        print(
            f"== pilot: {steps} steps: " + ", ".join(f"{t} {r:.0%}" for t, r in rec["per_task"].items()) + f"; {rule}",
            flush=True,
        )
        if chosen is None:
            print(f"== pilot: doubling to {2 * steps} steps", flush=True)
            steps *= 2
    result = {
        "study": "pilot",
        "config": str(config_path),
        "config_sha256": base.sha256(),
        "seed": PILOT_SEED,
        "episodes_per_task": PILOT_EPISODES,
        "candidates": cands,
        "goals": goals,
        "rounds": rounds,
        "chosen": chosen,
        "steps": steps,
        "git_commit": _git_commit(),
        "seconds": round(time.time() - t0),
    }
    (out / "pilot.json").write_text(json.dumps(result, indent=2))
    (out / "pilot.md").write_text(pilot_markdown(result))
    log = Path(log or os.environ.get("MONOLIFT_RESULTS_LOG") or REPO / "results/log.jsonl")
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as f:
        f.write(
            json.dumps(
                {
                    "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
                    "study": "pilot",
                    "command": " ".join(sys.argv),
                    "config": str(config_path),
                    "config_sha256": base.sha256(),
                    "git_commit": result["git_commit"],
                    "out": str(out),
                    "chosen": chosen,
                    "steps": steps,
                    "rounds": [
                        {
                            k: x[k]
                            for k in ("steps", "per_task", "commit", "clean", "checkpoint_sha256", "artifact_sha256")
                        }
                        for x in rounds
                    ],
                }
            )
            + "\n"
        )
    return result


def pilot_markdown(r: dict) -> str:
    lines = [
        f"Pilot of `{r['config']}` (config {r['config_sha256'][:12]}): RGB-only, seed {r['seed']}, "
        f"{r['episodes_per_task']} episodes per task. Rule: keep {PILOT_KEEP} tasks with success in "
        f"{PILOT_LOW:.0%}-{PILOT_HIGH:.0%} (more: the closest to {PILOT_TARGET:.0%}); fewer: double the steps "
        f"(up to {PILOT_MAX_STEPS}); still fewer: the {PILOT_KEEP} closest to {PILOT_TARGET:.0%}.",
        "",
        "| task | goal | " + " | ".join(f"{x['steps']} steps" for x in r["rounds"]) + " | chosen |",
        "| --- | --- | " + " | ".join("---" for _ in r["rounds"]) + " | --- |",
    ]
    for t in r["candidates"]:
        g = r["goals"][t]
        goal = g["verdict"] + (f" ({max(g['carriers'].values())} px)" if g["carriers"] else "")
        cells = []
        for x in r["rounds"]:
            k, n = x["successes"].get(t, [None, None])
            cells.append(f"{k}/{n} = {k / n:.0%}" if n else "dropped")
        lines.append(f"| {t} | {goal} | " + " | ".join(cells) + f" | {'yes' if t in r['chosen'] else ''} |")
    lines += [""] + [
        f"- {x['steps']} steps: {x['rule']} (commit {x['commit'][:12]}{'' if x['clean'] else ', dirty'})"
        for x in r["rounds"]
    ]
    lines += ["", f"Chosen: {', '.join(r['chosen'])} at {r['steps']} steps."]
    return "\n".join(lines) + "\n"
