"""`tritool bench capacity`: the capacity ladder, where reconstruction loses on real images (issue 21).

On the same frames, grid, D_f and renderer (one model preset + overrides):
  (a) the ceiling: the planes of every training frame optimised directly, with one renderer trained from
      scratch with them (engine/autodecode.py: no image encoder, no lifting): what this triplane and renderer
      can hold at all. A bounded run is a lower bound of it; its convergence curve is in the outputs;
  (b) the autoencoder (`fit`, the same preset) on those training frames: amortisation loss = a - b;
  (c) the same autoencoder on held-out frames (scenes it never trained on): generalisation loss = b - c;
beside the floors on the same images: mean colour (per camera over the training scenes), the previous frame
(engine/evaluate.previous_frame_refs: the frame just before on the same rig, also across a log split into a
trained and a held-out scene) and bicubic upsampling at the triplane's float count (equal budget). PSNR / SSIM
per camera and mean (SPEC §6), at the training size and a larger one, plus where the pixels' content lies
(model/render/footprint.py) from depth labels when the frames have them, else from stage (a)'s rendered depth.

Outputs in the work folder: capacity.json (everything), capacity.md (the tables), strip_<stage>.png (one
frame per stage: ground truth | reconstruction | |error| x4 | depth, rows = cameras), curve.png (stage a's
convergence, and the autoencoder's training PSNR), footprint.png. The autoencoder trains in
WORK/ae-<hash of its config and scenes>/ and is reused by a rerun with the same config (resumed if it was
cut short); `run=` scores an existing run instead (its own scenes).

CPU seconds per step are process CPU time (every thread; the autoencoder's frames decode in-process,
`train.num_workers=0`, so its CPU time counts the decode too) over steps.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from tritool.engine.autodecode import AutodecodeConfig, autodecode, converged_note, render_frames
from tritool.errors import TritoolError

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
    from tritool.data.dataset import FrameDataset

    fd = FrameDataset(ds, split=None, cameras=cameras, image_hw=hws[0], extra_hw=hws[1:], with_depth=True,
                      motion_compensation=motion_compensation, max_pixels=max_pixels, refs=refs)
    return [fd[i] for i in range(len(fd))]


def _view(item: dict, hw, train_hw) -> dict:
    from tritool.data.dataset import size_key

    return item if tuple(hw) == tuple(train_hw) else item["extra"][size_key(hw)]


def _render_model(model, items, hws, train_hw) -> dict:
    """The autoencoder: encode each frame at the training size, render every camera at each size."""
    from tritool.data.dataset import size_key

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
    from tritool.data.dataset import size_key

    planes = res.planes(list(range(len(items))))
    out = {}
    for hw in hws:
        key = None if tuple(hw) == tuple(train_hw) else size_key(hw)
        rgb, depth, opacity = render_frames(res.renderer, planes, items, key=key)
        out[size_key(hw)] = (rgb, depth, opacity)
    return out


def _fit_autoencoder(cfg: CapacityConfig, fit_cfg, fit_val: list[str], train: list[str], log) -> tuple[Path, dict]:
    """Train (or reuse, or resume) the ladder's autoencoder in WORK/ae-<hash>; returns (run dir, cost)."""
    from tritool.data.frame_shards import manifest_hash
    from tritool.engine.checkpoint import FINAL, checkpoints
    from tritool.engine.config import fit_config_to_dict
    from tritool.engine.train import fit

    tc = fit_cfg.train
    tc = dataclasses.replace(tc, val_scenes=fit_val or None, num_workers=0,
                             steps=cfg.ae_steps if cfg.ae_steps else tc.steps,
                             time_budget_s=cfg.ae_minutes * 60.0 if cfg.ae_minutes else tc.time_budget_s)
    fit_cfg = dataclasses.replace(fit_cfg, train=tc)
    key = json.dumps({"fit": fit_config_to_dict(fit_cfg), "train_scenes": train,
                      "manifest": manifest_hash(Path(cfg.data))}, sort_keys=True)
    run_dir = Path(cfg.work) / f"ae-{hashlib.sha256(key.encode()).hexdigest()[:12]}"
    cost_file = run_dir / "capacity_cost.json"
    if (run_dir / FINAL).exists() and cost_file.exists():
        log(f"(b) reusing the autoencoder in {run_dir}")
        return run_dir, json.loads(cost_file.read_text())
    done = checkpoints(run_dir)
    resume = bool(done)
    start = int(done[-1].stem.split("-")[-1]) if resume else 0  # checkpoints/step-0000250.pt
    log(f"(b) training the autoencoder in {run_dir} ({f'resumed at step {start}' if resume else 'new'}, "
        f"{tc.steps} steps at most{f', {cfg.ae_minutes:g} min budget' if cfg.ae_minutes else ''})")
    cpu0, wall0 = time.process_time(), time.perf_counter()
    last = fit(cfg.data, run_dir, fit_cfg, resume=resume,
               on_step=lambda m: log(f"(b) step {m['step']}/{m['steps_total']}: training-ray PSNR "
                                     f"{m['train_psnr']:.2f} dB") if m["step"] % 250 == 0 else None)
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    steps_here = max(1, int(last.get("step", start)) - start)
    cost = {"steps": int(last.get("step", start)), "steps_timed": steps_here, "wall_s": wall, "cpu_s": cpu,
            "cpu_s_per_step": cpu / steps_here, "wall_s_per_step": wall / steps_here,
            "stopped_by": last.get("stopped_by"), "resumed_at": start if resume else None}
    from tritool.atomic import write_json_atomic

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


