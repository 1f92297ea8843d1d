"""Demonstrations on disk: the HDF5 schema (robomimic / LIBERO layout), written and read.

Layout::

    data/                      attrs: monolift_format, camera, action_mean/std/low/high, env
      demo_<i>/                attrs: num_samples, task, language_instruction
        actions                (T, A) float32, in the environment's units
        obs/<camera>_rgb       (T, h, w, 3) uint8, upright
        obs/<camera>_depth     (T, h, w) float32, metres (simulator depth)
        obs/<camera>_heatmap   (T, h, w, 3) uint8, written once by the depth stage (heatmaps.py)
        obs/proprio            (T, P) float32

A LIBERO file uses the same groups (``obs/agentview_rgb``, ``actions``) and keeps its
instruction in ``data.attrs["problem_info"]`` (JSON); the reader accepts both. This module
holds the schema only: heatmaps are made in ``heatmaps.py``, training windows cut in
``windows.py``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from . import names

FORMAT_VERSION = 1
ACTION_STD_FLOOR = 1e-3  # a constant action dimension normalises to 0, not to inf


class DatasetError(ValueError):
    """A dataset file that cannot be used; the message names the file (and the demo)."""


@dataclass
class Episode:
    """One demonstration in memory (what a collector produces)."""

    task: str
    instruction: str
    rgb: np.ndarray  # (T, h, w, 3) uint8
    actions: np.ndarray  # (T, A) float32
    depth: np.ndarray | None = None  # (T, h, w) float32 metres
    proprio: np.ndarray | None = None  # (T, P) float32
    object_pos: np.ndarray | None = None  # (T, 3) float32: the task object's position (probes)


def action_stats(actions: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    a = np.concatenate(actions, axis=0).astype(np.float64)
    return a.mean(0).astype(np.float32), np.maximum(a.std(0), ACTION_STD_FLOOR).astype(np.float32)


def write_dataset(
    path: str | Path,
    episodes: list[Episode],
    camera: str,
    *,
    env: str,
    action_low: np.ndarray,
    action_high: np.ndarray,
    stats: tuple[np.ndarray, np.ndarray] | None = None,
    source: dict | None = None,
) -> None:
    """Write episodes atomically (temp file + rename) with action statistics (computed
    from the episodes unless ``stats`` gives (mean, std)); ``source`` describes where an
    imported dataset came from (``data.attrs["source"]``, JSON; it reaches the manifest)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    mean, std = (
        action_stats([e.actions for e in episodes])
        if stats is None
        else (np.asarray(stats[0], np.float32), np.maximum(np.asarray(stats[1], np.float32), ACTION_STD_FLOOR))
    )
    try:
        _write(tmp, path, episodes, camera, env, mean, std, action_low, action_high, source)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    tmp.replace(path)


def _write(tmp, path, episodes, camera, env, mean, std, action_low, action_high, source) -> None:
    with h5py.File(tmp, "w", track_order=True) as f:
        data = _group(f, names.DS_DATA)
        data.attrs[names.DS_ATTR_FORMAT] = FORMAT_VERSION
        data.attrs[names.DS_ATTR_CAMERA] = camera
        data.attrs["env"] = env
        data.attrs[names.DS_ATTR_ACTION_MEAN] = mean
        data.attrs[names.DS_ATTR_ACTION_STD] = std
        data.attrs[names.DS_ATTR_ACTION_LOW] = np.asarray(action_low, np.float32)
        data.attrs[names.DS_ATTR_ACTION_HIGH] = np.asarray(action_high, np.float32)
        if source:
            data.attrs[names.DS_ATTR_SOURCE] = json.dumps(source, sort_keys=True)
        for i, ep in enumerate(episodes):
            _check_episode(ep, f"{path}: episode {i}")
            g = _group(data, f"{names.DS_DEMO_PREFIX}{i}")
            g.attrs[names.DS_ATTR_NUM_SAMPLES] = len(ep.actions)
            g.attrs[names.DS_ATTR_TASK] = ep.task
            g.attrs[names.DS_ATTR_INSTRUCTION] = ep.instruction
            write_array(g, names.DS_ACTIONS, ep.actions.astype(np.float32))
            obs = _group(g, names.DS_OBS)
            write_array(obs, camera + names.DS_RGB_SUFFIX, ep.rgb)
            if ep.depth is not None:
                write_array(obs, camera + names.DS_DEPTH_SUFFIX, ep.depth.astype(np.float32))
            if ep.proprio is not None:
                write_array(obs, names.DS_PROPRIO, ep.proprio.astype(np.float32))
            if ep.object_pos is not None:
                write_array(obs, names.DS_OBJECT_POS, ep.object_pos.astype(np.float32))


