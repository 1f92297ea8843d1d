"""LeRobot datasets (codebase v3.0 and v2.1) into a MonoLift dataset.

What is read, and from where (``root`` is the dataset directory):

- ``meta/info.json``: ``codebase_version``, ``fps``, ``features`` (dtype and shape of each
  key; a video feature whose ``info.is_depth_map`` is true is a depth camera, with its
  quantisation in ``info.video.depth_min/depth_max/shift/use_log``), ``data_path`` and
  ``video_path`` (templates), ``chunks_size``.
- v3.0: episodes in ``meta/episodes/chunk-*/file-*.parquet`` (``episode_index``, ``length``,
  ``data/chunk_index``, ``data/file_index``, and per video key its ``chunk_index``,
  ``file_index`` and ``from_timestamp``: many episodes share one parquet file and one mp4);
  tasks in ``meta/tasks.parquet`` (``task_index`` -> task text).
- v2.1: ``meta/episodes.jsonl`` and ``meta/tasks.jsonl``; one parquet and one mp4 per
  episode (chunk = ``episode_index // chunks_size``).
- Rows: the action key, the state key (optional), ``timestamp``, ``frame_index``,
  ``task_index``; image features (``dtype: image``) are encoded images in the rows.

Frames are decoded with PyAV at the file's own frame times; the row at ``timestamp`` t of an
episode whose segment starts at ``from_timestamp`` s takes the frame nearest s + t, which must
lie within half a frame period (else the import is refused). The instruction of an episode is
its first row's task. Actions are written in the dataset's units; the normalisation
statistics are recomputed from the imported episodes (or taken from ``meta/stats.json`` with
``stats_from_file``) and the clamp bounds are the actions' min and max. Depth from a depth
video is written as metres (``obs/<camera>_depth``) and the heatmap stage uses it
(``data.depth_source = "sim"``: the depth recorded in the file); without one, use a Depth
Anything V2 source. The output is written to a temporary file and renamed.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .dataset import DatasetError, Episode, write_dataset

VERSIONS = ("v2.1", "v3.0")
# LeRobot's defaults for depth quantisation (configs/video.py), used when a feature's info
# lacks them: 12-bit codes, log mapping of [depth_min + shift, depth_max + shift].
DEPTH_QMAX = 4095
DEPTH_DEFAULTS = {"depth_min": 0.01, "depth_max": 10.0, "shift": 3.5, "use_log": True}
DEPTH_PIX_FMTS = ("gray12le", "yuv420p12le")


class LeRobotError(DatasetError):
    """A LeRobot dataset that cannot be imported; the message names the file."""


@dataclass
class LeRobotEpisode:
    index: int
    length: int
    tasks: list[str]
    meta: dict  # v3.0: the episodes-table row (file indices, timestamps); v2.1: the jsonl row


@dataclass
class LeRobotSet:
    root: Path
    info: dict
    version: str
    fps: float
    features: dict
    episodes: dict[int, LeRobotEpisode]
    tasks: dict[int, str]

    @property
    def name(self) -> str:
        return self.info.get("repo_id") or self.root.name

    def keys(self, kind: str) -> list[str]:
        """'rgb': video or image features that are not depth; 'depth': depth videos."""
        out = []
        for k, f in self.features.items():
            if f.get("dtype") not in ("video", "image"):
                continue
            depth = _is_depth(f)
            if (kind == "depth") == depth:
                out.append(k)
        return out


def _is_depth(feature: dict) -> bool:
    info = feature.get("info") or feature.get("video_info") or {}
    return bool(info.get("is_depth_map") or info.get("video.is_depth_map"))


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise LeRobotError(f"{path}: missing") from None
    except (OSError, ValueError) as e:
        raise LeRobotError(f"{path}: not readable JSON ({e})") from None


def _read_jsonl(path: Path) -> list[dict]:
    try:
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    except FileNotFoundError:
        raise LeRobotError(f"{path}: missing") from None
    except (OSError, ValueError) as e:
        raise LeRobotError(f"{path}: not readable JSON lines ({e})") from None


def _read_parquet(path: Path, columns: list[str] | None = None):
    import pyarrow.parquet as pq

    try:
        return pq.read_table(path, columns=columns)
    except FileNotFoundError:
        raise LeRobotError(f"{path}: missing") from None
    except Exception as e:  # pyarrow raises several types (ArrowInvalid, KeyError for columns, OSError)
        raise LeRobotError(f"{path}: cannot read {'columns ' + str(columns) + ' ' if columns else ''}({e})") from None


def open_lerobot(root: str | Path) -> LeRobotSet:
    """The dataset's metadata: info, episodes and tasks (no rows, no frames yet)."""
    root = Path(root)
    info_path = root / "meta/info.json"
    if not root.is_dir():
        raise LeRobotError(f"{root}: not a directory")
    if not info_path.is_file():
        raise LeRobotError(f"{root}: not a LeRobot dataset (no meta/info.json)")
    info = _read_json(info_path)
    version = str(info.get("codebase_version", ""))
    if version not in VERSIONS:
        raise LeRobotError(
            f"{info_path}: codebase_version {version!r} is not one this importer reads "
            f"({', '.join(VERSIONS)}); LeRobot's own converter moves older datasets to v3.0"
        )
    for key in ("fps", "features", "data_path"):
        if key not in info:
            raise LeRobotError(f"{info_path}: no {key!r}")
    episodes: dict[int, LeRobotEpisode] = {}
    tasks: dict[int, str] = {}
    if version == "v3.0":
        files = sorted((root / "meta/episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise LeRobotError(
                f"{root / 'meta/episodes'}: no chunk-*/file-*.parquet (a v3.0 dataset lists its episodes there)"
            )
        for f in files:
            table = _read_parquet(f)
            for row in table.to_pylist():
                row = {k: v for k, v in row.items() if not k.startswith("stats/")}
                e = int(row["episode_index"])
                episodes[e] = LeRobotEpisode(e, int(row["length"]), list(row.get("tasks") or []), row)
        t = _read_parquet(root / "meta/tasks.parquet").to_pylist()
        for row in t:
            text = row.get("task", row.get("__index_level_0__"))
            if text is None:
                raise LeRobotError(f"{root / 'meta/tasks.parquet'}: no 'task' column (columns: {sorted(row)})")
            tasks[int(row["task_index"])] = str(text)
    else:
        for row in _read_jsonl(root / "meta/episodes.jsonl"):
            e = int(row["episode_index"])
            episodes[e] = LeRobotEpisode(e, int(row["length"]), list(row.get("tasks") or []), row)
        for row in _read_jsonl(root / "meta/tasks.jsonl"):
            tasks[int(row["task_index"])] = str(row["task"])
    if not episodes:
        raise LeRobotError(f"{root}: no episodes")
    return LeRobotSet(root, info, version, float(info["fps"]), info["features"], episodes, tasks)


def parse_episodes(spec: str | None, ds: LeRobotSet) -> list[int]:
    """'0,2,5-9' -> [0, 2, 5, 6, 7, 8, 9]; None: every episode. Each must exist."""
    if not spec:
        return sorted(ds.episodes)
    out: list[int] = []
    for part in spec.split(","):
        part = part.strip()
        if not part:
            continue
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
        if not m:
            raise LeRobotError(f"--episodes: cannot parse {part!r} (e.g. 0,2,5-9)")
        a, b = int(m.group(1)), int(m.group(2) or m.group(1))
        out.extend(range(a, b + 1))
    missing = [e for e in out if e not in ds.episodes]
    if missing:
        raise LeRobotError(
            f"{ds.root}: episode {missing[0]} out of range: the dataset has "
            f"{len(ds.episodes)} episodes ({min(ds.episodes)}-{max(ds.episodes)})"
        )
    return out


def choose_vector_key(ds: LeRobotSet, want: str | None, kind: str) -> str | None:
    """The action key ('action' by default) or the state key ('observation.state' by
    default; none if the dataset has no state); ``want`` names it when several fit."""
    vectors = [
        k for k, f in ds.features.items() if f.get("dtype") in ("float32", "float64") and len(f.get("shape", [])) == 1
    ]
    if want:
        if want == "none" and kind == "state":
            return None
        if want not in ds.features:
            raise LeRobotError(f"{ds.root / 'meta/info.json'}: no feature {want!r} (vector features: {vectors})")
        if want not in vectors:
            raise LeRobotError(
                f"{ds.root / 'meta/info.json'}: {want!r} is not a float vector "
                f"({ds.features[want].get('dtype')} {ds.features[want].get('shape')})"
            )
        return want
    default = "action" if kind == "action" else "observation.state"
    if default in vectors:
        return default
    fits = [k for k in vectors if (k.startswith("action") if kind == "action" else k.startswith("observation.state"))]
    if len(fits) == 1:
        return fits[0]
    if kind == "state" and not fits:
        return None
    flag = "--action-key" if kind == "action" else "--state-key"
    raise LeRobotError(
        f"{ds.root / 'meta/info.json'}: {'several' if fits else 'no'} {kind} features fit "
        f"({fits or vectors}); choose one with {flag}"
    )


def frame_size(feature: dict) -> tuple[int, int] | None:
    """(height, width) of an image or video feature: its video info, else its shape read
    by its names (LeRobot writes (h, w, c); older ports (c, h, w))."""
    info = feature.get("info") or {}
    if "video.height" in info and "video.width" in info:
        return int(info["video.height"]), int(info["video.width"])
    shape, names = list(feature.get("shape", [])), feature.get("names") or []
    if len(shape) != 3:
        return None
    if isinstance(names, list) and len(names) == 3 and all(isinstance(n, str) for n in names):
        by = {n.lower()[0]: v for n, v in zip(names, shape)}  # height/h, width/w, channels/c
        if "h" in by and "w" in by:
            return int(by["h"]), int(by["w"])
    return (shape[0], shape[1]) if shape[2] in (1, 3) else (shape[1], shape[2])


def camera_name(key: str) -> str:
    """The name MonoLift gives a camera key: 'observation.images.front' -> 'front'."""
    return key.split(".")[-1]


class _Rows:
    """One parquet file's rows, kept while consecutive episodes read from it."""

    def __init__(self):
        self.path: Path | None = None
        self.table = None

    def episode(self, path: Path, e: int, columns: list[str]):
        import pyarrow.compute as pc

        if path != self.path:
            self.table = _read_parquet(path)
            self.path = path
            missing = [c for c in columns if c not in self.table.column_names]
            if missing:
                raise LeRobotError(f"{path}: no column {missing[0]!r} (columns: {self.table.column_names})")
        t = self.table.filter(pc.equal(self.table["episode_index"], e))
        return t.sort_by("frame_index")


def _data_path(ds: LeRobotSet, ep: LeRobotEpisode) -> Path:
    tmpl = ds.info["data_path"]
    if ds.version == "v3.0":
        rel = tmpl.format(chunk_index=int(ep.meta["data/chunk_index"]), file_index=int(ep.meta["data/file_index"]))
    else:
        chunk = ep.index // int(ds.info.get("chunks_size", 1000))
        rel = tmpl.format(episode_chunk=chunk, episode_index=ep.index)
    return ds.root / rel


def _video_path(ds: LeRobotSet, ep: LeRobotEpisode, key: str) -> tuple[Path, float, float | None]:
    """The video file of ``key`` for episode ``ep`` and the times its segment starts and
    ends (v3.0: other episodes' frames are in the same file; v2.1: the whole file)."""
    tmpl = ds.info.get("video_path")
    if not tmpl:
        raise LeRobotError(f"{ds.root / 'meta/info.json'}: {key!r} is a video but there is no video_path")
    if ds.version == "v3.0":
        col = f"videos/{key}/"
        try:
            rel = tmpl.format(
                video_key=key,
                chunk_index=int(ep.meta[col + "chunk_index"]),
                file_index=int(ep.meta[col + "file_index"]),
            )
            start = float(ep.meta[col + "from_timestamp"])
            end = float(ep.meta[col + "to_timestamp"])
        except KeyError as e:
            raise LeRobotError(f"{ds.root / 'meta/episodes'}: episode {ep.index} has no {e.args[0]!r}") from None
        return ds.root / rel, start, end
    chunk = ep.index // int(ds.info.get("chunks_size", 1000))
    return ds.root / tmpl.format(episode_chunk=chunk, video_key=key, episode_index=ep.index), 0.0, None


def decode_video(
    path: Path,
    times: np.ndarray,
    fps: float,
    depth_info: dict | None = None,
    size: int | None = None,
    end: float | None = None,
) -> np.ndarray:
    """The frames of ``path`` nearest to each of ``times`` (seconds, in the file's clock),
    each within half a frame period: (T, h, w, 3) uint8, or for a depth video (T, h, w)
    float32 metres. Frames at or after ``end`` (the segment's end) are never used.
    ``size`` resizes each frame to size x size as it is decoded."""
    import av

    tol = 0.5 / fps
    lo, hi = float(times.min()) - tol, float(times.max()) + tol
    if end is not None:
        hi = min(hi, end - 1e-4)
    got_t: list[float] = []
    got_f: list[np.ndarray] = []
    try:
        container = av.open(str(path))
    except FileNotFoundError:
        raise LeRobotError(f"{path}: missing") from None
    except Exception as e:  # av.error.* (InvalidDataError, ...)
        raise LeRobotError(f"{path}: not a readable video ({e})") from None
    with container:
        if not container.streams.video:
            raise LeRobotError(f"{path}: no video stream")
        stream = container.streams.video[0]
        if depth_info is not None and stream.format is not None and stream.format.name not in DEPTH_PIX_FMTS:
            raise LeRobotError(
                f"{path}: depth video in pixel format {stream.format.name!r}; this importer reads "
                f"LeRobot's 12-bit depth ({', '.join(DEPTH_PIX_FMTS)})"
            )
        if lo > 0 and stream.time_base:
            container.seek(int(max(lo - 1.0, 0) / stream.time_base), stream=stream, backward=True, any_frame=False)
        try:
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                t = float(frame.pts * frame.time_base)
                if t < lo:
                    continue
                if t > hi:
                    break
                got_t.append(t)
                got_f.append(_frame_array(frame, depth_info, size))
        except av.error.FFmpegError as e:
            raise LeRobotError(f"{path}: decoding failed at {got_t[-1] if got_t else lo:.3f} s ({e})") from None
    if not got_t:
        raise LeRobotError(f"{path}: no frames between {lo:.3f} and {hi:.3f} s (the video is shorter than its rows)")
    ft = np.asarray(got_t)
    idx = np.abs(ft[None, :] - times[:, None]).argmin(1)
    err = np.abs(ft[idx] - times)
    bad = np.flatnonzero(err > tol)
    if len(bad):
        i = int(bad[0])
        if times[i] > ft[-1] + tol:
            raise LeRobotError(
                f"{path}: the video is shorter than its rows: row {i} wants {times[i]:.3f} s, the "
                f"last frame is at {ft[-1]:.3f} s ({len(bad)} rows past it)"
            )
        raise LeRobotError(
            f"{path}: mismatched timestamps: row {i} wants {times[i]:.3f} s, the nearest frame is "
            f"at {ft[idx[i]]:.3f} s (more than half a frame, {tol:.3f} s, away)"
        )
    return np.stack([got_f[j] for j in idx])


def _frame_array(frame, depth_info: dict | None, size: int | None) -> np.ndarray:
    import cv2

    if depth_info is None:
        a = frame.to_ndarray(format="rgb24")
        if size is not None and a.shape[:2] != (size, size):
            a = cv2.resize(a, (size, size), interpolation=cv2.INTER_LINEAR)
        return a
    q = frame.to_ndarray(format="gray12le").astype(np.float32)
    d = dequantize_depth(q, depth_info)
    if size is not None and d.shape[:2] != (size, size):
        d = cv2.resize(d, (size, size), interpolation=cv2.INTER_NEAREST)
    return d


def depth_params(feature: dict) -> dict:
    info = feature.get("info") or {}
    out = {}
    for k, default in DEPTH_DEFAULTS.items():
        out[k] = info.get(f"video.{k}", info.get(k, default))
    return out


def dequantize_depth(codes: np.ndarray, p: dict) -> np.ndarray:
    """12-bit codes -> metres: the inverse of LeRobot's quantisation, linear or log
    (code / QMAX spans [depth_min, depth_max], or their logs after adding ``shift``)."""
    x = codes.astype(np.float64) / DEPTH_QMAX
    if p["use_log"]:
        lo, hi = math.log(p["depth_min"] + p["shift"]), math.log(p["depth_max"] + p["shift"])
        d = np.exp(lo + x * (hi - lo)) - p["shift"]
    else:
        d = p["depth_min"] + x * (p["depth_max"] - p["depth_min"])
    return np.clip(d, p["depth_min"], p["depth_max"]).astype(np.float32)


def _images_from_rows(rows, key: str, where: str, size: int | None, root: Path) -> np.ndarray:
    """An image feature: encoded image bytes in the rows ({bytes, path} structs; without
    bytes, the file at path, relative to the dataset)."""
    import cv2

    out = []
    for i, cell in enumerate(rows.column(key).to_pylist()):
        b = cell.get("bytes") if isinstance(cell, dict) else cell
        if not b and isinstance(cell, dict) and cell.get("path"):
            p = Path(cell["path"])
            p = p if p.is_absolute() else root / p
            try:
                b = p.read_bytes()
            except OSError as e:
                raise LeRobotError(f"{where}: row {i} of {key!r}: {p} ({e.strerror})") from None
        img = cv2.imdecode(np.frombuffer(b or b"", np.uint8), cv2.IMREAD_COLOR) if b else None
        if img is None:
            raise LeRobotError(f"{where}: row {i} of {key!r} is not a decodable image")
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        if size is not None and img.shape[:2] != (size, size):
            img = cv2.resize(img, (size, size), interpolation=cv2.INTER_LINEAR)
        out.append(img)
    return np.stack(out)


@dataclass
class ImportReport:
    out: Path
    episodes: int
    frames: int
    camera_key: str
    camera: str
    depth_key: str | None
    action_key: str
    action_dim: int
    state_key: str | None
    image_size: tuple[int, int]
    instructions: list[str]
    version: str
    fps: float
    name: str
    stats: str


def import_lerobot(
    root: str | Path,
    out: str | Path,
    camera: str,
    *,
    episodes: str | None = None,
    size: int | None = None,
    action_key: str | None = None,
    state_key: str | None = None,
    depth_key: str | None = None,
    stats_from_file: bool = False,
    progress=None,
) -> ImportReport:
    """Convert (some episodes of) a LeRobot dataset into one MonoLift HDF5 file."""
    ds = open_lerobot(root)
    info_path = ds.root / "meta/info.json"
    rgb_keys, depth_keys = ds.keys("rgb"), ds.keys("depth")
    if camera not in ds.features or camera not in rgb_keys:
        raise LeRobotError(
            f"{info_path}: no camera {camera!r}; the cameras are {rgb_keys}"
            + (f" (depth: {depth_keys})" if depth_keys else "")
        )
    if depth_key == "none":
        depth_key = None
    elif depth_key is None:  # the depth video of this camera: named after it (front -> front_depth)
        mine = [k for k in depth_keys if k.startswith(camera)]
        depth_key = mine[0] if len(mine) == 1 else None
        if len(mine) > 1:
            raise LeRobotError(
                f"{info_path}: several depth videos for {camera!r}: {mine}; choose one with "
                f"--depth-key (or --depth-key none)"
            )
    elif depth_key not in depth_keys:
        raise LeRobotError(f"{info_path}: no depth video {depth_key!r}; the depth videos are {depth_keys}")
    akey = choose_vector_key(ds, action_key, "action")
    skey = choose_vector_key(ds, state_key, "state")
    chosen = parse_episodes(episodes, ds)
    if size is not None and size < 8:
        raise LeRobotError(f"--size {size}: too small (at least 8)")
    feat = ds.features[camera]
    hw = frame_size(feat)
    if size is None and hw is not None and hw[0] != hw[1]:
        raise LeRobotError(
            f"{info_path}: {camera!r} frames are {hw[0]}x{hw[1]}; MonoLift trains on square "
            f"frames: give --size S to resize them to S x S"
        )
    if depth_key and size is None and frame_size(ds.features[depth_key]) != hw:
        raise LeRobotError(
            f"{info_path}: {depth_key!r} is {frame_size(ds.features[depth_key])} but {camera!r} is "
            f"{hw}; give --size to resize both"
        )
    rows_cache = _Rows()
    eps: list[Episode] = []
    columns = [akey, "timestamp", "frame_index", "episode_index", "task_index"] + ([skey] if skey else [])
    for n, e in enumerate(chosen):
        ep = ds.episodes[e]
        dpath = _data_path(ds, ep)
        rows = rows_cache.episode(dpath, e, columns + ([camera] if feat.get("dtype") == "image" else []))
        where = f"{dpath} (episode {e})"
        if rows.num_rows == 0:
            raise LeRobotError(f"{where}: no rows")
        if rows.num_rows != ep.length:
            raise LeRobotError(f"{where}: {rows.num_rows} rows but the episodes table says {ep.length}")
        actions = np.asarray(rows.column(akey).to_pylist(), np.float32)
        ts = np.asarray(rows.column("timestamp").to_pylist(), np.float64)
        if feat.get("dtype") == "video":
            vpath, start, end = _video_path(ds, ep, camera)
            rgb = decode_video(vpath, start + ts, ds.fps, None, size, end)
        else:
            rgb = _images_from_rows(rows, camera, where, size, ds.root)
        depth = None
        if depth_key:
            vpath, start, end = _video_path(ds, ep, depth_key)
            depth = decode_video(
                vpath, start + ts, ds.fps, depth_params(ds.features[depth_key]), size or rgb.shape[1], end
            )
        task_idx = rows.column("task_index")[0].as_py()
        if task_idx not in ds.tasks:
            raise LeRobotError(f"{where}: task_index {task_idx} is not in the task table ({sorted(ds.tasks)})")
        text = ds.tasks[task_idx]
        proprio = np.asarray(rows.column(skey).to_pylist(), np.float32) if skey else None
        if not np.all(np.isfinite(actions)):
            raise LeRobotError(f"{where}: non-finite actions")
        eps.append(Episode(task=text, instruction=text, rgb=rgb, actions=actions, depth=depth, proprio=proprio))
        if progress:
            progress(n + 1, len(chosen))
    dim = eps[0].actions.shape[1]
    all_a = np.concatenate([x.actions for x in eps])
    stats = None
    stats_src = "recomputed"
    low, high = all_a.min(0), all_a.max(0)
    if stats_from_file:
        st = _read_json(ds.root / "meta/stats.json").get(akey)
        if not st or not all(k in st for k in ("mean", "std", "min", "max")):
            raise LeRobotError(f"{ds.root / 'meta/stats.json'}: no mean/std/min/max for {akey!r}")
        stats = (np.asarray(st["mean"], np.float32).reshape(-1), np.asarray(st["std"], np.float32).reshape(-1))
        low, high = np.asarray(st["min"], np.float32).reshape(-1), np.asarray(st["max"], np.float32).reshape(-1)
        if any(len(x) != dim for x in (*stats, low, high)):
            raise LeRobotError(f"{ds.root / 'meta/stats.json'}: {akey!r} statistics are not {dim}-D")
        stats_src = "meta/stats.json"
    attrs = {
        "source": "lerobot",
        "dataset": ds.name,
        "codebase_version": ds.version,
        "fps": ds.fps,
        "camera_key": camera,
        "action_key": akey,
        "state_key": skey or "",
        "depth_key": depth_key or "",
        "stats": stats_src,
    }
    cam = camera_name(camera)
    write_dataset(out, eps, cam, env="lerobot", action_low=low, action_high=high, stats=stats, source=attrs)
    return ImportReport(
        Path(out),
        len(eps),
        int(sum(len(x.actions) for x in eps)),
        camera,
        cam,
        depth_key,
        akey,
        dim,
        skey,
        tuple(eps[0].rgb.shape[1:3]),
        sorted({x.instruction for x in eps}),
        ds.version,
        ds.fps,
        ds.name,
        stats_src,
    )


def config_snippet(r: ImportReport) -> str:
    """The config lines that train on the imported file."""
    side = r.image_size[0]
    depth = (
        'depth_source = "sim"  # the depth video of the dataset'
        if r.depth_key
        else 'depth_source = "depth-anything-v2:DIR"  # no depth in the dataset: local estimator weights'
    )
    return "\n".join(
        [
            "[data]",
            'origin = "file"',
            f'path = "{r.out}"',
            f'camera = "{r.camera}"',
            depth,
            "",
            "[model]",
            f"image_size = {side}"
            + ("" if r.image_size[0] == r.image_size[1] else "  # frames are not square: re-import with --size"),
            f"action_dim = {r.action_dim}",
            "",
            "[control]",
            f"rate_hz = {r.fps:g}",
        ]
    )
