"""Data of `tritool bench policy`: the planning set -> shards -> autoencoder -> encoded anchors.

Every stage writes into the work folder under a name that hashes everything it depends on, and reuses an
earlier result only when that hash and the stored options match (never output made with other inputs):

    WORK/planning-<h>/    tritool.synthetic.planning (nuScenes layout + scenarios.json), anchor frames only
    WORK/shards-<h>/      tritool ingest of it, the policies' validation and held-out scenes in the val split
    WORK/ae-<h>/          tritool fit on the train split only (config.json lists train_scenes)
    WORK/anchors-<h>.pt   per anchor: image features, triplane, trajectory, objects (tritool.policy.samples)

Anchors are encoded exactly as `tritool export-tokens` encodes a frame: the same loader (`frame_loader`, the
run's motion compensation), one frame per call of `tritool.tokens.encode.encode_frames`; the triplane
variants then read `token_arrays`' bytes of the float16 planes (tests/test_policy_bench.py compares them with
an export of the same frames). Trajectories are sampled by `tritool.tokens.trajectory.sample_trajectory` from
the ego pose the planning set records at every frame (only the anchors have images).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from tritool.bench.stages import autoencoder_stage, cached_stage, stage_hash
from tritool.errors import TritoolError
from tritool.synthetic.scenarios import FUTURE_STEPS, PAST_STEPS


def fingerprint(obj) -> str:
    """The hash in every stage's path (bench/stages.stage_hash, 16 digits)."""
    return stage_hash(obj, 16)


# ----------------------------------------------------------------------------------- stages
def ensure_planning_data(work: Path, pcfg, workers: int | None, log: Callable[[str], None]) -> tuple[Path, dict]:
    from tritool.synthetic.planning import read_scenarios, write_planning_data

    d = work / f"planning-{fingerprint(pcfg.to_dict())}"

    def reuse():
        if (d / "scenarios.json").is_file():
            doc = read_scenarios(d)
            if doc["config"] == json.loads(json.dumps(pcfg.to_dict())):
                return d, doc
        return None

    def render(resume: bool):
        log(f"planning scenes: rendering {pcfg.scenes} scenes ({pcfg.render} frames) x {len(pcfg.cameras)} cameras")
        summary = write_planning_data(d, pcfg, workers=workers)
        log(f"planning scenes: {summary['images']} images at {summary['images_per_s']:.1f} images/s -> {d}")
        return d, read_scenarios(d)

    return cached_stage(d, reuse=reuse, run=render, log=log, reused=f"planning scenes: reusing {d}")


def ensure_shards(data_dir: Path, shards: Path, not_trained: list[str], log) -> Path:
    from tritool.data.frame_shards import ShardSet
    from tritool.data.sources import open_source
    from tritool.jobs.ingest import IngestOptions, ingest

    def same_split() -> bool:
        return sorted(ShardSet(shards).scenes("val")) == sorted(not_trained)

    def run(resume: bool) -> Path:
        src = open_source(data_dir / "nuscenes", "nuscenes")
        ingest(src, shards, IngestOptions(val_scenes=list(not_trained), command="tritool bench policy (ingest)"))
        log(f"shards: ingested -> {shards}")
        return shards

    finished = lambda: (shards / "manifest.json").is_file()  # noqa: E731
    return cached_stage(shards, reuse=lambda: shards if finished() and same_split() else None, run=run, log=log,
                        reused=f"shards: reusing {shards}", stale=lambda: finished() and not same_split())


def ensure_autoencoder(shards: Path, run: Path, fit_cfg, not_trained: list[str], log) -> Path:
    """The planning benchmark's tokenizer (bench/stages.autoencoder_stage), trained on the train split only."""
    from tritool.engine.checkpoint import FINAL

    trained = autoencoder_stage(
        shards, run, fit_cfg, log, reused=f"autoencoder: reusing {run}",
        training=lambda resume: f"autoencoder: fit {fit_cfg.train.steps} steps on the train scenes "
                                f"({'resume' if resume else 'new'}) -> {run}")
    if trained is not None:
        scenes = json.loads((run / "config.json").read_text()).get("train_scenes", [])
        leak = sorted(set(scenes) & set(not_trained))
        if leak:  # the whole benchmark rests on this
            raise TritoolError(f"autoencoder trained on validation / held-out scenes {leak}", run)
    return run / FINAL


# ----------------------------------------------------------------------------------- anchors
def encode_anchors(ckpt: Path, shards: Path, scenes: list[dict], out: Path, log, lift_state: bool = False) -> dict:
    """Encode every anchor frame once (see the module docstring) -> the document of tritool.policy.samples,
    cached in `out` (torch.save of tensors, lists and numbers; read back with weights_only=True)."""
    from tritool.store.writer import sha256_file

    ck_sha = sha256_file(ckpt)
    key = fingerprint({"ckpt": ck_sha, "scenes": [(s["name"], s["anchor_frames"]) for s in scenes],
                       "past": PAST_STEPS, "future": FUTURE_STEPS, "lift_state": lift_state, "version": 2})

    def reuse():
        if not out.is_file():
            return None
        try:
            cached = torch.load(out, map_location="cpu", weights_only=True, mmap=True)
        except Exception:  # a torn or foreign file: encode again
            return None
        return cached if isinstance(cached, dict) and cached.get("key") == key else None

    return cached_stage(out, reuse=reuse, log=log, reused=f"anchors: reusing {out}",
                        run=lambda resume: _encode_anchors(ckpt, ck_sha, key, shards, scenes, out, log, lift_state))