def _group(parent, name: str):
    """A subgroup without modification times (h5py's create_group always records them,
    which would make two writes of the same data differ by their timestamps)."""
    gcpl = h5py.h5p.create(h5py.h5p.GROUP_CREATE)
    gcpl.set_obj_track_times(False)
    gcpl.set_link_creation_order(h5py.h5p.CRT_ORDER_TRACKED | h5py.h5p.CRT_ORDER_INDEXED)
    h5py.h5g.create(parent.id, name.encode(), gcpl=gcpl)
    return parent[name]


def write_array(group, name, array):
    # The same data gives the same bytes, run after run: no timestamps, and deflate rather
    # than LZF (h5py's LZF leaves its hash table uninitialised, so its output varies with
    # whatever memory it gets, though it always decompresses to the same data).
    group.create_dataset(name, data=array, compression="gzip", compression_opts=1, track_times=False)


def _check_episode(ep: Episode, where: str) -> None:
    t = len(ep.actions)
    if ep.rgb.ndim != 4 or ep.rgb.shape[-1] != 3 or ep.rgb.dtype != np.uint8:
        raise DatasetError(f"{where}: rgb must be (T, h, w, 3) uint8, got {ep.rgb.shape} {ep.rgb.dtype}")
    for name, arr in (("rgb", ep.rgb), ("depth", ep.depth), ("proprio", ep.proprio), ("object_pos", ep.object_pos)):
        if arr is not None and len(arr) != t:
            raise DatasetError(f"{where}: {name} has {len(arr)} frames but actions has {t} steps")


@dataclass
class Demos:
    """A dataset file read into memory, frames of all demos concatenated."""

    path: Path
    camera: str
    demo_names: list[str]
    tasks: list[str]  # per demo
    instructions: list[str]  # per demo
    offsets: np.ndarray  # (n_demos + 1,) start of each demo in the frame arrays
    rgb: np.ndarray  # (total, h, w, 3) uint8
    heatmap: np.ndarray | None  # (total, h, w, 3) uint8
    actions: np.ndarray  # (total, A) float32, environment units
    action_mean: np.ndarray
    action_std: np.ndarray
    action_low: np.ndarray
    action_high: np.ndarray
    source: dict | None = None  # an imported dataset's origin (data.attrs["source"])

    @property
    def image_size(self) -> tuple[int, int]:
        return int(self.rgb.shape[1]), int(self.rgb.shape[2])

    @property
    def action_dim(self) -> int:
        return int(self.actions.shape[1])

    def unique_instructions(self) -> list[str]:
        return sorted(set(self.instructions))


def _instruction(path, data, demo, name) -> str:
    if names.DS_ATTR_INSTRUCTION in demo.attrs:
        return str(demo.attrs[names.DS_ATTR_INSTRUCTION])
    if "problem_info" in data.attrs:  # LIBERO keeps it file-wide
        try:
            return str(json.loads(data.attrs["problem_info"])["language_instruction"])
        except (ValueError, KeyError) as e:
            raise DatasetError(f"{path}: data.attrs['problem_info'] has no language_instruction ({e})") from None
    raise DatasetError(f"{path}: {name} has no '{names.DS_ATTR_INSTRUCTION}' attribute")


