"""Data of `tritool bench policy`: the planning set -> shards -> autoencoder -> cached tokens per anchor frame.

Every stage writes into the work folder under a name that hashes everything it depends on, and reuses an
earlier result only when that hash and the stored options match (never output made with other inputs):

    WORK/planning-<h>/    tritool.synthetic.planning (nuScenes layout + scenarios.json)
    WORK/shards-<h>/      tritool ingest of it, held-out scenes in the val split
    WORK/ae-<h>/          tritool fit on the train split only (config.json lists train_scenes)
    WORK/tokens-<h>.pt    per anchor: the triplane, the 160 pooled patch tokens per image, trajectories
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F

from tritool.errors import TritoolError

PATCH_TOKENS_PER_IMAGE = 160


# ----------------------------------------------------------------------------------- trajectories
def sample_ego_trajectory(timestamps_ns, T_world_ego, t0_ns: int, past_steps: int, future_steps: int,
                          dt_ns: int = 100_000_000) -> dict:
    """The one place the benchmark samples ego trajectories: `tritool.tokens.trajectory.sample_trajectory`
    (the same rule as export-tokens: waypoint k at t0 + (k - past_steps) dt in the ego frame at t0; xy (S, 2),
    yaw (S,), valid (S,), t_ns (S,))."""
    from tritool.tokens.trajectory import sample_trajectory

    return sample_trajectory(np.asarray(timestamps_ns, dtype=np.int64), np.asarray(T_world_ego, dtype=np.float64),
                             int(t0_ns), past_steps, future_steps, dt_ns=dt_ns)


# ----------------------------------------------------------------------------------- fingerprints
def fingerprint(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


@dataclass
class Stages:
    data: Path
    shards: Path
    run: Path
    tokens: Path


def patch_grid(n_tokens: int, hf: int, wf: int) -> tuple[int, int]:
    """(rows, cols) with rows * cols = n_tokens whose aspect is closest to the feature map's (160 on 16x24 -> 10x16)."""
    pairs = [(r, n_tokens // r) for r in range(1, n_tokens + 1) if n_tokens % r == 0]
    return min(pairs, key=lambda p: abs(math.log(p[0] / p[1]) - math.log(hf / wf)))


def patch_tokens(features: torch.Tensor, n_tokens: int = PATCH_TOKENS_PER_IMAGE) -> torch.Tensor:
    """Encoder feature maps (N, C, Hf, Wf) -> (N * n_tokens, C): each map average-pooled to n_tokens cells
    (rows x cols from patch_grid), camera-major, row-major within an image (the paper's 160-per-image shape)."""
    N, C, hf, wf = features.shape
    r, c = patch_grid(n_tokens, hf, wf)
    return F.adaptive_avg_pool2d(features, (r, c)).flatten(2).transpose(1, 2).reshape(N * r * c, C)


# ----------------------------------------------------------------------------------- stages
def ensure_planning_data(work: Path, pcfg, workers: int | None, log: Callable[[str], None]) -> tuple[Path, dict]:
    from tritool.synthetic.planning import read_scenarios, write_planning_data

    d = work / f"planning-{fingerprint(pcfg.to_dict())}"
    if (d / "scenarios.json").is_file():
        doc = read_scenarios(d)
        if doc["config"] == json.loads(json.dumps(pcfg.to_dict())):
            log(f"planning scenes: reusing {d}")
            return d, doc
    log(f"planning scenes: rendering {pcfg.scenes} scenes x {pcfg.frames} frames x {len(pcfg.cameras)} cameras")
    summary = write_planning_data(d, pcfg, workers=workers)
    log(f"planning scenes: {summary['images']} images at {summary['images_per_s']:.1f} images/s -> {d}")
    return d, read_scenarios(d)


def ensure_shards(data_dir: Path, shards: Path, heldout: list[str], log) -> Path:
    from tritool.data.ingest import IngestOptions, ingest
    from tritool.data.shards import ShardSet
    from tritool.data.sources import open_source

    if (shards / "manifest.json").is_file():
        ds = ShardSet(shards)
        if sorted(ds.scenes("val")) == sorted(heldout):
            log(f"shards: reusing {shards}")
            return shards
        shutil.rmtree(shards)
    src = open_source(data_dir / "nuscenes", "nuscenes")
    ingest(src, shards, IngestOptions(val_scenes=list(heldout), command="tritool bench policy (ingest)"))
    log(f"shards: ingested -> {shards}")
    return shards


def ensure_autoencoder(shards: Path, run: Path, fit_cfg, heldout: list[str], log) -> Path:
    from tritool.engine.config import fit_config_to_dict
    from tritool.engine.checkpoint import FINAL, checkpoints
    from tritool.engine.train import fit

    want = fit_config_to_dict(fit_cfg)
    if (run / "config.json").is_file():
        have = json.loads((run / "config.json").read_text())
        same = {k: have.get(k) for k in want} == json.loads(json.dumps(want))
        if same and (run / FINAL).is_file():
            log(f"autoencoder: reusing {run}")
            return run / FINAL
        if not same:
            shutil.rmtree(run)
    resume = run.exists() and bool(checkpoints(run))
    log(f"autoencoder: fit {fit_cfg.train.steps} steps on the train scenes ({'resume' if resume else 'new'}) -> {run}")
    fit(shards, run, fit_cfg, resume=resume)
    trained = json.loads((run / "config.json").read_text()).get("train_scenes", [])
    leak = sorted(set(trained) & set(heldout))
    if leak:  # the whole benchmark rests on this
        raise TritoolError(f"autoencoder trained on held-out scenes {leak}", run)
    return run / FINAL


def encode_anchors(ckpt: Path, shards: Path, scenes: list[dict], out: Path, log,
                   past_steps: int = 10, future_steps: int = 50) -> dict:
    """Encode every anchor frame once: triplane planes (float16), pooled patch tokens (float16), trajectories.

    Returns {"scene", "scenario", "frame_index" (lists), "xy" (A, S, 2), "yaw" (A, S), "planes_xy/xz/yz",
    "patch" (A, N*160, C), "cameras", "checkpoint_sha256"}; cached in `out` (torch.save of tensors and lists,
    read back with weights_only=True)."""
    from tritool.data.dataset import FrameDataset
    from tritool.atomic import atomic_path
    from tritool.data.shards import ShardSet, sha256_file
    from tritool.engine.checkpoint import load_model

    ck_sha = sha256_file(ckpt)
    key = fingerprint({"ckpt": ck_sha, "scenes": [(s["name"], s["anchor_frames"]) for s in scenes],
                       "past": past_steps, "future": future_steps, "patch_tokens": PATCH_TOKENS_PER_IMAGE})
    if out.is_file():
        try:
            cached = torch.load(out, map_location="cpu", weights_only=True)
        except Exception:  # a torn or foreign file: encode again
            cached = None
        if isinstance(cached, dict) and cached.get("key") == key:
            log(f"tokens: reusing {out}")
            return cached
    model, cfg, _ = load_model(ckpt, "cpu")
    ds = FrameDataset(shards, split=None, cameras="all", image_hw=tuple(cfg.model.image_hw),
                      scenes=[s["name"] for s in scenes], motion_compensation=cfg.train.motion_compensation)
    index = {(r.scene, r.frame_index): i for i, r in enumerate(ds.refs)}
    shard_set = ShardSet(shards)
    rows = {k: [] for k in ("scene", "scenario", "frame_index", "xy", "yaw", "planes_xy", "planes_xz", "planes_yz",
                            "patch")}
    with torch.no_grad():
        for s in scenes:
            refs = sorted(shard_set.refs(scenes=[s["name"]]), key=lambda r: r.frame_index)
            cols = [shard_set.read_columns(r, ["timestamp_ns", "T_world_ego"]) for r in refs]
            ts = np.array([c["timestamp_ns"] for c in cols], dtype=np.int64)
            poses = np.stack([np.asarray(c["T_world_ego"], dtype=np.float64).reshape(4, 4) for c in cols])
            items = []
            for a in s["anchor_frames"]:
                if (s["name"], a) not in index:
                    raise TritoolError(f"scene {s['name']} has no frame {a} in the shards", shards)
                tr = sample_ego_trajectory(ts, poses, int(ts[a]), past_steps, future_steps)
                if not np.all(tr["valid"]):
                    raise TritoolError(f"scene {s['name']} frame {a}: trajectory not valid over 1 s past + 5 s future",
                                       shards)
                items.append(ds[index[(s["name"], a)]])
                rows["scene"].append(s["name"])
                rows["scenario"].append(s["scenario"])
                rows["frame_index"].append(int(a))
                rows["xy"].append(torch.from_numpy(np.asarray(tr["xy"], dtype=np.float32)))
                rows["yaw"].append(torch.from_numpy(np.asarray(tr["yaw"], dtype=np.float32)))
            for chunk in range(0, len(items), 8):  # a scene's anchors in batches (the encoder is per-sample exact)
                part = items[chunk:chunk + 8]
                imgs = torch.stack([it["images"] for it in part])
                planes = model.encode(imgs, torch.stack([it["K"] for it in part]),
                                      torch.stack([it["T_ego_cam"] for it in part]))
                feats = model.encoder(imgs.flatten(0, 1))
                for j in range(len(part)):
                    for name, p in zip(("planes_xy", "planes_xz", "planes_yz"), planes):
                        rows[name].append(p[j].half())
                    n = imgs.shape[1]
                    rows["patch"].append(patch_tokens(feats[j * n:(j + 1) * n]).half())
    doc = {k: (torch.stack(v) if v and torch.is_tensor(v[0]) else v) for k, v in rows.items()}
    doc.update(key=key, cameras=list(ds.cameras), checkpoint_sha256=ck_sha, image_hw=list(cfg.model.image_hw),
               grid=list(model.grid_spec.shape), feat_dim=int(cfg.model.feat_dim),
               encoder_channels=int(model.encoder.out_channels))
    with atomic_path(out) as tmp:
        torch.save(doc, tmp)
    log(f"tokens: encoded {len(doc['scene'])} anchor frames -> {out}")
    return doc
