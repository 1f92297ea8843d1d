"""Meta-World demonstrations from the scripted experts, with simulator depth.

Attempt ``k`` of task ``T`` is fully determined by (seed, T, k): it picks one of MT1's 50
seeded task variations and a reset seed from a generator seeded with those three numbers,
then rolls out the task's scripted expert for up to ``max_episode_steps`` steps, recording
RGB and depth from the same physics state, the clipped 4-D action, the proprio vector
(hand xyz + gripper) and the instruction. An attempt that reaches ``info["success"]``
is kept (the episode ends at its first success step); the first ``demos_per_task``
successful attempts, in attempt order, are the task's demonstrations. Because attempts are
independent they run in parallel processes in any order, and the file is the same for a
seed however they were scheduled. The expert's own success rate (successes / attempts
tried up to the last kept one) is stored with the dataset.

Interruption: every finished attempt is appended to ``OUT.parts/<12 hex of the collection's
arguments>/<task>.hdf5`` at once (another collection's attempts are never read as this one's);
a rerun reads those shards and only runs the attempts that are missing. The final file is
written atomically and the shards removed.

Nothing collected is lost to another collection: a file at ``OUT`` that holds a finished
collection with other arguments (another seed, say: a config without ``data.seed`` takes
``train.seed``'s) is moved aside, beside it, to ``<OUT's stem>.collect-<12 hex of its arguments>.hdf5``,
and one with these arguments found there is moved back instead of collected again; any other
file at ``OUT`` (not a collection of ours, or unreadable) is moved aside to
``<OUT's stem>.replaced-<UTC time>.hdf5``. Each move is printed.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

import h5py
import numpy as np
from tqdm import tqdm

from . import names
from .dataset import Episode, write_dataset
from .render import cached_scene, check_tasks, expert_for, instruction_for

EVAL_SEED_OFFSET = 1_000_003  # evaluation variations come from seed + this: disjoint from collection


def attempt_rng(seed: int, task: str, k: int) -> np.random.Generator:
    tid = int.from_bytes(task.encode(), "little") % (2**61 - 1)
    return np.random.default_rng([seed, tid, k])


def rollout(task: str, seed: int, k: int, camera: str, size: int, max_steps: int, record: bool = True):
    """Run attempt k. Returns (success, Episode or None, steps)."""
    env, variations, cam = cached_scene(task, seed, camera, size)
    rng = attempt_rng(seed, task, k)
    env.set_task(variations[int(rng.integers(len(variations)))])
    obs, _ = env.reset(seed=int(rng.integers(2**31 - 1)))
    expert = expert_for(task)
    rgbs, depths, acts, props, objs = [], [], [], [], []
    for t in range(max_steps):
        if record:
            rgbs.append(cam.rgb())
            depths.append(cam.depth())
            props.append(np.asarray(obs[:4], np.float32))
            objs.append(np.asarray(obs[4:7], np.float32))  # Meta-World: hand xyz, gripper, object xyz, ...
        a = np.clip(expert.get_action(obs), -1.0, 1.0).astype(np.float32)
        acts.append(a)
        obs, _, _, truncated, info = env.step(a)
        if info.get("success"):
            if not record:
                return True, None, t + 1
            ep = Episode(
                task=task,
                instruction=instruction_for(task),
                rgb=np.stack(rgbs),
                actions=np.stack(acts),
                depth=np.stack(depths),
                proprio=np.stack(props),
                object_pos=np.stack(objs),
            )
            return True, ep, t + 1
        if truncated:
            break
    return False, None, len(acts)


def _work(args):
    task, seed, k, camera, size, max_steps = args
    import warnings

    warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
    ok, ep, steps = rollout(task, seed, k, camera, size, max_steps)
    return task, k, ok, ep, steps


class Shard:
    """``OUT.parts/<key>/<task>.hdf5``: finished attempts of one task, appended as they come."""

    def __init__(self, path: Path, camera: str):
        self.path, self.camera = path, camera
        path.parent.mkdir(parents=True, exist_ok=True)
        self.done: dict[int, bool] = {}
        if path.exists():
            try:
                with h5py.File(path, "r") as f:
                    self.done = {int(k): bool(v) for k, v in json.loads(f.attrs.get("attempts", "{}")).items()}
                    # an attempt marked successful must have its complete demo in the shard
                    self.done = {k: v for k, v in self.done.items() if not v or f"attempt_{k}" in f}
            except OSError:
                path.unlink()  # a shard torn by a kill mid-write: its attempts are rerun

    def add(self, k: int, ok: bool, ep: Episode | None):
        with h5py.File(self.path, "a") as f:
            if ok:
                g = f.require_group(f"attempt_{k}")
                for key in list(g.keys()):
                    del g[key]
                g.attrs["instruction"] = ep.instruction
                for name, arr in (
                    ("rgb", ep.rgb),
                    ("depth", ep.depth),
                    ("actions", ep.actions),
                    ("proprio", ep.proprio),
                    ("object_pos", ep.object_pos),
                ):
                    if arr is None:
                        continue
                    g.create_dataset(name, data=arr, compression="gzip", compression_opts=1, track_times=False)
            self.done[k] = ok
            f.attrs["attempts"] = json.dumps({str(a): b for a, b in sorted(self.done.items())})
            f.flush()

    def episodes(self, task: str, ks: list[int]) -> list[Episode]:
        out = []
        with h5py.File(self.path, "r") as f:
            for k in ks:
                g = f[f"attempt_{k}"]
                out.append(
                    Episode(
                        task=task,
                        instruction=str(g.attrs["instruction"]),
                        rgb=g["rgb"][()],
                        actions=g["actions"][()],
                        depth=g["depth"][()],
                        proprio=g["proprio"][()],
                        object_pos=g["object_pos"][()] if "object_pos" in g else None,
                    )
                )
        return out


def _finished_collection(path: Path) -> tuple[str, dict] | None:
    """(its arguments, its expert stats) if PATH holds a finished collection, else None."""
    try:
        with h5py.File(path, "r") as f:
            a = f[names.DS_DATA].attrs
            if "collect_key" in a and "expert_stats" in a:
                return str(a["collect_key"]), json.loads(a["expert_stats"])
    except (OSError, KeyError, ValueError):
        pass
    return None


def _key_hash(key: str) -> str:
    """12 hex digits naming a collection's arguments (its ``collect_key``)."""
    return hashlib.sha256(key.encode()).hexdigest()[:12]