def stored_bottom_up(data) -> bool:
    """LIBERO (robosuite) files in the "opengl" image convention store frames bottom-up;
    LIBERO files without the attribute were made that way too."""
    conv = data.attrs.get("macros_image_convention")
    if conv is None:
        return "problem_info" in data.attrs
    return (conv.decode() if isinstance(conv, bytes) else str(conv)) == "opengl"


def demo_order(key: str) -> tuple[int, str]:
    suffix = key[len(names.DS_DEMO_PREFIX) :]
    return (int(suffix), key) if suffix.isdigit() else (1 << 62, key)


HEATMAP_RANGE_ATTR = "range"
"""obs/<camera>_heatmap's attribute ``[near, far]`` (metres) when it was made on a fixed range
(``data.heatmap_range``); absent: per-frame min-max. ``source`` names the depth source."""


def heatmap_made_with(attrs) -> tuple[str | None, list[float]]:
    """(depth source, fixed range or []) that a stored heatmap was made with."""
    r = attrs.get(HEATMAP_RANGE_ATTR)
    return attrs.get("source"), ([] if r is None else [float(v) for v in np.asarray(r).ravel()])


def read_for_config(cfg, path: str | Path, need_heatmap: bool) -> "Demos":
    """:func:`read_dataset` with a config's camera and tasks; with ``need_heatmap``, heatmaps
    made as the config makes them (``data.depth_source``, ``data.heatmap_range``)."""
    return read_dataset(
        path,
        cfg.data.camera,
        cfg.data.tasks or None,
        need_heatmap=need_heatmap,
        heatmap_source=cfg.data.depth_source if need_heatmap else None,
        heatmap_range=cfg.data.heatmap_range,
    )


def _normalisation(depth_range: list[float]) -> str:
    return f"the fixed range {depth_range} m" if depth_range else "per-frame min-max"


