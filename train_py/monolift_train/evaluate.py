"""Closed-loop evaluation of the compiled artifact in Meta-World.

What runs is what ships: every episode starts ``monolift-run run --source stdin`` on the
artifact, renders each frame exactly as collection did (``render.Camera``; for an
``rgbd-sensor`` artifact, the RGB+Depth baseline, also the depth of the same state), writes
it in the stdin framing, reads the action the runtime emits (JSON line) and steps the
simulator with it. Success = ``info["success"]`` at any step, up to
``data.max_episode_steps``. Episode seeds come from ``seed + EVAL_SEED_OFFSET``: other
task variations and reset seeds than any demonstration's.

Results (``OUT/``): ``episodes.jsonl`` (one line per finished episode, written as they
finish, so an interrupted or failing run keeps them), ``results.json`` and ``results.md``
(per task, per difficulty, average, with Wilson 95% intervals), ``success.png`` (bar chart)
and ``strips/<task>.png`` (frames of one episode per task).
"""

from __future__ import annotations

import hashlib
import json
import math
import multiprocessing as mp
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .collect import EVAL_SEED_OFFSET, attempt_rng
from .paths import REPO

# The MT15 difficulty split (LeRobot's Meta-World config: 28 easy / 11 medium / 6 hard / 5
# very hard over MT50; MT15 takes the easy, medium and hard tasks below).
DIFFICULTY = {
    **{
        t: "easy"
        for t in (
            "button-press-topdown-v3",
            "door-open-v3",
            "drawer-close-v3",
            "drawer-open-v3",
            "reach-v3",
            "window-open-v3",
            "plate-slide-v3",
        )
    },
    **{t: "medium" for t in ("basketball-v3", "bin-picking-v3", "box-close-v3", "coffee-push-v3", "hammer-v3")},
    **{t: "hard" for t in ("assembly-v3", "pick-place-v3", "push-v3")},
}


class EvalError(RuntimeError):
    pass


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score 95% interval of a success rate k/n."""
    if n == 0:
        return 0.0, 0.0
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def _frame_bytes(rgb: np.ndarray, depth: np.ndarray | None = None) -> bytes:
    """monolift-run's stdin framing: MLF1 (RGB), or MLD1 (RGB, then float32 metres)."""
    h, w, _ = rgb.shape
    head = (b"MLF1" if depth is None else b"MLD1") + int(w).to_bytes(4, "little") + int(h).to_bytes(4, "little")
    body = np.ascontiguousarray(rgb, np.uint8).tobytes()
    if depth is not None:
        body += np.ascontiguousarray(depth, "<f4").tobytes()
    return head + body


def episode(args) -> dict:
    """One closed-loop episode through monolift-run; never raises (errors are recorded)."""
    (task, k, seed, artifact, runtime, camera, size, max_steps, instruction, keep_frames, backend, with_depth) = args
    import warnings

    warnings.filterwarnings("ignore")
    from .render import cached_scene

    rec = {"task": task, "episode": k, "success": False, "steps": 0, "error": None}
    env, variations, cam = cached_scene(task, seed + EVAL_SEED_OFFSET, camera, size)
    rng = attempt_rng(seed + EVAL_SEED_OFFSET, task, k)
    env.set_task(variations[int(rng.integers(len(variations)))])
    obs, _ = env.reset(seed=int(rng.integers(2**31 - 1)))
    cmd = [
        runtime,
        "run",
        "--artifact",
        artifact,
        "--source",
        "stdin",
        "--instruction",
        instruction,
        "--rate",
        "0",
        "--backend",
        backend,
    ]
    proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    frames = []
    try:
        for t in range(max_steps):
            rgb = cam.rgb()
            if keep_frames:
                frames.append(rgb)
            # The RGB+Depth baseline on sensor depth gets the simulator's metric depth of the
            # same physics state, rendered as collection rendered it.
            proc.stdin.write(_frame_bytes(rgb, cam.depth() if with_depth else None))
            proc.stdin.flush()
            line = proc.stdout.readline()
            if not line:
                raise EvalError(
                    f"monolift-run died at step {t}: {proc.stderr.read().decode(errors='replace').strip()[-400:]}"
                )
            action = np.asarray(json.loads(line)["action"], np.float32)
            obs, _, _, truncated, info = env.step(action)
            rec["steps"] = t + 1
            if info.get("success"):
                rec["success"] = True
                break
            if truncated:
                break
    except (EvalError, BrokenPipeError, json.JSONDecodeError, KeyError) as e:
        msg = str(e)
        if isinstance(e, BrokenPipeError):
            msg = f"monolift-run died at step {rec['steps']}: {proc.stderr.read().decode(errors='replace').strip()[-400:]}"
        rec["error"] = msg
    finally:
        try:
            proc.stdin.close()
        except BrokenPipeError:
            pass
        proc.wait(timeout=30)
    if keep_frames:
        rec["frames"] = frames
    return rec