ANCHOR_COLUMNS = ("scene", "scenario", "group", "frame_index", "timestamp_ns", "maneuver_start_s", "xy", "yaw",
                  "objects", "objects_valid", "features", "planes_xy", "planes_xz", "planes_yz", "K", "T_ego_cam",
                  "lift_state")


def _encode_anchors(ckpt: Path, ck_sha: str, key: str, shards: Path, scenes: list[dict], out: Path, log,
                    lift_state: bool) -> dict:
    from tritool.atomic import atomic_path
    from tritool.data.dataset import frame_loader
    from tritool.data.frame_shards import ShardSet
    from tritool.engine.checkpoint import load_model

    model, cfg, _ = load_model(ckpt, "cpu")
    model.eval()
    shard_set = ShardSet(shards)
    cams = list(shard_set.camera_names)
    image_hw = tuple(cfg.model.image_hw)
    M = max([len(s["objects"]) for s in scenes] + [1])
    rows: dict[str, list] = {k: [] for k in ANCHOR_COLUMNS}
    first_set = len(model.lifting.sets) - 1
    n_done = 0
    for s in scenes:
        loader = frame_loader(shard_set, _anchor_refs(shard_set, s, shards), cams, image_hw,
                              motion_compensation=cfg.train.motion_compensation, workers=0)
        for a, frame in zip(s["anchor_frames"], loader):
            _add_anchor(rows, model, s, a, frame, M, image_hw, first_set, lift_state)
            n_done += 1
        loader.close()
    doc = {k: (torch.stack(v) if v and torch.is_tensor(v[0]) else v) for k, v in rows.items() if v or k != "lift_state"}
    doc.update(key=key, cameras=cams, checkpoint=str(ckpt), checkpoint_sha256=ck_sha, image_hw=list(image_hw),
               grid=list(model.grid_spec.shape), feat_dim=int(cfg.model.feat_dim), lift_first_set=first_set,
               encoder_channels=int(model.encoder.out_channels), motion_compensation=cfg.train.motion_compensation,
               past_steps=PAST_STEPS)
    with atomic_path(out) as tmp:
        torch.save(doc, tmp)
    log(f"anchors: encoded {n_done} anchor frames -> {out}")
    return torch.load(out, map_location="cpu", weights_only=True, mmap=True)


def _anchor_refs(shard_set, s: dict, shards: Path) -> list:
    """The shard rows of a scene's anchor frames, found by timestamp."""
    by_time = {int(shard_set.read_columns(r, ["timestamp_ns"])["timestamp_ns"]): r
               for r in shard_set.refs(scenes=[s["name"]])}
    stamps = s["frames"]["timestamp_ns"]
    refs = []
    for a in s["anchor_frames"]:
        if stamps[a] not in by_time:
            raise TritoolError(f"scene {s['name']} has no frame at anchor {a} ({stamps[a]} ns) in the shards", shards)
        refs.append(by_time[stamps[a]])
    return refs


def _add_anchor(rows: dict, model, s: dict, a: int, frame: dict, M: int, image_hw, first_set: int,
                lift_state: bool) -> None:
    """One anchor's row: its trajectory and objects, image features, float16 planes, calibration."""
    from tritool.synthetic.planning import anchor_trajectory
    from tritool.tokens.encode import encode_frames

    images, K, T = frame["images"][None], frame["K"][None], frame["T_ego_cam"][None]
    enc = encode_frames(model, images, K, T)
    tr = anchor_trajectory(s, a, PAST_STEPS, FUTURE_STEPS)
    objs = np.zeros((M, FUTURE_STEPS + 1, 5))
    valid = np.zeros(M, bool)
    objs[: len(tr["objects"])], valid[: len(tr["objects"])] = tr["objects"], True
    start = s["params"].get("maneuver_start_s")
    rows["scene"].append(s["name"])
    rows["scenario"].append(s["scenario"])
    rows["group"].append(s.get("group", s["scenario"]))
    rows["frame_index"].append(int(a))
    rows["timestamp_ns"].append(int(s["frames"]["timestamp_ns"][a]))
    rows["maneuver_start_s"].append(float("nan") if start is None else float(start))
    rows["xy"].append(torch.from_numpy(tr["xy"]))
    rows["yaw"].append(torch.from_numpy(tr["yaw"]))
    rows["objects"].append(torch.from_numpy(objs))
    rows["objects_valid"].append(torch.from_numpy(valid))
    rows["features"].append(enc.features[0].half())
    for p, plane in zip(("xy", "xz", "yz"), enc.planes):
        rows[f"planes_{p}"].append(plane[0].half())
    rows["K"].append(K[0])
    rows["T_ego_cam"].append(T[0])
    if lift_state:
        with torch.no_grad():
            q = model.lifting.query_states(enc.features, K, T, image_hw, first_set)
        rows["lift_state"].append(q[0].half())
