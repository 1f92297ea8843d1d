"""Depth -> pseudo-coloured heatmap, the teacher's second input (paper 4.2.1).

heatmap = COLORMAP[round(255 · norm(1 / depth))] with a per-frame min-max ``norm``:

1. inverse depth, because Depth Anything V2 predicts relative inverse depth, so simulator
   depth and estimated depth end up in the same convention (near = large);
2. per-frame normalisation to [0, 1] (relative depth has no fixed scale; a constant frame
   maps to 0);
3. a fixed 256-entry colormap, "Turbo" evaluated from its published polynomial
   approximation (near = red, far = blue), stored as a uint8 lookup table so the same
   table can become a Gather in an ONNX graph;
4. uint8 RGB of the frame's size.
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


def colorize(norm: np.ndarray) -> np.ndarray:
    """[..., h, w] in [0, 1] -> [..., h, w, 3] uint8 through :data:`COLORMAP`."""
    idx = np.clip(np.round(norm * 255.0), 0, 255).astype(np.int64)
    return COLORMAP[idx]


def depth_to_heatmap(depth: np.ndarray) -> np.ndarray:
    """Metric depth [..., h, w] -> pseudo-coloured heatmap [..., h, w, 3] uint8."""
    return colorize(normalised_inverse_depth(depth))


def inverse_depth_to_heatmap(inv_depth: np.ndarray) -> np.ndarray:
    """Relative inverse depth (a depth estimator's output) -> heatmap."""
    return colorize(normalise_per_frame(inv_depth.astype(np.float64)))