def _aside(out: Path, key: str) -> Path:
    """Where the collection with arguments KEY waits while another one is at OUT."""
    return out.with_name(f"{out.stem}.collect-{_key_hash(key)}{out.suffix}")


def _replaced(out: Path) -> Path:
    """Where a file at OUT that is not a finished collection goes (never over another)."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    p, n = out.with_name(f"{out.stem}.replaced-{stamp}{out.suffix}"), 1
    while p.exists():
        p, n = out.with_name(f"{out.stem}.replaced-{stamp}-{n}{out.suffix}"), n + 1
    return p


def _difference(held: str, want: str) -> str:
    """The arguments that differ between two collections, e.g. ``seed 1, not 0``."""
    a, b = json.loads(held), json.loads(want)
    diff = [f"{k} {a.get(k)}, not {b.get(k)}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
    return "; ".join(diff) or "the same arguments"


def collect(
    tasks: list[str],
    demos: int,
    seed: int,
    out: Path,
    camera: str,
    size: int,
    max_steps: int,
    workers: int | None = None,
    max_attempts_factor: int = 5,
) -> dict:
    """Collect ``demos`` successful demonstrations per task into ``out``; returns stats.

    An ``out`` that a finished collection with the same arguments wrote (its ``collect_key``
    attribute) is kept as it is: a build whose overrides touch only training does not
    recollect (and rewrite) the data every other run shares. Another file there is moved aside,
    and a collection with these arguments moved aside earlier comes back (the module's text).
    """
    check_tasks(tasks)
    out = Path(out)
    key = json.dumps(
        {"tasks": list(tasks), "demos": demos, "seed": seed, "camera": camera, "size": size, "max_steps": max_steps},
        sort_keys=True,
    )
    if out.exists():
        held = _finished_collection(out)
        if held is not None and held[0] == key:
            print(f"collect: {out} already holds this collection, kept", file=sys.stderr)
            return held[1]
        aside = _aside(out, held[0]) if held is not None else _replaced(out)
        out.replace(aside)
        what = f"another collection ({_difference(held[0], key)})" if held is not None else "a file that is not one"
        print(f"collect: {out} held {what}: kept as {aside.name}", file=sys.stderr)
    back = _aside(out, key)
    if back.exists():
        held = _finished_collection(back)
        if held is not None and held[0] == key:
            back.replace(out)
            print(f"collect: {back.name} holds this collection: moved back to {out}", file=sys.stderr)
            return held[1]
    parts = out.with_name(out.name + ".parts") / _key_hash(key)
    shards = {t: Shard(parts / f"{t}.hdf5", camera) for t in tasks}
    workers = workers or min(len(tasks) * demos, os.cpu_count() or 1)
    ctx = mp.get_context("spawn")  # fresh interpreters: no inherited GL contexts

    def kept(t):
        return sorted(k for k, ok in shards[t].done.items() if ok)[:demos]

    total = demos * len(tasks)
    bar = tqdm(
        total=total,
        initial=sum(len(kept(t)) for t in tasks),
        desc="collect",
        unit="demo",
        file=sys.stderr,
        mininterval=1.0,
    )
    next_k = {t: 0 for t in tasks}
    limit = demos * max_attempts_factor
    with ctx.Pool(workers) as pool:
        while True:
            todo = []
            for t in tasks:
                need = demos - len(kept(t))
                if need <= 0:
                    continue
                # Enough new attempts for the missing demos (at the expert's rate so far).
                tried = max(1, len(shards[t].done))
                rate = max(0.2, sum(shards[t].done.values()) / tried) if shards[t].done else 1.0
                want = int(np.ceil(need / rate))
                while want > 0 and next_k[t] < limit:
                    if next_k[t] not in shards[t].done:
                        todo.append((t, seed, next_k[t], camera, size, max_steps))
                        want -= 1
                    next_k[t] += 1
            if not todo:
                break
            for task, k, ok, ep, _ in pool.imap_unordered(_work, todo):
                shards[task].add(k, ok, ep)
                if ok and k in kept(task):
                    bar.update(1)
    bar.close()
    stats, eps = {}, []
    for t in tasks:
        ks = kept(t)
        if len(ks) < demos:
            raise RuntimeError(f"{t}: the scripted expert succeeded in only {len(ks)} of {limit} attempts")
        tried = [k for k in shards[t].done if k <= ks[-1]]
        stats[t] = {"demos": len(ks), "attempts": len(tried), "expert_success_rate": len(ks) / len(tried)}
        eps += shards[t].episodes(t, ks)
    write_dataset(out, eps, camera, env="metaworld", action_low=-np.ones(4), action_high=np.ones(4))
    with h5py.File(out, "r+") as f:
        f[names.DS_DATA].attrs["expert_stats"] = json.dumps(stats, sort_keys=True)
        f[names.DS_DATA].attrs["collect_seed"] = seed
        f[names.DS_DATA].attrs["collect_key"] = key
    for s in shards.values():
        s.path.unlink(missing_ok=True)
    for d in (parts, parts.parent):
        try:
            d.rmdir()
        except OSError:
            pass  # another collection's unfinished shards are still there
    return stats


def collect_config(
    cfg, out: Path, tasks: list[str] | None = None, demos: int | None = None, seed: int | None = None
) -> dict:
    tasks = tasks or cfg.data.tasks
    if not tasks:
        raise ValueError(f"{cfg.source}: data.tasks is empty; name the Meta-World tasks to collect")
    stats = collect(
        tasks,
        demos or cfg.data.demos_per_task,
        cfg.data_seed if seed is None else seed,
        out,
        cfg.data.camera,
        cfg.model.image_size,
        cfg.data.max_episode_steps,
    )
    for t, s in stats.items():
        print(
            f"collect: {t:<28} {s['demos']} demos, expert success {s['expert_success_rate']:.0%} "
            f"({s['attempts']} attempts)"
        )
    save_sample_grids(out, cfg.data.camera, depth_range=cfg.data.heatmap_range)
    return stats


def save_sample_grids(path: Path, camera: str, frames: int = 4, depth_range=None) -> Path:
    """One PNG per task: a row of RGB frames over a row of their heatmaps (per-frame min-max,
    or on ``depth_range`` metres)."""
    from PIL import Image

    from .dataset import read_dataset
    from .depth import depth_to_heatmap

    d = read_dataset(path, camera)
    out_dir = Path(path).with_name(Path(path).stem + "_samples")
    out_dir.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "r") as f:
        for task in sorted(set(d.tasks)):
            i = d.tasks.index(task)
            g = f[names.DS_DATA][d.demo_names[i]][names.DS_OBS]
            rgb = g[camera + names.DS_RGB_SUFFIX][()]
            depth = g[camera + names.DS_DEPTH_SUFFIX][()]
            idx = np.linspace(0, len(rgb) - 1, frames).round().astype(int)
            top = np.concatenate(list(rgb[idx]), axis=1)
            bottom = np.concatenate(list(depth_to_heatmap(depth[idx], depth_range or None)), axis=1)
            Image.fromarray(np.concatenate([top, bottom], axis=0)).save(out_dir / f"{task}.png")
    return out_dir
