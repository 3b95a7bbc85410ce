"""Uncertainty of planning metrics: a scene-level bootstrap and paired differences on the same scenes.

Anchors of one scene are near copies of each other, so scenes, not anchors, are the units resampled: each
bootstrap draw takes n_scenes scenes with replacement and computes the anchor-weighted mean of the values of
the anchors in them. The interval is the percentile interval at `level`. A paired difference bootstraps
a - b per anchor (both methods scored on the same anchors), so what the scenes share cancels.
"""

from __future__ import annotations

import numpy as np

DEFAULT_DRAWS = 4000


def scene_bootstrap(values, scenes, draws: int = DEFAULT_DRAWS, level: float = 0.95, seed: int = 0) -> dict:
    """values (A,) per anchor, scenes (A,) their scene labels -> {"mean", "lo", "hi", "scenes", "anchors"}."""
    v = np.asarray(values, dtype=np.float64)
    labels = np.asarray(scenes)
    if v.shape != labels.shape or v.ndim != 1 or not len(v):
        raise ValueError(f"values {v.shape} and scenes {labels.shape} must be matching non-empty (A,) arrays")
    names, inv = np.unique(labels, return_inverse=True)
    sums = np.bincount(inv, weights=v, minlength=len(names))
    counts = np.bincount(inv, minlength=len(names)).astype(np.float64)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(names), size=(draws, len(names)))
    means = sums[idx].sum(1) / counts[idx].sum(1)
    a = (1.0 - level) / 2.0
    lo, hi = np.quantile(means, [a, 1.0 - a])
    return {"mean": float(v.mean()), "lo": float(lo), "hi": float(hi), "scenes": int(len(names)),
            "anchors": int(len(v))}


def paired_bootstrap(a, b, scenes, draws: int = DEFAULT_DRAWS, level: float = 0.95, seed: int = 0) -> dict:
    """Mean of a - b over anchors with its scene-bootstrap interval; "excludes_zero" when the interval does."""
    d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    out = scene_bootstrap(d, scenes, draws, level, seed)
    out["excludes_zero"] = bool(out["lo"] > 0 or out["hi"] < 0)
    return out
