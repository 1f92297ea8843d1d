"""Paired comparisons of two study variants.

The unit is a training seed: a seed's success is its rate averaged over the study's tasks.
Two variants trained with the same seeds and evaluated on the same episodes (same task,
same episode index: the same variation and reset seed) are compared by

- the mean of the per-seed differences with a 95% Student-t interval (n - 1 degrees of
  freedom; undefined for one seed);
- a two-level bootstrap: resample seeds with replacement, then, within each drawn seed and
  task, the episode indices with replacement (the same indices for both variants: the
  pairs stay pairs); the 2.5 and 97.5 percentiles of the mean difference;
- an exact two-sided McNemar test on all paired episodes: under "no difference" each
  discordant pair (one variant succeeds, the other fails) goes either way with
  probability 1/2, so the smaller discordant count is binomial(b + c, 1/2).

Inputs are arrays of outcomes ``[seeds, tasks, episodes]`` (0/1), ``a`` and ``b`` paired
element by element; differences are ``a - b``.
"""

from __future__ import annotations

import math

import numpy as np


def t_interval(diffs, level: float = 0.95) -> tuple[float, float, float]:
    """(mean, low, high) of the mean of ``diffs``; low/high are NaN for fewer than 2."""
    from scipy.stats import t

    d = np.asarray(diffs, float)
    m = float(d.mean()) if d.size else math.nan
    if d.size < 2:
        return m, math.nan, math.nan
    half = float(t.ppf(0.5 + level / 2, d.size - 1) * d.std(ddof=1) / math.sqrt(d.size))
    return m, m - half, m + half


def bootstrap_paired(a, b, reps: int = 10000, seed: int = 0, level: float = 0.95) -> tuple[float, float]:
    """Percentile interval of the mean seed-level difference (seeds, then episodes)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.shape != b.shape or a.ndim != 3:
        raise ValueError(f"paired outcomes must both be [seeds, tasks, episodes], got {a.shape} and {b.shape}")
    s, t, e = a.shape
    rng = np.random.default_rng(seed)
    diff = a - b
    out = np.empty(reps)
    chunk = 1000
    for i in range(0, reps, chunk):
        n = min(chunk, reps - i)
        si = rng.integers(0, s, size=(n, s))
        ei = rng.integers(0, e, size=(n, s, t, e))
        d = diff[si[:, :, None, None], np.arange(t)[None, None, :, None], ei]  # [n, s, t, e]
        out[i : i + n] = d.mean(axis=(1, 2, 3))
    lo, hi = np.quantile(out, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def mcnemar_exact(a, b) -> dict:
    """Exact two-sided McNemar test of paired 0/1 outcomes."""
    a, b = np.asarray(a, bool).ravel(), np.asarray(b, bool).ravel()
    n10, n01 = int((a & ~b).sum()), int((~a & b).sum())
    n = n10 + n01
    k = min(n10, n01)
    p = 1.0 if n == 0 else min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2**n)
    return {"a_only": n10, "b_only": n01, "p": p}


def compare(a, b, reps: int = 10000, seed: int = 0) -> dict:
    """Everything above for outcomes ``a`` vs ``b`` ([seeds, tasks, episodes])."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    per_seed = (a.mean(axis=(1, 2)) - b.mean(axis=(1, 2))).tolist()
    m, lo, hi = t_interval(per_seed)
    blo, bhi = bootstrap_paired(a, b, reps, seed)
    return {
        "seeds": a.shape[0],
        "per_seed": per_seed,
        "mean": m,
        "t95": [lo, hi],
        "bootstrap95": [blo, bhi],
        "mcnemar": mcnemar_exact(a, b),
    }