def _score(rows: list, stage_or_floor: str, frame_set: str, items, refs, preds_by_hw: dict, cameras, train_hw):
    from tritool.data.dataset import size_key
    from tritool.metrics.image import psnr, ssim

    for fi, (it, ref) in enumerate(zip(items, refs)):
        for key, pred in preds_by_hw.items():
            H, W = (int(x) for x in key.split("x"))
            gts = _view(it, (H, W), train_hw)["images"]
            for k, c in enumerate(cameras):
                p = pred(fi, k, c) if callable(pred) else pred[fi, k]
                if p is None:
                    continue
                gt = gts[k].permute(1, 2, 0).numpy().astype(np.float64)
                p = (p.permute(1, 2, 0).numpy() if torch.is_tensor(p) else p).astype(np.float64)
                rows.append({"method": stage_or_floor, "frames": frame_set, "scene": ref.scene,
                             "frame_index": ref.frame_index, "resolution": size_key((H, W)), "camera": c,
                             "psnr": psnr(gt, p), "ssim": ssim(gt, p)})


def summarise(rows: list[dict], cameras: list[str]) -> list[dict]:
    from tritool.metrics.image import mean_std

    out = []
    keys = sorted({(r["frames"], r["resolution"], r["method"]) for r in rows},
                  key=lambda k: (k[0] != "train", [int(x) for x in k[1].split("x")], k[2]))
    for frame_set, res, method in keys:
        sel = [r for r in rows if (r["frames"], r["resolution"], r["method"]) == (frame_set, res, method)]
        e = {"frames": frame_set, "resolution": res, "method": method, "images": len(sel),
             "frame_count": len({(r["scene"], r["frame_index"]) for r in sel})}
        for m in ("psnr", "ssim"):
            e[f"{m}_mean"], e[f"{m}_std"] = mean_std([r[m] for r in sel])
        e["per_camera"] = {c: {"psnr_mean": mean_std([r["psnr"] for r in sel if r["camera"] == c])[0],
                               "ssim_mean": mean_std([r["ssim"] for r in sel if r["camera"] == c])[0]}
                           for c in cameras if any(r["camera"] == c for r in sel)}
        out.append(e)
    return out


def _entry(summary, frame_set, res, method):
    return next((e for e in summary if (e["frames"], e["resolution"], e["method"]) == (frame_set, res, method)), None)


