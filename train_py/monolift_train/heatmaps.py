"""The depth stage: pseudo-coloured depth heatmaps (``obs/<camera>_heatmap``) added to a
dataset file, from the simulator's depth or from a depth estimator. Training reads them and
never makes them."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from . import names
from .dataset import HEATMAP_RANGE_ATTR, DatasetError, demo_order, heatmap_made_with, stored_bottom_up, write_array
from .depth import depth_to_heatmap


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


def _da_size() -> int:
    """Depth Anything input size: 518 (native), or MONOLIFT_DA_SIZE (tests use a small one)."""
    import os

    return int(os.environ.get("MONOLIFT_DA_SIZE", "518"))
