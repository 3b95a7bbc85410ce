"""`tritool bench capacity`: the capacity ladder, where reconstruction loses on real images.

On the same frames, grid, D_f and renderer (one model preset + overrides):
  (a) the ceiling: the planes of every training frame optimised directly, with one renderer trained from
      scratch with them (engine/autodecode.py: no image encoder, no lifting): what this triplane and renderer
      can hold at all. A bounded run is a lower bound of it; its convergence curve is in the outputs;
  (b) the autoencoder (`fit`, the same preset) on those training frames: amortisation loss = a - b;
  (c) the same autoencoder on held-out frames (scenes it never trained on): generalisation loss = b - c;
beside the floors on the same images (engine/baselines.py): mean colour (per camera over the training
scenes), the previous frame (the frame just before on the same rig, also across a log split into a trained
and a held-out scene) and bicubic upsampling at the triplane's float count (equal budget), every image scored
as eval-recon scores it (metrics/scoring.py). PSNR / SSIM per camera and mean (SPEC §6), at the training size
and a larger one, plus where the pixels' content lies (bench/footprint.py) from depth labels when the frames
have them, else from stage (a)'s rendered depth.

Outputs in the work folder: capacity.json (everything), capacity.md (the tables), strip_<stage>.png (one
frame per stage: ground truth | reconstruction | |error| x4 | depth, rows = cameras), curve.png (stage a's
convergence, and the autoencoder's training PSNR), footprint.png. The autoencoder trains in
WORK/ae-<hash of its config and scenes>/ and is reused by a rerun with the same config (resumed if it was
cut short; bench/stages.py); `run=` scores an existing run instead (its own scenes).

CPU seconds per step are process CPU time (every thread; the autoencoder's frames decode in-process,
`train.num_workers=0`, so its CPU time counts the decode too) over steps.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from tritool.bench.footprint import footprint_statistics
from tritool.bench.harness import machine
from tritool.bench.stages import autoencoder_stage, stage_hash
from tritool.data.dataset import FrameDataset, resolve_cameras, size_key
from tritool.data.frame_shards import ShardSet, manifest_hash
from tritool.engine.autodecode import AutodecodeConfig, autodecode, converged_note, render_frames
from tritool.engine.baselines import (FLOORS, PREVIOUS_FRAME_RULE, PreviousViews, equal_budget_is_exact,
                                      floor_images, previous_frame_refs, train_mean_colours, triplane_floats)
from tritool.engine.checkpoint import load_run
from tritool.engine.config import fit_config_to_dict, get_fit_preset, override_fit
from tritool.errors import TritoolError, printable
from tritool.metrics.scoring import check_score_sizes, score_image, summary
from tritool.metrics.tables import markdown_table, number

STAGES = ("a", "b", "c")
STAGE_NAMES = {"a": "(a) ceiling: auto-decoding", "b": "(b) autoencoder, training frames",
               "c": "(c) autoencoder, held-out frames"}
FLOORS = ("mean_colour", "previous_frame", "equal_budget")
FLOOR_NAMES = {"mean_colour": "mean colour", "previous_frame": "previous frame",
               "equal_budget": "bicubic at equal budget"}
LARGER_HW = (160, 256)


@dataclass
class CapacityConfig:
    data: Path
    work: Path
    preset: str = "cpu-small"
    overrides: list[str] = field(default_factory=list)  # fit's --set (model and train.*)
    scenes: list[str] | None = None  # only these scenes (trained ones and held-out ones)
    val_scenes: list[str] | None = None  # held out besides the manifest's val split
    frames: int = 4  # at most this many frames of the training scenes (stages a, b) and of the held-out ones (c)
    stages: tuple[str, ...] = STAGES
    autodecode: AutodecodeConfig = field(default_factory=AutodecodeConfig)
    ae_steps: int | None = None  # None: the preset's train.steps
    ae_minutes: float | None = None  # fit --time-budget-min
    run: Path | None = None  # score this fit run for (b), (c) instead of training one
    resolutions: list[tuple[int, int]] | None = None  # None: the training size and LARGER_HW (or 2x)
    patch: tuple[int, int, int] = (8, 8, 4)  # tokens per frame are reported at this patch size
    cams: str = "all"


def default_resolutions(train_hw: tuple[int, int]) -> list[tuple[int, int]]:
    H, W = train_hw
    larger = LARGER_HW if LARGER_HW[0] > H and LARGER_HW[1] > W else (2 * H, 2 * W)
    return [tuple(train_hw), larger]


def _tokens(grid_shape, patch) -> dict:
    from tritool.tokens.budget import token_budget

    try:
        b = token_budget(grid=tuple(grid_shape), patch=tuple(patch), cams=1)
    except TritoolError as e:
        return {"patch": list(patch), "per_frame": None, "why": e.message}
    return {"patch": list(patch), "per_frame": b["per_timestep"], "per_plane": b["per_plane"]}


def _scenes(cfg: CapacityConfig) -> tuple[list[str], list[str], list[str]]:
    """(train scenes, held-out scenes, fit's --val-scenes): fit's held-out rule (train.run_scenes), then
    restricted to cfg.scenes; scenes outside cfg.scenes are passed to fit as held out, so it trains on exactly
    the training scenes listed."""
    from tritool.engine.train import run_scenes

    train, heldout = run_scenes(cfg.data, cfg.val_scenes)
    if cfg.scenes:
        have = set(train) | set(heldout)
        unknown = sorted(set(cfg.scenes) - have)
        if unknown:
            raise TritoolError(f"--scenes: unknown scene(s) {unknown}; have {sorted(have)}", cfg.data)
        keep = set(cfg.scenes)
        if not keep & set(train):
            raise TritoolError(f"--scenes {cfg.scenes}: none of them is a training scene (training: {train})",
                               cfg.data)
        train, heldout = [s for s in train if s in keep], [s for s in heldout if s in keep]
    fit_val = sorted(set(cfg.val_scenes or []) | (set(run_scenes(cfg.data, cfg.val_scenes)[0]) - set(train)))
    return train, heldout, fit_val


def _items(ds, refs, cameras, hws, motion_compensation, max_pixels) -> list[dict]:
    fd = FrameDataset(ds, split=None, cameras=cameras, image_hw=hws[0], extra_hw=hws[1:], with_depth=True,
                      motion_compensation=motion_compensation, max_pixels=max_pixels, refs=refs)
    return [fd[i] for i in range(len(fd))]


def _view(item: dict, hw, train_hw) -> dict:
    return item if tuple(hw) == tuple(train_hw) else item["extra"][size_key(hw)]


def _render_model(model, items, hws, train_hw) -> dict:
    """The autoencoder: encode each frame at the training size, render every camera at each size."""
    out = {size_key(hw): ([], []) for hw in hws}
    with torch.no_grad():
        for it in items:
            planes = model.encode(it["images"][None], it["K"][None], it["T_ego_cam"][None])
            for hw in hws:
                v = _view(it, hw, train_hw)
                rgb, depth, _ = model.renderer.render_image(planes, v["K"][None], it["T_ego_cam"][None], *hw)
                out[size_key(hw)][0].append(rgb[0].clamp(0, 1))
                out[size_key(hw)][1].append(depth[0])
    return {k: (torch.stack(r), torch.stack(d)) for k, (r, d) in out.items()}


def _render_autodecoded(res, items, hws, train_hw) -> dict:
    planes = res.planes(list(range(len(items))))
    out = {}
    for hw in hws:
        key = None if tuple(hw) == tuple(train_hw) else size_key(hw)
        rgb, depth, opacity = render_frames(res.renderer, planes, items, key=key)
        out[size_key(hw)] = (rgb, depth, opacity)
    return out


def _fit_autoencoder(cfg: CapacityConfig, fit_cfg, fit_val: list[str], train: list[str], log) -> tuple[Path, dict]:
    """Train (or reuse, or resume) the ladder's autoencoder in WORK/ae-<hash>; returns (run dir, cost)."""
    from tritool.atomic import write_json_atomic
    from tritool.engine.checkpoint import checkpoints

    tc = fit_cfg.train
    tc = dataclasses.replace(tc, val_scenes=fit_val or None, num_workers=0,
                             steps=cfg.ae_steps if cfg.ae_steps else tc.steps,
                             time_budget_s=cfg.ae_minutes * 60.0 if cfg.ae_minutes else tc.time_budget_s)
    fit_cfg = dataclasses.replace(fit_cfg, train=tc)
    key = {"fit": fit_config_to_dict(fit_cfg), "train_scenes": train, "manifest": manifest_hash(Path(cfg.data))}
    run_dir = Path(cfg.work) / f"ae-{stage_hash(key, 12)}"
    cost_file = run_dir / "capacity_cost.json"
    done = checkpoints(run_dir)
    start = int(done[-1].stem.split("-")[-1]) if done else 0  # checkpoints/step-0000250.pt
    cpu0, wall0 = time.process_time(), time.perf_counter()
    last = autoencoder_stage(
        cfg.data, run_dir, fit_cfg, log, reused=f"(b) reusing the autoencoder in {run_dir}",
        training=lambda resume: f"(b) training the autoencoder in {run_dir} "
                                f"({f'resumed at step {start}' if resume else 'new'}, {tc.steps} steps at most"
                                f"{f', {cfg.ae_minutes:g} min budget' if cfg.ae_minutes else ''})",
        finished=cost_file.exists,
        on_step=lambda m: log(f"(b) step {m['step']}/{m['steps_total']}: training-ray PSNR "
                              f"{m['train_psnr']:.2f} dB") if m["step"] % 250 == 0 else None)
    if last is None:
        return run_dir, json.loads(cost_file.read_text())
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    resumed = bool(done)
    steps_here = max(1, int(last.get("step", start)) - start)
    cost = {"steps": int(last.get("step", start)), "steps_timed": steps_here, "wall_s": wall, "cpu_s": cpu,
            "cpu_s_per_step": cpu / steps_here, "wall_s_per_step": wall / steps_here,
            "stopped_by": last.get("stopped_by"), "resumed_at": start if resumed else None}
    write_json_atomic(cost_file, cost)
    return run_dir, cost


def _train_curve(run_dir: Path) -> list[dict]:
    out = []
    p = Path(run_dir) / "metrics.jsonl"
    if p.exists():
        for line in p.read_text().splitlines():
            m = json.loads(line)
            out.append({"step": m["step"], "train_psnr": m.get("train_psnr"), "seconds": m.get("train_elapsed_s")})
    return out


def _row(method: str, frame_set: str, ref, key: str, camera: str, gt: np.ndarray, pred: np.ndarray) -> dict:
    return {"method": method, "frames": frame_set, "scene": ref.scene, "frame_index": ref.frame_index,
            "resolution": key, "camera": camera, **score_image(gt, pred)}


def _gt(item, hw, train_hw, k: int) -> np.ndarray:
    return _view(item, hw, train_hw)["images"][k].permute(1, 2, 0).numpy().astype(np.float64)


def _stage_rows(rows: list, stage: str, frame_set: str, items, refs, preds_by_hw: dict, cameras, train_hw) -> None:
    """Rows of a stage's renderings: preds_by_hw[size key] (frames, cameras, 3, H, W)."""
    for fi, (it, ref) in enumerate(zip(items, refs)):
        for key, pred in preds_by_hw.items():
            hw = tuple(int(x) for x in key.split("x"))
            for k, c in enumerate(cameras):
                rows.append(_row(stage, frame_set, ref, key, c, _gt(it, hw, train_hw, k),
                                 pred[fi, k].permute(1, 2, 0).numpy().astype(np.float64)))


def _floor_rows(rows: list, lad: "_Ladder", frame_set: str, items, refs, prev: list[dict]) -> None:
    """Rows of the floors (engine/baselines.floor_images) on one frame set, per size and floor; no equal
    budget where it holds the images exactly (capacity.json "equal_budget_exact")."""
    n = len(lad.cameras)
    for hw in lad.hws:
        key = size_key(hw)
        by_floor: dict[str, list] = {f: [] for f in FLOORS}
        for fi, (it, ref) in enumerate(zip(items, refs)):
            for k, c in enumerate(lad.cameras):
                gt = _gt(it, hw, lad.train_hw, k)
                p = prev[fi].get(key, {}).get(c)
                p = None if p is None else p.permute(1, 2, 0).numpy().astype(np.float64)
                for f, pred in floor_images(gt, c, lad.means, p, n, lad.floats,
                                            equal_budget=not equal_budget_is_exact(lad.floats, n, hw)).items():
                    by_floor[f].append(_row(f, frame_set, ref, key, c, gt, pred))
        for f in FLOORS:
            rows += by_floor[f]


def summarise(rows: list[dict], cameras: list[str]) -> list[dict]:
    """Mean/std per (frame set, size, stage or floor), and per camera with rows (metrics.scoring.summary)."""
    out = []
    keys = sorted({(r["frames"], r["resolution"], r["method"]) for r in rows},
                  key=lambda k: (k[0] != "train", [int(x) for x in k[1].split("x")], k[2]))
    for frame_set, res, method in keys:
        sel = [r for r in rows if (r["frames"], r["resolution"], r["method"]) == (frame_set, res, method)]
        s = summary(sel, ("psnr", "ssim"), cameras, every_camera=False)
        out.append({"frames": frame_set, "resolution": res, "method": method, "images": s["images"],
                    "frame_count": s["frames"], **{k: v for k, v in s.items() if k.endswith(("_mean", "_std"))},
                    "per_camera": s["per_camera"]})
    return out


def _entry(summary, frame_set, res, method):
    return next((e for e in summary if (e["frames"], e["resolution"], e["method"]) == (frame_set, res, method)), None)


@dataclass
class _Ladder:
    """What every stage of one ladder shares: config, data, scenes, frames, sizes, and the floors' inputs."""

    cfg: CapacityConfig
    fit_cfg: object
    ds: ShardSet
    run: object  # an existing run (--run) or None
    train_scenes: list[str]
    heldout_scenes: list[str]
    fit_val: list[str]
    cameras: list[str]
    train_hw: tuple[int, int]
    hws: list[tuple[int, int]]
    train_refs: list
    held_refs: list
    train_items: list[dict]
    held_items: list[dict]
    floats: int
    means: dict = field(default_factory=dict)


def run_capacity(cfg: CapacityConfig, log: Callable[[str], None] = print) -> tuple[dict, dict]:
    """The ladder; returns (result for capacity.json, pictures for write_outputs)."""
    load0 = os.getloadavg()
    t_start = time.perf_counter()
    lad = _ladder(cfg, log)
    rows: list[dict] = []
    pictures: dict = {}
    stages: dict = {}
    previous = _floors(lad, rows)
    rendered_depth = _stage_a(lad, rows, pictures, stages, log) if "a" in cfg.stages else None
    if any(s in cfg.stages for s in ("b", "c")):
        rendered_b = _stages_bc(lad, rows, pictures, stages, log)
        rendered_depth = rendered_depth or rendered_b  # the ceiling's depth first
    result: dict = {"stages": stages, "footprint": _footprint(lad, rendered_depth)}
    summary_ = summarise(rows, lad.cameras)
    result.update(_summary_fields(lad, summary_, rows, previous))
    result.update({"machine": {**machine(), "loadavg_start": load0, "loadavg_end": os.getloadavg()},
                   "wall_s": time.perf_counter() - t_start})
    return result, pictures


def _ladder(cfg: CapacityConfig, log) -> _Ladder:
    """Checks, scenes, the frames of each set and their items at every size, before any training."""
    stages = tuple(cfg.stages)
    bad = sorted(set(stages) - set(STAGES))
    if bad or not stages:
        raise TritoolError(f"--stages: unknown stage(s) {bad}; choose from {', '.join(STAGES)}")
    check_score_sizes(cfg.resolutions or [], "--resolution")  # before any training, as eval-recon checks
    fit_cfg = override_fit(get_fit_preset(cfg.preset), list(cfg.overrides))
    ds = ShardSet(cfg.data)
    train_scenes, heldout_scenes, fit_val = _scenes(cfg)
    run = None
    if cfg.run is not None and any(s in stages for s in ("b", "c")):
        run = load_run(cfg.run)
        fit_cfg = run.cfg
        train_scenes = [s for s in ds.scenes() if s in set(run.train_scenes or [])]
        heldout_scenes = [s for s in ds.scenes() if s in set(run.heldout_scenes or [])]
        if cfg.scenes:
            train_scenes = [s for s in train_scenes if s in set(cfg.scenes)]
            heldout_scenes = [s for s in heldout_scenes if s in set(cfg.scenes)]
        if not train_scenes:
            raise TritoolError(f"--run trained on {run.train_scenes}, none of which is in --data", cfg.data)
    mc, tc = fit_cfg.model, fit_cfg.train
    train_hw = tuple(mc.image_hw)
    check_score_sizes([train_hw], "the training size (model.image_hw)")
    hws = [tuple(h) for h in (cfg.resolutions or default_resolutions(train_hw))]
    if hws[0] != train_hw:
        hws = [train_hw] + [h for h in hws if h != train_hw]
    cameras = resolve_cameras(ds.camera_names, run.cameras if run is not None and run.cameras else cfg.cams)
    train_refs = ds.refs(scenes=train_scenes)[: cfg.frames]
    held_refs = ds.refs(scenes=heldout_scenes)[: cfg.frames] if heldout_scenes else []
    if "c" in stages and not held_refs:
        raise TritoolError("stage (c) needs held-out frames: the manifest's val scenes or --val-scenes "
                           f"(scenes: {ds.scenes()})", cfg.data)
    log(f"frames: train {[(r.scene, r.frame_index) for r in train_refs]}, held out "
        f"{[(r.scene, r.frame_index) for r in held_refs]}; cameras {cameras}; sizes {[size_key(h) for h in hws]}")
    items = [_items(ds, refs, cameras, hws, tc.motion_compensation, tc.max_image_pixels) if refs else []
             for refs in (train_refs, held_refs)]
    return _Ladder(cfg, fit_cfg, ds, run, train_scenes, heldout_scenes, fit_val, cameras, train_hw, hws, train_refs,
                   held_refs, items[0], items[1], triplane_floats(mc.grid_spec().shape, mc.feat_dim))


def _floors(lad: _Ladder, rows: list) -> dict:
    """The floors' rows on both frame sets; returns each frame's previous frame (or None)."""
    tc = lad.fit_cfg.train
    lad.means = train_mean_colours(lad.ds, lad.cameras, lad.train_scenes, max_pixels=tc.max_image_pixels)
    previous = previous_frame_refs(lad.ds, lad.train_refs + lad.held_refs)
    prev_views = PreviousViews(lad.ds, lad.cameras, lad.hws, tc.max_image_pixels)
    for frame_set, items, refs in (("train", lad.train_items, lad.train_refs),
                                   ("heldout", lad.held_items, lad.held_refs)):
        if items:
            _floor_rows(rows, lad, frame_set, items, refs,
                        [prev_views.get(previous[(r.scene, r.frame_index)]) for r in refs])
    return previous


def _stage_a(lad: _Ladder, rows: list, pictures: dict, stages: dict, log):
    """(a) the ceiling: auto-decoding of the training frames. Returns its rendered depth at the training size."""
    ad = lad.cfg.autodecode
    log(f"(a) auto-decoding {len(lad.train_items)} frame(s): {ad.steps} steps at most, planes lr {ad.lr_planes:g}")
    res = autodecode(lad.train_items, lad.fit_cfg, ad,
                     on_step=lambda p: log(f"(a) step {p['step']}: PSNR {p['psnr']:.2f} dB ({p['seconds']:.0f} s)"))
    preds = _render_autodecoded(res, lad.train_items, lad.hws, lad.train_hw)
    _stage_rows(rows, "a", "train", lad.train_items, lad.train_refs, {k: v[0] for k, v in preds.items()}, lad.cameras,
                lad.train_hw)
    pictures["a"] = (lad.train_items[0], lad.train_refs[0], {k: (v[0][0], v[1][0]) for k, v in preds.items()})
    stages["a"] = {"steps": res.steps, "seconds": res.seconds, "cpu_s": res.cpu_seconds,
                   "cpu_s_per_step": res.cpu_s_per_step, "curve": res.curve, "converged": converged_note(res.curve),
                   "config": dataclasses.asdict(ad)}
    return ("a", preds[size_key(lad.train_hw)])


def _stages_bc(lad: _Ladder, rows: list, pictures: dict, stages: dict, log):
    """(b), (c): the autoencoder (trained here, or --run) on the training and the held-out frames. Returns
    its rendered depth on the training frames (None without stage b)."""
    run = lad.run
    if run is None:
        run_dir, cost = _fit_autoencoder(lad.cfg, lad.fit_cfg, lad.fit_val, lad.train_scenes, log)
        run = load_run(run_dir)
    else:
        cost = {"note": "an existing run (--run): its training cost is not measured here"}
    model = run.model.eval()
    rendered_depth = None
    for st, frame_set, items, refs in (("b", "train", lad.train_items, lad.train_refs),
                                       ("c", "heldout", lad.held_items, lad.held_refs)):
        if st not in lad.cfg.stages or not items:
            continue
        preds = _render_model(model, items, lad.hws, lad.train_hw)
        _stage_rows(rows, st, frame_set, items, refs, {k: v[0] for k, v in preds.items()}, lad.cameras, lad.train_hw)
        pictures[st] = (items[0], refs[0], {k: (v[0][0], v[1][0]) for k, v in preds.items()})
        if st == "b":
            rendered_depth = ("b", preds[size_key(lad.train_hw)])
    stages["b"] = {"run": str(run.path.parent), "steps": run.step, "cost": cost,
                   "train_curve": _train_curve(run.path.parent)}
    return rendered_depth


def _footprint(lad: _Ladder, rendered_depth) -> dict:
    """Where the content lies (training frames, training size): from depth labels, else a stage's rendering."""
    mc = lad.fit_cfg.model
    labels = any(bool((it["depth"] > 0).any()) for it in lad.train_items)
    # LiDAR labels (the only depth a source describes in its manifest record) are sparse: a pixel without a
    # point is unknown, not sky, so their shares are of the labelled pixels.
    sparse = labels and bool(lad.ds.manifest.get("source", {}).get("depth"))
    source = (("LiDAR depth labels, shares of the labelled pixels (no LiDAR return from the sky)" if sparse
               else "depth labels") if labels else
              (f"rendered depth of stage ({rendered_depth[0]}), surface where opacity >= 0.5" if rendered_depth else None))
    foot = {}
    if source:
        for k, c in enumerate(lad.cameras):
            per = []
            for fi, it in enumerate(lad.train_items):
                if labels:
                    d = it["depth"][k].numpy()
                else:
                    depth = rendered_depth[1][1][fi, k].numpy()
                    ok = (rendered_depth[1][2][fi, k].numpy() >= 0.5) if len(rendered_depth[1]) > 2 else depth > 0
                    d = np.where(ok, depth, 0.0)
                per.append(footprint_statistics(d, it["K"][k].numpy(), it["T_ego_cam"][k].numpy(), mc.grid_spec(),
                                                mc.render.n_samples, mc.render.near, labelled_only=sparse))
            foot[c] = _mean_stats(per)
    return {"source": source, "cameras": foot}


def _summary_fields(lad: _Ladder, summary_: list[dict], rows: list[dict], previous: dict) -> dict:
    """capacity.json's summary, losses and what names the ladder's inputs."""
    cfg, mc, cameras, hws, floats = lad.cfg, lad.fit_cfg.model, lad.cameras, lad.hws, lad.floats
    losses = {}
    for hw in hws:
        key = size_key(hw)
        a, b, c = (_entry(summary_, fs, key, st) for fs, st in (("train", "a"), ("train", "b"), ("heldout", "c")))
        losses[key] = {"amortisation_db": a["psnr_mean"] - b["psnr_mean"] if a and b else None,
                       "generalisation_db": b["psnr_mean"] - c["psnr_mean"] if b and c else None}
    grid = mc.grid_spec()
    return {
        "data": str(cfg.data), "manifest_sha256": manifest_hash(Path(cfg.data)), "preset": cfg.preset,
        "overrides": list(cfg.overrides), "fit_config": fit_config_to_dict(lad.fit_cfg),
        "train_scenes": lad.train_scenes, "heldout_scenes": lad.heldout_scenes,
        "train_frames": [[r.scene, r.frame_index] for r in lad.train_refs],
        "heldout_frames": [[r.scene, r.frame_index] for r in lad.held_refs],
        "cameras": cameras, "resolutions": [size_key(h) for h in hws], "grid": list(grid.shape),
        "feat_dim": mc.feat_dim, "triplane_floats": floats,
        "image_floats_per_frame": {size_key(hw): len(cameras) * 3 * hw[0] * hw[1] for hw in hws},
        "tokens": _tokens(grid.shape, cfg.patch),
        "equal_budget_exact": [size_key(hw) for hw in hws if equal_budget_is_exact(floats, len(cameras), hw)],
        "previous_frame_rule": PREVIOUS_FRAME_RULE,
        "previous_frames": {f"{r.scene}/{r.frame_index}": (None if p is None else [p.scene, p.frame_index])
                            for r in lad.train_refs + lad.held_refs for p in [previous[(r.scene, r.frame_index)]]},
        "summary": summary_, "losses": losses, "per_image": rows,
    }


def _mean_stats(per: list[dict]) -> dict:
    """Footprint statistics of one camera averaged over frames (shares: means; medians: means of medians)."""
    if len(per) == 1:
        return per[0]
    # shares weighted by the pixels each frame counted: equal for dense maps, the labelled pixels for sparse
    # labels (a frame whose camera got few LiDAR points should not weigh as much as one with many)
    w = np.array([p["pixels"] for p in per], dtype=np.float64)
    w = w / w.sum() if w.sum() > 0 else np.full(len(per), 1.0 / len(per))
    out = {"pixels": sum(p["pixels"] for p in per), "no_surface": float(np.dot(w, [p["no_surface"] for p in per])),
           "labelled": float(np.mean([p["labelled"] for p in per])), "labelled_only": per[0]["labelled_only"],
           "shares": {k: float(np.dot(w, [p["shares"][k] for p in per])) for k in per[0]["shares"]}, "bins": []}
    for i, b in enumerate(per[0]["bins"]):
        e = {"lo_m": b["lo_m"], "hi_m": b["hi_m"]}
        for k in b:
            if k in e:
                continue
            vals = [p["bins"][i][k] for p in per if p["bins"][i][k] is not None]
            e[k] = float(np.mean(vals)) if vals else None
        out["bins"].append(e)
    return out




# ------------------------------------------------------------------------------------------------ outputs


def _cell(result: dict, frame_set: str, res: str, method: str) -> str:
    e = _entry(result["summary"], frame_set, res, method)
    if e is None and method == "equal_budget" and res in result.get("equal_budget_exact", ()):
        return "exact: the triplane has as many floats as the images"
    return "-" if e is None else (f"{number(e['psnr_mean'])} / {number(e['ssim_mean'], 3)}"
                                  + (f" ({e['images']} img)" if method == "previous_frame" else ""))


def _ladder_rows(result: dict) -> list[list[str]]:
    """The ladder table's rows: stages (a), (b), (c), then the floors on each frame set."""
    s, st, res = result["summary"], result["stages"], result["resolutions"]

    def row(label, frame_set, method, steps="", cpu=""):
        n = next((e["frame_count"] for e in s if e["frames"] == frame_set and e["method"] == method),
                 next((e["frame_count"] for e in s if e["frames"] == frame_set), 0))  # an exact equal budget: no rows
        return [label, f"{'train' if frame_set == 'train' else 'held out'} ({n})",
                *[_cell(result, frame_set, r, method) for r in res], str(steps), cpu]

    rows = []
    if "a" in st:
        rows.append(row(STAGE_NAMES["a"], "train", "a", st["a"]["steps"], number(st["a"]["cpu_s_per_step"], 3)))
    if "b" in st:
        rows.append(row(STAGE_NAMES["b"], "train", "b", st["b"]["steps"],
                        number(st["b"]["cost"].get("cpu_s_per_step"), 3)))
        if any(e["method"] == "c" for e in s):
            rows.append(row(STAGE_NAMES["c"], "heldout", "c"))
    exact = bool(result.get("equal_budget_exact"))
    for frame_set in ("train", "heldout"):
        for f in FLOORS:
            if any(e["frames"] == frame_set and e["method"] == f for e in s) or (
                    f == "equal_budget" and exact and any(e["frames"] == frame_set for e in s)):
                rows.append(row(FLOOR_NAMES[f], frame_set, f))
    return rows


def _camera_table(result: dict) -> str:
    s, st, res = result["summary"], result["stages"], result["resolutions"]
    cols = [(m, r) for m in ("a", "b", "c") if m in st or (m == "c" and "b" in st) for r in res]
    rows = []
    for cam in result["cameras"]:
        cells = []
        for m, r in cols:
            e = _entry(s, "heldout" if m == "c" else "train", r, m)
            cells.append(number(e["per_camera"].get(cam, {}).get("psnr_mean")) if e else "-")
        rows.append([printable(cam), *cells])
    return markdown_table(["camera", *[f"{m} {r}" for m, r in cols]], rows)


def _footprint_table(result: dict) -> str:
    rows = []
    for cam, f in result["footprint"]["cameras"].items():
        mids = [b["pixels_per_cell"] for b in f["bins"] if b["lo_m"] in (5.0, 10.0) and b["pixels_per_cell"]]
        rows.append([printable(cam), *[f"{number(f['shares'][k] * 100, 1)}%" for k in ("inner", "outer", "beyond")],
                     number(float(np.mean(mids)) if mids else None, 1), f"{number(f['labelled'] * 100, 1)}%"])
    return markdown_table(["camera", "inner cells", "outer cells", "beyond the grid", "pixels per cell at 5-20 m",
                           "labelled"], rows)


def markdown(result: dict) -> str:
    """capacity.md: the ladder table, the losses, per camera PSNR, where the content lies."""
    res, st, tok = result["resolutions"], result["stages"], result["tokens"]
    lines = [f"# Capacity ladder: {printable(result['data'])}", "",
             f"preset `{printable(result['preset'])}`"
             + (f" with `{' '.join(printable(o) for o in result['overrides'])}`" if result["overrides"] else "")
             + f"; grid {'x'.join(map(str, result['grid']))}, D_f {result['feat_dim']}: "
             f"**{result['triplane_floats']:,} floats** per frame (the images hold "
             + ", ".join(f"{v:,} at {k}" for k, v in result["image_floats_per_frame"].items())
             + f"); tokens per frame at patch {','.join(map(str, tok['patch']))}: {tok['per_frame']}.", "",
             f"trained scenes {', '.join(map(printable, result['train_scenes']))}; frames (a), (b): "
             f"{', '.join(f'{printable(a)}/{b}' for a, b in result['train_frames'])}; held out (c): "
             f"{', '.join(f'{printable(a)}/{b}' for a, b in result['heldout_frames']) or '-'}.", "",
             markdown_table(["stage", "frames", *[f"{r} PSNR / SSIM" for r in res], "steps", "CPU-s/step"],
                            _ladder_rows(result)), ""]
    for r in res:
        lo = result["losses"][r]
        lines.append(f"- {r}: amortisation loss (a - b) {number(lo['amortisation_db'])} dB, generalisation loss "
                     f"(b - c) {number(lo['generalisation_db'])} dB")
    if "a" in st:
        c = st["a"]["converged"]
        lines.append(f"- (a) gained {number(c['gain_db_last'])} dB over its last {c['over_steps']} steps "
                     "(a bounded run: a lower bound of the ceiling)")
    lines += ["", "Per camera PSNR (dB):", "", _camera_table(result)]
    fp = result["footprint"]
    if fp["source"]:
        lines += ["", f"Where the content lies ({fp['source']}; training frames at {res[0]}): share of pixels", "",
                  _footprint_table(result)]
    return "\n".join(lines) + "\n"


def write_outputs(result: dict, pictures: dict, work: Path) -> dict:
    from tritool.atomic import write_bytes_atomic, write_json_atomic
    from tritool.data.images import encode_png
    from tritool.metrics.report import frame_grid, strict_json

    work = Path(work)
    paths = {"json": work / "capacity.json", "table": work / "capacity.md"}
    write_json_atomic(paths["json"], strict_json(result))
    write_bytes_atomic(paths["table"], markdown(result).encode())
    big = result["resolutions"][-1]
    for st, (item, ref, by_hw) in pictures.items():
        rgb, depth = by_hw[big]
        gt = _view(item, tuple(int(x) for x in big.split("x")), tuple(int(x) for x in result["resolutions"][0].split("x")))
        p = work / f"strip_{st}.png"
        write_bytes_atomic(p, encode_png(frame_grid(gt["images"].numpy(), rgb.numpy(), depth.numpy())))
        paths[f"strip_{st}"] = p
    paths["curve"] = work / "curve.png"
    _curve_figure(result, paths["curve"])
    if result["footprint"]["source"]:
        paths["footprint"] = work / "footprint.png"
        _footprint_figure(result, paths["footprint"])
    return {k: str(v) for k, v in paths.items()}


def _save_figure(fig, path: Path) -> None:
    import io

    from tritool.atomic import write_bytes_atomic

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    write_bytes_atomic(path, buf.getvalue())


def _curve_figure(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    st = result["stages"]
    if "a" in st:
        c = st["a"]["curve"]
        ax.plot([p["step"] for p in c], [p["psnr"] for p in c], "o-", label="(a) auto-decoding, full images")
    if "b" in st and st["b"]["train_curve"]:
        c = [p for p in st["b"]["train_curve"] if p["train_psnr"] is not None]
        ax.plot([p["step"] for p in c], [p["train_psnr"] for p in c], alpha=0.6, label="(b) fit, training rays")
    for f, style in (("equal_budget", ":"), ("previous_frame", "--"), ("mean_colour", "-.")):
        e = _entry(result["summary"], "train", result["resolutions"][0], f)
        if e and not math.isnan(e["psnr_mean"]):
            ax.axhline(e["psnr_mean"], ls=style, color="grey", label=f"{FLOOR_NAMES[f]} (train frames)")
    ax.set_xlabel("step")
    ax.set_ylabel(f"PSNR dB at {result['resolutions'][0]}")
    ax.set_title(f"{result['preset']}: {result['triplane_floats']:,} floats per frame")
    ax.legend(fontsize=7)
    fig.tight_layout()
    _save_figure(fig, path)
    plt.close(fig)


def _footprint_figure(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fp = result["footprint"]
    cams = list(fp["cameras"])
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    ax = axes[0]
    bottom = np.zeros(len(cams))
    for region, colour in (("inner", "tab:green"), ("outer", "tab:orange"), ("beyond", "tab:grey")):
        v = np.array([fp["cameras"][c]["shares"][region] for c in cams])
        ax.bar(range(len(cams)), v, bottom=bottom, color=colour, label=f"{region} cells" if region != "beyond"
               else "beyond the grid / sky")
        bottom += v
    ax.set_xticks(range(len(cams)), cams, rotation=30, ha="right", fontsize=7)
    ax.set_ylabel("share of pixels")
    ax.set_title(f"where the content lies ({fp['source']})", fontsize=9)
    ax.legend(fontsize=7)
    ax = axes[1]
    for i, c in enumerate(cams):
        bins = [b for b in fp["cameras"][c]["bins"] if b["pixels_per_cell"]]
        mids = [math.sqrt(max(b["lo_m"], 1.0) * (b["hi_m"] or 2 * b["lo_m"])) for b in bins]
        ax.loglog(mids, [b["pixels_per_cell"] for b in bins], "o-", color=f"C{i}", label=f"{c}: pixels per cell")
        ax.loglog(mids, [1.0 / b["samples_per_cell"] for b in bins], "x:", color=f"C{i}", alpha=0.6)
    ax.axhline(1.0, color="k", lw=0.5)
    ax.set_xlabel("surface depth (m)")
    ax.set_ylabel("pixels per cell (o) / cells per sample (x)")
    ax.set_title("what a pixel gets at each depth", fontsize=9)
    ax.legend(fontsize=6)
    fig.tight_layout()
    _save_figure(fig, path)
    plt.close(fig)