def run_capacity(cfg: CapacityConfig, log: Callable[[str], None] = print) -> tuple[dict, dict]:
    """The ladder; returns (result for capacity.json, pictures for write_outputs)."""
    from tritool.bench.harness import machine
    from tritool.data.dataset import resolve_cameras, size_key
    from tritool.data.frame_shards import ShardSet, manifest_hash
    from tritool.engine.checkpoint import load_run
    from tritool.engine.config import fit_config_to_dict, get_fit_preset, override_fit
    from tritool.engine.evaluate import (PREVIOUS_FRAME_RULE, PreviousViews, check_score_sizes, equal_budget_baseline,
                                         previous_frame_refs, train_mean_colours)
    from tritool.model.render.footprint import footprint_statistics

    stages = tuple(cfg.stages)
    bad = sorted(set(stages) - set(STAGES))
    if bad or not stages:
        raise TritoolError(f"--stages: unknown stage(s) {bad}; choose from {', '.join(STAGES)}")
    check_score_sizes(cfg.resolutions or [], "--resolution")  # before any training, as eval-recon checks
    load0 = os.getloadavg()
    t_start = time.perf_counter()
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
    mc = fit_cfg.model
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
    tc = fit_cfg.train
    log(f"frames: train {[(r.scene, r.frame_index) for r in train_refs]}, held out "
        f"{[(r.scene, r.frame_index) for r in held_refs]}; cameras {cameras}; sizes {[size_key(h) for h in hws]}")
    train_items = _items(ds, train_refs, cameras, hws, tc.motion_compensation, tc.max_image_pixels)
    held_items = _items(ds, held_refs, cameras, hws, tc.motion_compensation, tc.max_image_pixels) if held_refs else []

    grid = mc.grid_spec()
    floats = mc.feat_dim * sum(a * b for a, b in ((grid.shape[0], grid.shape[1]), (grid.shape[0], grid.shape[2]),
                                                  (grid.shape[1], grid.shape[2])))
    rows: list[dict] = []
    pictures: dict = {}
    result: dict = {"stages": {}}

    # ---- floors on both frame sets
    means = train_mean_colours(ds, cameras, train_scenes, max_pixels=tc.max_image_pixels)
    previous = previous_frame_refs(ds, train_refs + held_refs)
    prev_views = PreviousViews(ds, cameras, hws, tc.max_image_pixels)
    for frame_set, items, refs in (("train", train_items, train_refs), ("heldout", held_items, held_refs)):
        if not items:
            continue
        prev = [prev_views.get(previous[(r.scene, r.frame_index)]) for r in refs]
        for hw in hws:
            key = size_key(hw)
            _score(rows, "mean_colour", frame_set, items, refs,
                   {key: lambda fi, k, c: np.broadcast_to(np.asarray(means[c]), (*hw, 3))}, cameras, train_hw)
            _score(rows, "previous_frame", frame_set, items, refs,
                   {key: lambda fi, k, c, key=key: prev[fi].get(key, {}).get(c)}, cameras, train_hw)
            if floats >= len(cameras) * 3 * hw[0] * hw[1]:
                continue  # the budget holds the images exactly: no reference to beat (capacity.json "equal_budget_exact")
            _score(rows, "equal_budget", frame_set, items, refs,
                   {key: lambda fi, k, c, hw=hw, items=items: equal_budget_baseline(
                       _view(items[fi], hw, train_hw)["images"][k].permute(1, 2, 0).numpy().astype(np.float64),
                       len(cameras), floats)[0]}, cameras, train_hw)

    # ---- (a) the ceiling
    rendered_depth = None
    if "a" in stages:
        log(f"(a) auto-decoding {len(train_items)} frame(s): {cfg.autodecode.steps} steps at most, planes lr "
            f"{cfg.autodecode.lr_planes:g}")
        res = autodecode(train_items, fit_cfg, cfg.autodecode,
                         on_step=lambda p: log(f"(a) step {p['step']}: PSNR {p['psnr']:.2f} dB ({p['seconds']:.0f} s)"))
        preds = _render_autodecoded(res, train_items, hws, train_hw)
        _score(rows, "a", "train", train_items, train_refs, {k: v[0] for k, v in preds.items()}, cameras, train_hw)
        rendered_depth = ("a", preds[size_key(train_hw)])
        pictures["a"] = (train_items[0], train_refs[0], {k: (v[0][0], v[1][0]) for k, v in preds.items()})
        result["stages"]["a"] = {"steps": res.steps, "seconds": res.seconds, "cpu_s": res.cpu_seconds,
                                 "cpu_s_per_step": res.cpu_s_per_step, "curve": res.curve,
                                 "converged": converged_note(res.curve),
                                 "config": dataclasses.asdict(cfg.autodecode)}

    # ---- (b), (c) the autoencoder
    if any(s in stages for s in ("b", "c")):
        if run is None:
            run_dir, cost = _fit_autoencoder(cfg, fit_cfg, fit_val, train_scenes, log)
            run = load_run(run_dir)
        else:
            cost = {"note": "an existing run (--run): its training cost is not measured here"}
        model = run.model.eval()
        for st, frame_set, items, refs in (("b", "train", train_items, train_refs),
                                           ("c", "heldout", held_items, held_refs)):
            if st not in stages or not items:
                continue
            preds = _render_model(model, items, hws, train_hw)
            _score(rows, st, frame_set, items, refs, {k: v[0] for k, v in preds.items()}, cameras, train_hw)
            pictures[st] = (items[0], refs[0], {k: (v[0][0], v[1][0]) for k, v in preds.items()})
            if rendered_depth is None and st == "b":
                rendered_depth = ("b", preds[size_key(train_hw)])
        result["stages"]["b"] = {"run": str(run.path.parent), "steps": run.step, "cost": cost,
                                 "train_curve": _train_curve(run.path.parent)}

    # ---- where the content lies (training frames, training size)
    foot = {}
    labels = any(bool((it["depth"] > 0).any()) for it in train_items)
    # LiDAR labels (the only depth a source describes in its manifest record) are sparse: a pixel without a
    # point is unknown, not sky, so their shares are of the labelled pixels.
    sparse = labels and bool(ds.manifest.get("source", {}).get("depth"))
    source = (("LiDAR depth labels, shares of the labelled pixels (no LiDAR return from the sky)" if sparse
               else "depth labels") if labels else
              (f"rendered depth of stage ({rendered_depth[0]}), surface where opacity >= 0.5" if rendered_depth else None))
    if source:
        for k, c in enumerate(cameras):
            per = []
            for fi, it in enumerate(train_items):
                if labels:
                    d = it["depth"][k].numpy()
                else:
                    depth = rendered_depth[1][1][fi, k].numpy()
                    ok = (rendered_depth[1][2][fi, k].numpy() >= 0.5) if len(rendered_depth[1]) > 2 else depth > 0
                    d = np.where(ok, depth, 0.0)
                per.append(footprint_statistics(d, it["K"][k].numpy(), it["T_ego_cam"][k].numpy(), grid,
                                                mc.render.n_samples, mc.render.near, labelled_only=sparse))
            foot[c] = _mean_stats(per)
    result["footprint"] = {"source": source, "cameras": foot}

    summary = summarise(rows, cameras)
    losses = {}
    for hw in hws:
        key = size_key(hw)
        a, b, c = (_entry(summary, fs, key, st) for fs, st in (("train", "a"), ("train", "b"), ("heldout", "c")))
        losses[key] = {"amortisation_db": a["psnr_mean"] - b["psnr_mean"] if a and b else None,
                       "generalisation_db": b["psnr_mean"] - c["psnr_mean"] if b and c else None}
    image_floats = {size_key(hw): len(cameras) * 3 * hw[0] * hw[1] for hw in hws}
    result.update({
        "data": str(cfg.data), "manifest_sha256": manifest_hash(Path(cfg.data)), "preset": cfg.preset,
        "overrides": list(cfg.overrides), "fit_config": fit_config_to_dict(fit_cfg),
        "train_scenes": train_scenes, "heldout_scenes": heldout_scenes,
        "train_frames": [[r.scene, r.frame_index] for r in train_refs],
        "heldout_frames": [[r.scene, r.frame_index] for r in held_refs],
        "cameras": cameras, "resolutions": [size_key(h) for h in hws], "grid": list(grid.shape),
        "feat_dim": mc.feat_dim, "triplane_floats": floats, "image_floats_per_frame": image_floats,
        "tokens": _tokens(grid.shape, cfg.patch),
        "equal_budget_exact": [size_key(hw) for hw in hws if floats >= len(cameras) * 3 * hw[0] * hw[1]],
        "previous_frame_rule": PREVIOUS_FRAME_RULE,
        "previous_frames": {f"{r.scene}/{r.frame_index}": (None if p is None else [p.scene, p.frame_index])
                            for r in train_refs + held_refs for p in [previous[(r.scene, r.frame_index)]]},
        "summary": summary, "losses": losses, "per_image": rows,
        "machine": {**machine(), "loadavg_start": load0, "loadavg_end": os.getloadavg()},
        "wall_s": time.perf_counter() - t_start,
    })
    return result, pictures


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