def evaluate(
    artifact: Path,
    cfg,
    out: Path,
    episodes: int,
    tasks: list[str] | None = None,
    runtime: str | None = None,
    workers: int | None = None,
    backend: str = "tract",
) -> dict:
    from .render import check_tasks, instruction_for

    artifact, out = Path(artifact), Path(out)
    manifest = json.loads((artifact / "manifest.json").read_text())
    tasks = tasks or cfg.data.tasks
    if not tasks:
        raise EvalError(f"{cfg.source}: no tasks to evaluate (data.tasks is empty)")
    check_tasks(tasks)
    img = manifest["image"]
    if (img["height"], img["width"]) != (cfg.model.image_size, cfg.model.image_size):
        raise EvalError(
            f"{artifact}: artifact takes {img['width']}x{img['height']} frames but the config renders "
            f"{cfg.model.image_size}x{cfg.model.image_size}"
        )
    if manifest["action"]["dim"] != 4:
        raise EvalError(f"{artifact}: artifact emits {manifest['action']['dim']}-d actions; Meta-World takes 4")
    missing = [t for t in tasks if instruction_for(t) not in manifest["instructions"]]
    if missing:
        raise EvalError(
            f"{artifact}: no instruction for tasks {missing} in the artifact's table "
            f"({sorted(manifest['instructions'])})"
        )
    # An rgbd-sensor artifact (the RGB+Depth baseline) takes the simulator's depth per frame.
    with_depth = bool(manifest.get("tensors", {}).get("depth"))
    runtime = runtime or str(REPO / "target/release/monolift-run")
    if not os.access(runtime, os.X_OK):
        raise EvalError(f"{runtime}: monolift-run not built (cargo build --release -p monolift-runtime)")
    out.mkdir(parents=True, exist_ok=True)
    log = out / "episodes.jsonl"
    # Episodes belong to one artifact: its manifest's self-hash (or the file's hash).
    art_id = manifest.get("manifest_sha256") or hashlib.sha256((artifact / "manifest.json").read_bytes()).hexdigest()
    done = {}
    if log.exists():  # resume: the finished episodes of this artifact are kept
        rows = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
        stale = [r for r in rows if r.get("artifact_sha256") != art_id]
        if stale:
            print(f"eval: {len(stale)} episodes in {log} are of another artifact; evaluating again", file=sys.stderr)
            log.write_text("".join(json.dumps(r) + "\n" for r in rows if r.get("artifact_sha256") == art_id))
        for r in rows:  # an episode that failed to run is run again
            if r.get("artifact_sha256") == art_id and not r.get("error"):
                done[(r["task"], r["episode"])] = r
    todo = [
        (
            t,
            k,
            cfg.data_seed,
            str(artifact),
            runtime,
            cfg.data.camera,
            cfg.model.image_size,
            cfg.data.max_episode_steps,
            instruction_for(t),
            k == 0,
            backend,
            with_depth,
        )
        for t in tasks
        for k in range(episodes)
        if (t, k) not in done
    ]
    workers = workers or min(len(todo) or 1, os.cpu_count() or 1)
    strips = out / "strips"
    with mp.get_context("spawn").Pool(workers) as pool, open(log, "a") as f:
        for r in tqdm(
            pool.imap_unordered(episode, todo),
            total=len(todo),
            desc="eval",
            unit="episode",
            file=sys.stderr,
            mininterval=1.0,
        ):
            frames = r.pop("frames", None)
            r["artifact_sha256"] = art_id
            if frames:
                save_strip(frames, strips / f"{r['task']}.png")
            f.write(json.dumps(r) + "\n")
            f.flush()
            done[(r["task"], r["episode"])] = r
    results = summarise(done, tasks, episodes)
    results.update(
        {
            "artifact": str(artifact),
            "config": cfg.source,
            "config_sha256": cfg.sha256(),
            "episodes_per_task": episodes,
            "backend": backend,
            "seed": cfg.data_seed,
            "eval_seed_offset": EVAL_SEED_OFFSET,
        }
    )
    (out / "results.json").write_text(json.dumps(results, indent=2))
    (out / "results.md").write_text(markdown(results))
    plot(results, out / "success.png")
    errors = [r for r in done.values() if r.get("error")]
    if errors:
        raise EvalError(
            f"{len(errors)} episode(s) failed to run (first: {errors[0]['task']} #{errors[0]['episode']}: "
            f"{errors[0]['error']}); finished episodes are in {log}"
        )
    return results