def read_dataset(
    path: str | Path,
    camera: str,
    tasks: list[str] | None = None,
    need_heatmap: bool = False,
    heatmap_source: str | None = None,
    heatmap_range=None,
) -> Demos:
    """Read every demo (of ``tasks``, if given); with ``need_heatmap``, their heatmaps too,
    made from ``heatmap_source`` (and on the fixed ``heatmap_range``, or per-frame when it is
    empty) if a source is given. Problems are :class:`DatasetError`."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: dataset not found (run `python -m monolift_train collect` or `synth` first)")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DatasetError(f"{path}: not a readable HDF5 file ({e})") from None
    rgb_key = camera + names.DS_RGB_SUFFIX
    heat_key = camera + names.DS_HEATMAP_SUFFIX
    with f:
        if names.DS_DATA not in f:
            raise DatasetError(f"{path}: no '{names.DS_DATA}' group (not a robomimic/LIBERO file)")
        data = f[names.DS_DATA]
        keys = sorted((k for k in data.keys() if k.startswith(names.DS_DEMO_PREFIX)), key=demo_order)
        rgbs, heats, acts = [], [], []
        demo_names, demo_tasks, demo_instr = [], [], []
        for key in keys:
            where = f"{path}: {names.DS_DATA}/{key}"
            try:
                g = data[key]
                task = str(g.attrs.get(names.DS_ATTR_TASK, data.attrs.get(names.DS_ATTR_TASK, "")))
                if tasks and task not in tasks:
                    continue
                obs = g[names.DS_OBS]
                if rgb_key not in obs:
                    raise DatasetError(f"{where}: no obs/{rgb_key} (streams: {sorted(obs.keys())})")
                rgb = obs[rgb_key][()]
                if stored_bottom_up(data):
                    rgb = np.ascontiguousarray(rgb[:, ::-1])
                a = g[names.DS_ACTIONS][()].astype(np.float32)
                heat = None
                if need_heatmap:
                    if heat_key not in obs:
                        raise DatasetError(
                            f"{where}: no obs/{heat_key}; run the heatmap stage (`python -m monolift_train heatmaps`)"
                        )
                    made_from, made_range = heatmap_made_with(obs[heat_key].attrs)
                    if heatmap_source is not None and made_from != heatmap_source:
                        raise DatasetError(
                            f"{where}: obs/{heat_key} was made from depth source {made_from!r}, not "
                            f"{heatmap_source!r}; run the heatmap stage (`python -m monolift_train heatmaps`)"
                        )
                    want_range = [float(v) for v in heatmap_range] if heatmap_range else []
                    if heatmap_source is not None and made_range != want_range:
                        raise DatasetError(
                            f"{where}: obs/{heat_key} was made with {_normalisation(made_range)}, the config "
                            f"asks for {_normalisation(want_range)} (data.heatmap_range); run the heatmap stage "
                            f"(`python -m monolift_train heatmaps`)"
                        )
                    heat = obs[heat_key][()]
                    if stored_bottom_up(data):
                        heat = np.ascontiguousarray(heat[:, ::-1])
            except DatasetError:
                raise
            except (OSError, KeyError, ValueError, RuntimeError) as e:
                raise DatasetError(f"{where}: unreadable or corrupt ({e})") from None
            if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
                raise DatasetError(f"{where}: obs/{rgb_key} must be (T, h, w, 3) uint8, got {rgb.shape} {rgb.dtype}")
            if a.ndim != 2 or len(a) != len(rgb):
                raise DatasetError(f"{where}: actions {a.shape} and obs/{rgb_key} {rgb.shape} differ in length")
            if heat is not None and heat.shape != rgb.shape:
                raise DatasetError(f"{where}: obs/{heat_key} {heat.shape} != obs/{rgb_key} {rgb.shape}")
            if rgbs and (rgb.shape[1:] != rgbs[0].shape[1:] or a.shape[1] != acts[0].shape[1]):
                raise DatasetError(
                    f"{where}: frame or action shape {rgb.shape[1:]}/{a.shape[1]} "
                    f"differs from the first demo's {rgbs[0].shape[1:]}/{acts[0].shape[1]}"
                )
            rgbs.append(rgb)
            heats.append(heat)
            acts.append(a)
            demo_names.append(key)
            demo_tasks.append(task)
            demo_instr.append(_instruction(path, data, g, key))
        if not rgbs:
            what = f" for tasks {tasks}" if tasks else ""
            raise DatasetError(f"{path}: no demos{what}")
        if names.DS_ATTR_ACTION_MEAN in data.attrs:
            mean = np.asarray(data.attrs[names.DS_ATTR_ACTION_MEAN], np.float32)
            std = np.asarray(data.attrs[names.DS_ATTR_ACTION_STD], np.float32)
        else:  # a foreign file (LIBERO): compute the statistics from what was read
            mean, std = action_stats(acts)
        a_dim = acts[0].shape[1]
        low = np.asarray(data.attrs.get(names.DS_ATTR_ACTION_LOW, -np.ones(a_dim)), np.float32)
        high = np.asarray(data.attrs.get(names.DS_ATTR_ACTION_HIGH, np.ones(a_dim)), np.float32)
        if mean.shape != (a_dim,) or std.shape != (a_dim,):
            raise DatasetError(f"{path}: action statistics have shape {mean.shape}, actions have {a_dim} dims")
        source = None
        if names.DS_ATTR_SOURCE in data.attrs:
            try:
                source = json.loads(data.attrs[names.DS_ATTR_SOURCE])
            except ValueError as e:
                raise DatasetError(f"{path}: data.attrs['{names.DS_ATTR_SOURCE}'] is not JSON ({e})") from None
    lengths = [len(a) for a in acts]
    return Demos(
        path=path,
        camera=camera,
        demo_names=demo_names,
        tasks=demo_tasks,
        instructions=demo_instr,
        offsets=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
        rgb=np.concatenate(rgbs),
        heatmap=np.concatenate(heats) if need_heatmap else None,
        actions=np.concatenate(acts),
        action_mean=mean,
        action_std=std,
        action_low=low,
        action_high=high,
        source=source,
    )