def _fmt(v, digits=2) -> str:
    if v is None or (isinstance(v, float) and (math.isnan(v))):
        return "-"
    return f"{v:.{digits}f}"


def markdown(result: dict) -> str:
    """capacity.md: the ladder table, the losses, per camera PSNR, where the content lies."""
    from tritool.errors import printable

    s = result["summary"]
    res = result["resolutions"]
    st = result["stages"]
    tok = result["tokens"]
    lines = [f"# Capacity ladder: {printable(result['data'])}", "",
             f"preset `{printable(result['preset'])}`" + (f" with `{' '.join(printable(o) for o in result['overrides'])}`"
                                                          if result["overrides"] else "")
             + f"; grid {'x'.join(map(str, result['grid']))}, D_f {result['feat_dim']}: "
             f"**{result['triplane_floats']:,} floats** per frame (the images hold "
             + ", ".join(f"{v:,} at {k}" for k, v in result["image_floats_per_frame"].items())
             + f"); tokens per frame at patch {','.join(map(str, tok['patch']))}: {tok['per_frame']}.", "",
             f"trained scenes {', '.join(map(printable, result['train_scenes']))}; frames (a), (b): "
             f"{', '.join(f'{printable(a)}/{b}' for a, b in result['train_frames'])}; held out (c): "
             f"{', '.join(f'{printable(a)}/{b}' for a, b in result['heldout_frames']) or '-'}.", ""]
    head = "| stage | frames | " + " | ".join(f"{r} PSNR / SSIM" for r in res) + " | steps | CPU-s/step |"
    lines += [head, "|" + "---|" * (4 + len(res))]

    def row(label, frame_set, method, steps="", cpu=""):
        cells = []
        for r in res:
            e = _entry(s, frame_set, r, method)
            if e is None and method == "equal_budget" and r in result.get("equal_budget_exact", ()):
                cells.append("exact: the triplane has as many floats as the images")
                continue
            cells.append("-" if e is None else f"{_fmt(e['psnr_mean'])} / {_fmt(e['ssim_mean'], 3)}"
                         + (f" ({e['images']} img)" if method == "previous_frame" else ""))
        n = next((e["frame_count"] for e in s if e["frames"] == frame_set and e["method"] == method),
                 next((e["frame_count"] for e in s if e["frames"] == frame_set), 0))  # an exact equal budget: no rows
        return f"| {label} | {'train' if frame_set == 'train' else 'held out'} ({n}) | " + " | ".join(cells) + \
            f" | {steps} | {cpu} |"

    if "a" in st:
        lines.append(row(STAGE_NAMES["a"], "train", "a", st["a"]["steps"], _fmt(st["a"]["cpu_s_per_step"], 3)))
    if "b" in st:
        cost = st["b"]["cost"]
        lines.append(row(STAGE_NAMES["b"], "train", "b", st["b"]["steps"], _fmt(cost.get("cpu_s_per_step"), 3)))
        if any(e["method"] == "c" for e in s):
            lines.append(row(STAGE_NAMES["c"], "heldout", "c"))
    exact = bool(result.get("equal_budget_exact"))
    for frame_set in ("train", "heldout"):
        for f in FLOORS:
            if any(e["frames"] == frame_set and e["method"] == f for e in s) or (
                    f == "equal_budget" and exact and any(e["frames"] == frame_set for e in s)):
                lines.append(row(FLOOR_NAMES[f], frame_set, f))
    lines.append("")
    for r in res:
        lo = result["losses"][r]
        lines.append(f"- {r}: amortisation loss (a - b) {_fmt(lo['amortisation_db'])} dB, generalisation loss "
                     f"(b - c) {_fmt(lo['generalisation_db'])} dB")
    if "a" in st:
        c = st["a"]["converged"]
        lines.append(f"- (a) gained {_fmt(c['gain_db_last'])} dB over its last {c['over_steps']} steps "
                     "(a bounded run: a lower bound of the ceiling)")
    lines += ["", "Per camera PSNR (dB):", "",
              "| camera | " + " | ".join(f"{m} {r}" for m in ("a", "b", "c") if m in st or (m == "c" and "b" in st)
                                        for r in res) + " |"]
    cols = [(m, r) for m in ("a", "b", "c") if m in st or (m == "c" and "b" in st) for r in res]
    lines.append("|" + "---|" * (1 + len(cols)))
    for cam in result["cameras"]:
        cells = []
        for m, r in cols:
            e = _entry(s, "heldout" if m == "c" else "train", r, m)
            cells.append(_fmt(e["per_camera"].get(cam, {}).get("psnr_mean")) if e else "-")
        lines.append(f"| {printable(cam)} | " + " | ".join(cells) + " |")
    fp = result["footprint"]
    if fp["source"]:
        lines += ["", f"Where the content lies ({fp['source']}; training frames at {res[0]}): share of pixels",
                  "", "| camera | inner cells | outer cells | beyond the grid | pixels per cell at 5-20 m | labelled |",
                  "|---|---|---|---|---|---|"]
        for cam, f in fp["cameras"].items():
            mids = [b["pixels_per_cell"] for b in f["bins"] if b["lo_m"] in (5.0, 10.0) and b["pixels_per_cell"]]
            lines.append(f"| {printable(cam)} | {_fmt(f['shares']['inner'] * 100, 1)}% | "
                         f"{_fmt(f['shares']['outer'] * 100, 1)}% | {_fmt(f['shares']['beyond'] * 100, 1)}% | "
                         f"{_fmt(float(np.mean(mids)) if mids else None, 1)} | {_fmt(f['labelled'] * 100, 1)}% |")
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