def summarise(done: dict, tasks: list[str], episodes: int) -> dict:
    per_task = {}
    for t in tasks:
        rs = [done[(t, k)] for k in range(episodes) if (t, k) in done and not done[(t, k)].get("error")]
        k = sum(r["success"] for r in rs)
        lo, hi = wilson(k, len(rs))
        per_task[t] = {
            "success": k,
            "episodes": len(rs),
            "rate": k / len(rs) if rs else 0.0,
            "ci95": [lo, hi],
            "difficulty": DIFFICULTY.get(t, "other"),
        }
    groups = {}
    for level in ("easy", "medium", "hard", "other"):
        ts = [t for t in tasks if per_task[t]["difficulty"] == level]
        if ts:
            k = sum(per_task[t]["success"] for t in ts)
            n = sum(per_task[t]["episodes"] for t in ts)
            groups[level] = {
                "tasks": len(ts),
                "rate": float(np.mean([per_task[t]["rate"] for t in ts])),
                "ci95": list(wilson(k, n)),
                "success": k,
                "episodes": n,
            }
    k = sum(v["success"] for v in per_task.values())
    n = sum(v["episodes"] for v in per_task.values())
    avg = {
        "rate": float(np.mean([v["rate"] for v in per_task.values()])),
        "ci95": list(wilson(k, n)),
        "success": k,
        "episodes": n,
    }
    return {"per_task": per_task, "per_difficulty": groups, "average": avg}


def markdown(r: dict) -> str:
    lines = ["| task | difficulty | success | 95% CI |", "| --- | --- | --- | --- |"]
    for t, v in r["per_task"].items():
        lines.append(
            f"| {t} | {v['difficulty']} | {v['success']}/{v['episodes']} ({v['rate']:.0%}) | "
            f"{v['ci95'][0]:.0%}–{v['ci95'][1]:.0%} |"
        )
    for level, v in r["per_difficulty"].items():
        lines.append(
            f"| **{level}** ({v['tasks']} tasks) | | {v['rate']:.0%} | {v['ci95'][0]:.0%}–{v['ci95'][1]:.0%} |"
        )
    a = r["average"]
    lines.append(f"| **average** | | {a['rate']:.0%} | {a['ci95'][0]:.0%}–{a['ci95'][1]:.0%} |")
    return "\n".join(lines) + "\n"


def plot(r: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(r["per_difficulty"]) + ["average"]
    vals = [r["per_difficulty"][n]["rate"] for n in names[:-1]] + [r["average"]["rate"]]
    cis = [r["per_difficulty"][n]["ci95"] for n in names[:-1]] + [r["average"]["ci95"]]
    err = np.array([[v - c[0] for v, c in zip(vals, cis)], [c[1] - v for v, c in zip(vals, cis)]])
    fig, ax = plt.subplots(figsize=(1.4 * len(names) + 1, 3))
    ax.bar(names, [100 * v for v in vals], yerr=100 * np.clip(err, 0, None), capsize=4, color="#3b7dd8")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 100)
    ax.set_title("closed-loop success (95% CI)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def save_strip(frames: list[np.ndarray], path: Path, n: int = 8) -> None:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    idx = np.linspace(0, len(frames) - 1, min(n, len(frames))).round().astype(int)
    Image.fromarray(np.concatenate([frames[i] for i in idx], axis=1)).save(path)
