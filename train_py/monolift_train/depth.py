"""Depth -> pseudo-coloured heatmap, the teacher's second input (paper 4.2.1).

heatmap = COLORMAP[round(255 · norm(1 / depth))]:

1. inverse depth, because Depth Anything V2 predicts relative inverse depth, so simulator
   depth and estimated depth end up in the same convention (near = large);
2. ``norm`` to [0, 1]: by default per-frame min-max (relative depth has no fixed scale; a
   constant frame maps to 0). Metric depth may instead use a fixed range ``[near, far]``
   metres (``data.heatmap_range``): ``(1/d - 1/far) / (1/near - 1/far)`` clipped to [0, 1],
   so a pixel's colour depends on its own depth only (the per-frame min-max recolours the
   whole frame when the arm becomes the nearest point) and every level spans the same
   relief in every frame;
3. a fixed 256-entry colormap, "Turbo" evaluated from its published polynomial
   approximation (near = red, far = blue), stored as a uint8 lookup table so the same
   table can become a Gather in an ONNX graph;
4. uint8 RGB of the frame's size.

Both normalisations run in float64 (zero or negative depth, no return, is clamped to
``MIN_DEPTH`` first); the compiler writes the same arithmetic as graph ops for an
``rgbd-sensor`` artifact, so its heatmaps equal these to the level.
"""

from __future__ import annotations

import numpy as np

# Turbo colormap, polynomial approximation (coefficients from its published fit), x in [0,1].
_TURBO = np.array(
    [
        [0.13572138, 4.61539260, -42.66032258, 132.13108234, -152.94239396, 59.28637943],
        [0.09140261, 2.19418839, 4.84296658, -14.18503333, 4.27729857, 2.82956604],
        [0.10667330, 12.64194608, -60.58204836, 110.36276771, -89.90310912, 27.34824973],
    ]
)


def _colormap() -> np.ndarray:
    x = np.linspace(0.0, 1.0, 256)
    powers = np.stack([x**k for k in range(6)], axis=0)  # (6, 256)
    rgb = np.clip(_TURBO @ powers, 0.0, 1.0).T  # (256, 3)
    return np.round(rgb * 255.0).astype(np.uint8)


COLORMAP: np.ndarray = _colormap()
"""(256, 3) uint8 lookup table: index 0 = farthest, 255 = nearest."""

MIN_DEPTH = 1e-3  # metres; clamps zero/negative depth before inversion


def normalised_inverse_depth(depth: np.ndarray) -> np.ndarray:
    """depth [..., h, w] (metric or relative, > 0) -> [..., h, w] float32 in [0, 1]."""
    inv = 1.0 / np.maximum(depth.astype(np.float64), MIN_DEPTH)
    return normalise_per_frame(inv)


def normalise_per_frame(x: np.ndarray) -> np.ndarray:
    """Min-max normalise each frame (the last two axes) to [0, 1]; constant frames -> 0."""
    lo = x.min(axis=(-2, -1), keepdims=True)
    hi = x.max(axis=(-2, -1), keepdims=True)
    span = hi - lo
    out = np.where(span > 0, (x - lo) / np.where(span > 0, span, 1.0), 0.0)
    return out.astype(np.float32)


def check_range(depth_range) -> tuple[float, float]:
    """``[near, far]`` metres, 0 < near < far, as floats; anything else is a ValueError."""
    try:
        near, far = (float(v) for v in depth_range)
    except (TypeError, ValueError):
        raise ValueError(f"a heatmap range is [near, far] in metres, got {depth_range!r}") from None
    if not (0 < near < far) or not np.isfinite(far):
        raise ValueError(f"a heatmap range needs 0 < near < far (metres), got [{near}, {far}]")
    return near, far


def range_inverse_depth(depth: np.ndarray, depth_range) -> np.ndarray:
    """Metric depth [..., h, w] -> [..., h, w] float32 in [0, 1] on a fixed range: 1 at
    ``near`` or nearer, 0 at ``far`` or farther, linear in inverse depth between."""
    near, far = check_range(depth_range)
    inv = 1.0 / np.maximum(depth.astype(np.float64), MIN_DEPTH)
    lo, scale = 1.0 / far, 1.0 / (1.0 / near - 1.0 / far)  # the compiler's constants, same f64 ops
    return np.minimum(np.maximum((inv - lo) * scale, 0.0), 1.0).astype(np.float32)


def colorize(norm: np.ndarray) -> np.ndarray:
    """[..., h, w] in [0, 1] -> [..., h, w, 3] uint8 through :data:`COLORMAP`."""
    idx = np.clip(np.round(norm * 255.0), 0, 255).astype(np.int64)
    return COLORMAP[idx]


def depth_to_heatmap(depth: np.ndarray, depth_range=None) -> np.ndarray:
    """Metric depth [..., h, w] -> pseudo-coloured heatmap [..., h, w, 3] uint8: per-frame
    min-max, or on the fixed ``depth_range`` ``[near, far]`` metres when one is given."""
    if depth_range:
        return colorize(range_inverse_depth(depth, depth_range))
    return colorize(normalised_inverse_depth(depth))


def inverse_depth_to_heatmap(inv_depth: np.ndarray) -> np.ndarray:
    """Relative inverse depth (a depth estimator's output) -> heatmap."""
    return colorize(normalise_per_frame(inv_depth.astype(np.float64)))
