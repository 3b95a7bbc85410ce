"""Scoring: per-anchor planning metrics of any trajectories (a policy's, a reference's, the truth's), and group
summaries with scene-bootstrap intervals and paired differences.

Per-anchor metric names: `ade@1s`, `fde@1s`, ... (the single / greedy trajectory), `minade@1s`, `minfde@1s`, ...
(best of K), `collision` (1 where the greedy trajectory's swept ego footprint hits the scenario's lead car or
obstacle within the 5 s, tritool.policy.metrics.swept_collisions), `nll` (teacher-forced nats per trajectory
token).
"""

from __future__ import annotations

import numpy as np

from tritool.policy.metrics import displacement_errors, swept_collisions
from tritool.policy.stats import paired_bootstrap, scene_bootstrap

HORIZONS_S = (1.0, 3.0, 5.0)


def anchor_metrics(greedy: np.ndarray, gt: np.ndarray, objects: np.ndarray, objects_valid: np.ndarray,
                   ego: tuple[float, float, float], sampled: np.ndarray | None = None,
                   nll: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """greedy (N, F, 2), gt (N, F, 2), sampled (N, K, F, 2), nll (N, T) -> {metric: (N,)}."""
    out = {}
    for h, e in displacement_errors(np.asarray(greedy)[:, None], gt, HORIZONS_S).items():
        out[f"ade@{h}"], out[f"fde@{h}"] = e["ade"], e["fde"]
    if sampled is not None:
        for h, e in displacement_errors(sampled, gt, HORIZONS_S).items():
            out[f"minade@{h}"], out[f"minfde@{h}"] = e["ade"], e["fde"]
    out["collision"] = (swept_collisions(greedy, objects, objects_valid, ego) > 0).astype(np.float64)
    if nll is not None:
        out["nll"] = np.asarray(nll, dtype=np.float64).mean(1)
    return out


def group_summary(per_anchor: dict[str, np.ndarray], scenes: np.ndarray, groups: dict[str, np.ndarray],
                  per_seed: list[dict] | None = None, draws: int = 4000) -> dict:
    """{group: {"n", "scenes", metric: {"mean", "lo", "hi"[, "seed_std"]}}} with scene-bootstrap 95% intervals.

    per_anchor: the metrics averaged over seeds (what is bootstrapped); per_seed: each seed's own, for the
    spread of the group mean over seeds."""
    out = {}
    for gname, mask in groups.items():
        if not mask.any():
            continue
        g = {"n": int(mask.sum()), "scenes": int(len(set(scenes[mask])))}
        for m, v in per_anchor.items():
            b = scene_bootstrap(v[mask], scenes[mask], draws)
            g[m] = {"mean": b["mean"], "lo": b["lo"], "hi": b["hi"]}
            if per_seed and len(per_seed) > 1:
                g[m]["seed_std"] = float(np.std([s[m][mask].mean() for s in per_seed], ddof=1))
        out[gname] = g
    return out


def paired_summary(a: dict[str, np.ndarray], b: dict[str, np.ndarray], scenes: np.ndarray,
                   groups: dict[str, np.ndarray], metrics, draws: int = 4000) -> dict:
    """{group: {metric: paired_bootstrap(a - b)}} for the metrics both have."""
    out = {}
    for gname, mask in groups.items():
        if mask.any():
            out[gname] = {m: paired_bootstrap(a[m][mask], b[m][mask], scenes[mask], draws)
                          for m in metrics if m in a and m in b}
    return out
