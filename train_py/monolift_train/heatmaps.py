"""The depth stage: pseudo-coloured depth heatmaps (``obs/<camera>_heatmap``) added to a
dataset file, from the simulator's depth or from a depth estimator. Training reads them and
never makes them."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from . import names
from .dataset import HEATMAP_RANGE_ATTR, DatasetError, demo_order, heatmap_made_with, stored_bottom_up, write_array
from .depth import MIN_DEPTH, check_range, depth_to_heatmap


def write_heatmaps(path: str | Path, camera: str, source: str = "sim", depth_range=None) -> int:
    """The depth stage: add obs/<camera>_heatmap to every demo that lacks one (or has one
    made from another source or on another range). ``depth_range`` ``[near, far]`` metres
    maps simulator depth on that fixed range instead of each frame's min-max. Returns how
    many demos were written."""
    path = Path(path)
    want_range = [float(v) for v in depth_range] if depth_range else []
    if want_range and source != "sim":
        raise DatasetError(f"a fixed heatmap range needs metric depth (source 'sim'), not {source!r}")
    depth_key = camera + names.DS_DEPTH_SUFFIX
    heat_key = camera + names.DS_HEATMAP_SUFFIX
    estimator = None
    if source != "sim":
        from . import depth_estimator

        try:
            estimator = depth_estimator.load(source)
        except (FileNotFoundError, ValueError, OSError) as e:
            raise DatasetError(f"depth source {source!r}: {e}") from None
    written = 0
    try:
        f = h5py.File(path, "r+")
    except OSError as e:
        raise DatasetError(f"{path}: cannot open for writing heatmaps ({e})") from None
    with f:
        for key in sorted(f[names.DS_DATA].keys(), key=demo_order):
            obs = f[names.DS_DATA][key][names.DS_OBS]
            if heat_key in obs and heatmap_made_with(obs[heat_key].attrs) == (source, want_range):
                continue
            if estimator is not None:
                from .depth import inverse_depth_to_heatmap
                from .depth_estimator import estimate

                rgb = obs[camera + names.DS_RGB_SUFFIX][()]
                if stored_bottom_up(f[names.DS_DATA]):
                    rgb = np.ascontiguousarray(rgb[:, ::-1])
                heat = inverse_depth_to_heatmap(estimate(estimator, rgb, input_size=_da_size()))
                if stored_bottom_up(f[names.DS_DATA]):  # stored like the RGB it belongs to
                    heat = heat[:, ::-1]
            elif depth_key not in obs:
                raise DatasetError(
                    f"{path}: {names.DS_DATA}/{key} has no obs/{depth_key} to make a heatmap "
                    f"from; use a depth-anything-v2:<dir> depth source"
                )
            else:
                heat = depth_to_heatmap(obs[depth_key][()], want_range or None)
            if heat_key in obs:
                del obs[heat_key]
            write_array(obs, heat_key, heat)
            obs[heat_key].attrs["source"] = source
            if want_range:
                obs[heat_key].attrs[HEATMAP_RANGE_ATTR] = np.asarray(want_range, np.float64)
            written += 1
    return written


def levels_per_cm(depth: float | np.ndarray, near, far) -> np.ndarray:
    """Heatmap levels that 1 cm of relief at ``depth`` metres spans when inverse depth is
    mapped linearly from ``far`` (level 0) to ``near`` (level 255): the slope of
    255 · (1/d - 1/far) / (1/near - 1/far), times 0.01 m."""
    d, near, far = (np.asarray(v, np.float64) for v in (depth, near, far))
    return 255.0 * 0.01 / d**2 / (1.0 / near - 1.0 / far)


REPORT_PERCENTILES = (1, 5, 25, 50, 75, 99)


def range_report(path: str | Path, camera: str, depth_range=None, frames: int = 512) -> dict:
    """How much relief the heatmaps of a file's metric depth resolve, from ``frames`` frames
    spread evenly over its demos: the depth percentiles (metres), and at each the levels that
    1 cm of relief spans, with per-frame min-max (each frame's own span; the median over the
    frames) and, if given, on the fixed ``depth_range`` (with the fractions of pixels it
    clips at either end). Reads only."""
    depth_key = camera + names.DS_DEPTH_SUFFIX
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DatasetError(f"{path}: cannot open ({e})") from None
    with f:
        demos = [f[names.DS_DATA][k][names.DS_OBS] for k in sorted(f[names.DS_DATA].keys(), key=demo_order)]
        if not demos or any(depth_key not in obs for obs in demos):
            raise DatasetError(f"{path}: the report needs metric depth, and not every demo has obs/{depth_key}")
        lengths = np.array([obs[depth_key].shape[0] for obs in demos])
        picks = np.unique(np.linspace(0, lengths.sum() - 1, min(frames, lengths.sum())).round().astype(int))
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        which = np.searchsorted(starts, picks, side="right") - 1
        depth = np.stack([demos[d][depth_key][i - starts[d]] for d, i in zip(which, picks)]).astype(np.float64)
    depth = np.maximum(depth, MIN_DEPTH)
    lo, hi = depth.min(axis=(1, 2)), depth.max(axis=(1, 2))
    varies = hi > lo
    near, far = check_range(depth_range) if depth_range else (None, None)
    rows = []
    for q, d in zip(REPORT_PERCENTILES, np.percentile(depth, REPORT_PERCENTILES)):
        row = {"percentile": q, "depth_m": float(d)}
        row["per_frame"] = float(np.median(levels_per_cm(d, lo[varies], hi[varies]))) if varies.any() else 0.0
        if near is not None:
            row["range"] = float(levels_per_cm(d, near, far)) if near <= d <= far else 0.0
        rows.append(row)
    out = {"frames": int(len(depth)), "rows": rows}
    if near is not None:
        out["range"] = [near, far]
        out["clipped_near"] = float((depth < near).mean())
        out["clipped_far"] = float((depth > far).mean())
    return out


def _da_size() -> int:
    """Depth Anything input size: 518 (native), or MONOLIFT_DA_SIZE (tests use a small one)."""
    import os

    return int(os.environ.get("MONOLIFT_DA_SIZE", "518"))
