"""`tritool eval-recon`: encode held-out frames into triplanes, render every selected camera at each
requested resolution, score against ground truth with the pinned metrics (SPEC §6), next to the floors of
tritool.engine.baselines computed on the same images (mean colour, previous frame, equal budget), through
the scoring path eval-recon shares with the capacity ladder (tritool.metrics.scoring).

Which frames (SPEC §1 Held-out): by default exactly the run's held-out scenes, as its checkpoint records
them (`heldout_scenes`); a scene the run trained on (`train_scenes`) is refused unless the split is
"train", and then every table and metrics.json say "train". A request is bounded before anything is
allocated (tritool.engine.eval_memory); its --out and --report follow the output-folder rule of every
command (tritool.store.folder), with eval-recon's marker files (EVAL_MARKERS).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import torch

from tritool import __version__
from tritool.data.dataset import auto_workers, frame_loader, resolve_cameras, size_key
from tritool.data.frame_shards import ShardSet, manifest_hash
from tritool.data.images import DEFAULT_MAX_IMAGE_PIXELS
from tritool.engine.baselines import (PREVIOUS_FRAME_RULE, PreviousViews, floor_images, previous_frame_refs,
                                      train_mean_colours, triplane_floats)
from tritool.engine.checkpoint import load_run
from tritool.engine.eval_memory import check_eval_memory
from tritool.errors import TritoolError
from tritool.metrics.image import METRIC_SETTINGS
from tritool.metrics.report import REPORT_TITLE
from tritool.metrics.scoring import check_score_sizes, metric_means, score_image, summary
from tritool.store import folder
from tritool.store.writer import sha256_file

METHODS = ("triplane", "mean_colour", "previous_frame", "equal_budget")
SPLITS = ("heldout", "train")  # "val" is read as "heldout"


@dataclass
class EvalRequest:
    cam_sets: list[str]  # each: a count, "all", or comma-separated names
    resolutions: list[tuple[int, int]] | None = None  # None: the model's training resolution
    split: str = "heldout"  # heldout: the run's held-out scenes; train: its training scenes (see module doc)
    scenes: list[str] | None = None  # only these scenes (each checked against the split)
    limit: int | None = None
    lpips: bool = False
    masks_dir: Path | None = None  # <CAMERA>.png per camera; non-zero pixels are excluded from metrics
    report_dir: Path | None = None
    render_chunk: int = 16384
    workers: int | None = None  # DataLoader processes decoding frames ahead (None: automatic)
    max_image_pixels: int | None = DEFAULT_MAX_IMAGE_PIXELS  # decoding refuses images whose header claims more

    def __post_init__(self):
        if self.limit is not None and (isinstance(self.limit, bool) or not isinstance(self.limit, int)
                                       or self.limit < 1):
            raise TritoolError(f"--limit must be at least 1 frame (leave it out for all), got {self.limit!r}")
        if self.workers is not None and self.workers < 0:
            raise TritoolError(f"--workers {self.workers}: must be 0 or more")


def select_scenes(run, ds: ShardSet, split: str, scenes: list[str] | None = None) -> tuple[str, list[str]]:
    """(split label, scenes to score) for a run (`checkpoint.LoadedRun`) on shards `ds`.

    heldout (or "val"): the run's held-out scenes present in `ds` (or `scenes`, each of which must not be a
    training scene); train: the run's training scenes in `ds` (or any `scenes`). One-line errors otherwise."""
    split = "heldout" if split == "val" else split
    if split not in SPLITS:
        raise TritoolError(f"--split must be heldout (alias val) or train, got {split!r}")
    trained = run.train_scenes
    if trained is None:
        raise TritoolError("checkpoint does not record the scenes it trained on (written by an older tritool): "
                           "held-out frames cannot be told from trained ones; retrain", run.path)
    have = ds.scenes()
    if scenes:
        unknown = sorted(set(scenes) - set(have))
        if unknown:
            raise TritoolError(f"--scenes: unknown scene(s) {unknown}; have {have}", ds.root)
        chosen = [s for s in have if s in set(scenes)]
    elif split == "train":
        chosen = [s for s in have if s in set(trained)]
    else:
        heldout = run.heldout_scenes or []
        chosen = [s for s in have if s in set(heldout)]
    if split == "heldout":
        seen = sorted(set(chosen) & set(trained))
        if seen:
            raise TritoolError(f"scene(s) {seen} were trained on by this run (train_scenes {trained}); scores on them "
                               "are not held-out: pass --split train to score trained scenes", run.path)
    if not chosen:
        what = "training" if split == "train" else "held-out"
        raise TritoolError(f"split {split!r} is empty: none of the run's {what} scenes "
                           f"{trained if split == 'train' else run.heldout_scenes} is in the data (scenes: {have}); "
                           "--scenes chooses others", ds.root)
    return split, chosen


def mean_colour_scenes(run, ds: ShardSet, scored: list[str]) -> list[str]:
    """Scenes the mean-colour baseline averages: the run's training scenes in `ds`; for other data (none
    of them there), every scene of `ds` that is not scored."""
    have = ds.scenes()
    trained = [s for s in have if s in set(run.train_scenes or [])]
    rest = trained or [s for s in have if s not in set(scored)]
    if not rest:
        raise TritoolError("no unscored scene to compute the mean-colour baseline from", ds.root)
    return rest


def eval_output_dir(run_dir: Path, out_dir: Path | None) -> Path:
    """Where metrics.json / per_image.csv go: --out, else RUN/eval (beside a checkpoint file: its folder's eval/)."""
    run_dir = Path(run_dir)
    return Path(out_dir) if out_dir else (run_dir / "eval" if run_dir.is_dir() else run_dir.parent / "eval")


def _is_eval_metrics(path: Path) -> bool:
    """A metrics.json eval-recon wrote (a JSON object with its tritool_version and metric_settings)."""
    try:
        m = json.loads(path.read_bytes())
    except (OSError, ValueError, RecursionError):
        return False
    return isinstance(m, dict) and "tritool_version" in m and "metric_settings" in m


def _is_eval_report(path: Path) -> bool:
    """An index.html that write_report made (its title, in the first bytes)."""
    try:
        with open(path, "rb") as f:
            head = f.read(4096)
    except OSError:
        return False
    return REPORT_TITLE.encode() in head


# The files that say a folder holds eval-recon output (--out, --report; either may be the other's folder).
EVAL_MARKERS = {"metrics.json": _is_eval_metrics, "index.html": _is_eval_report}


def eval_output_folder(path: Path, option: str):
    """--out / --report held for the block by the output-folder rule (store.folder.output_folder): new, empty
    or eval-recon's own (EVAL_MARKERS), checked again, created and locked; removed again if the block fails
    and this call created it."""
    return folder.output_folder(Path(path), "metrics.json", "tritool eval-recon", markers=EVAL_MARKERS, option=option)


def check_output_dir(path: Path, option: str) -> None:
    """Fail before any work when `path` cannot become eval-recon's output folder (store.folder.check_output_dir
    with EVAL_MARKERS: a user's metrics.json or index.html is never replaced)."""
    folder.check_output_dir(path, "metrics.json", "tritool eval-recon", markers=EVAL_MARKERS, option=option)


def _load_masks(masks_dir: Path | None, cameras: list[str]) -> dict[str, np.ndarray]:
    if masks_dir is None:
        return {}
    out = {}
    for c in cameras:
        p = Path(masks_dir) / f"{c}.png"
        if p.exists():
            m = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
            if m is None:
                raise TritoolError("cannot read mask PNG", p)
            out[c] = m
    return out


@dataclass
class _Plan:
    """What evaluate() scores, settled before any rendering."""

    ds: ShardSet
    enc_hw: tuple[int, int]  # the training size: every camera set is encoded at it
    cam_sets: list[tuple[str, list[str]]]
    all_cams: list[str]
    resolutions: list[tuple[int, int]]
    split: str
    refs: list
    mean_scenes: list[str]
    means: dict
    masks: dict
    floats: int
    lpips: object
    previous: dict


def evaluate(run_dir: Path, data: Path, req: EvalRequest, device: str = "cpu",
             on_progress: Callable[[int, int], None] | None = None,
             on_render: Callable[..., None] | None = None) -> tuple[dict, list[dict]]:
    """(metrics.json's content, the report's pictures). on_render(ref, cam_set, hw, cams, T_ref_cam, gt, K,
    pred), numpy, after each rendering: eval-recon --mcap's writer (tritool.view.eval_mcap.EvalMcap.add)."""
    run = load_run(run_dir, device)
    plan = _plan(run, data, req, device)
    rows, frame_times, pictures = _score_frames(run, plan, req, device, on_progress, on_render)
    return _result(run, data, req, plan, rows, frame_times), pictures


def _plan(run, data: Path, req: EvalRequest, device) -> _Plan:
    """Camera sets, sizes, scenes and frames of the request (checked, and bounded in memory), and what the
    floors need: the mean colours, masks, the triplane's float count, each frame's previous frame."""
    cfg = run.cfg
    ds = ShardSet(data)
    rig = ds.camera_names
    cam_sets = []
    for spec in req.cam_sets:
        try:
            cams = resolve_cameras(rig, spec)
        except TritoolError as e:
            raise TritoolError(f"{e.message} (checkpoint {run.path.name} was trained on {run.cameras})", data) from None
        cam_sets.append((str(spec), cams))
    resolutions = req.resolutions or [tuple(cfg.model.image_hw)]
    check_score_sizes(resolutions)
    split, scenes = select_scenes(run, ds, req.split, req.scenes)
    refs = ds.refs(scenes=scenes)
    if not refs:
        raise TritoolError(f"scenes {scenes} have no frames", data)
    if req.limit is not None:
        refs = refs[: req.limit]
    all_cams = sorted({c for _, cams in cam_sets for c in cams}, key=rig.index)
    check_eval_memory(resolutions, cfg.model.image_hw, cam_sets, len(all_cams), len(refs),
                      auto_workers() if req.workers is None else req.workers, req.report_dir is not None)
    mean_scenes = mean_colour_scenes(run, ds, scenes)
    lpips_fn = None
    if req.lpips:
        from tritool.model.lpips_weights import build_lpips

        lpips_fn = build_lpips("alex").to(device).eval()
    return _Plan(ds, tuple(cfg.model.image_hw), cam_sets, all_cams, resolutions, split, refs, mean_scenes,
                 train_mean_colours(ds, all_cams, mean_scenes, max_pixels=req.max_image_pixels),
                 _load_masks(req.masks_dir, all_cams),
                 triplane_floats(run.model.grid_spec.shape, run.model.cfg.feat_dim), lpips_fn,
                 previous_frame_refs(ds, refs))


def _score_frames(run, plan: _Plan, req: EvalRequest, device, on_progress, on_render):
    """Every frame: decoded once (at the scale its largest size needs) by loader workers, every size from it,
    cameras in the frame's reference ego frame as the run was trained (frame_inputs); each camera set
    encoded and rendered at each size, every image scored with the floors beside it."""
    rows: list[dict] = []
    frame_times: list[dict] = []
    pictures: list[dict] = []
    prev_views = PreviousViews(plan.ds, plan.all_cams, plan.resolutions, req.max_image_pixels)
    enc_hw = plan.enc_hw
    loader = frame_loader(plan.ds, plan.refs, plan.all_cams, enc_hw,
                          extra_hw=[hw for hw in plan.resolutions if tuple(hw) != enc_hw],
                          motion_compensation=run.cfg.train.motion_compensation, max_pixels=req.max_image_pixels,
                          workers=req.workers, device=device)
    total, done = len(plan.refs) * len(plan.cam_sets), 0
    for ref, item in zip(plan.refs, loader):
        def view(hw, item=item):
            return item if tuple(hw) == enc_hw else item["extra"][size_key(hw)]

        prev_ref = plan.previous[(ref.scene, ref.frame_index)]
        prev_images = prev_views.get(prev_ref)
        prev_views.remember(ref, {size_key(hw): dict(zip(plan.all_cams, view(hw)["images"])) for hw in plan.resolutions})
        for set_name, cams in plan.cam_sets:
            _score_camera_set(run.model, plan, req, device, ref, item, view, set_name, cams, prev_ref, prev_images,
                              rows, frame_times, pictures, on_render)
            done += 1
            if on_progress:
                on_progress(done, total)
    return rows, frame_times, pictures


def _score_camera_set(model, plan: _Plan, req: EvalRequest, device, ref, item, view, set_name: str, cams: list[str],
                      prev_ref, prev_images: dict, rows: list, frame_times: list, pictures: list, on_render) -> None:
    """One camera set of one frame: encoded at the training size, rendered and scored at every size."""
    enc_hw = plan.enc_hw
    idx = [plan.all_cams.index(c) for c in cams]
    t0 = time.perf_counter()
    images = view(enc_hw)["images"][idx][None].to(device)
    K_enc = view(enc_hw)["K"][idx][None].to(device)
    T = item["T_ego_cam"][idx][None].to(device)
    with torch.no_grad():
        planes = model.encode(images, K_enc, T)
    for (H, W) in plan.resolutions:
        gts = list(view((H, W))["images"][idx])
        Ks = list(view((H, W))["K"][idx])
        with torch.no_grad():
            rgb, depth, _ = model.renderer.render_image(planes, torch.stack(Ks)[None].to(device), T, H, W,
                                                        chunk=req.render_chunk)
        rgb = rgb[0].clamp(0, 1).cpu()
        frame_times.append({"cams": len(cams), "resolution": f"{H}x{W}", "seconds": time.perf_counter() - t0})
        if on_render is not None:
            on_render(ref=ref, cam_set=set_name, hw=(H, W), cams=cams, T_ref_cam=T[0].cpu().numpy(),
                      gt=torch.stack(gts).numpy(), K=torch.stack(Ks).numpy(), pred=rgb.numpy())
        for k, c in enumerate(cams):
            gt = gts[k].permute(1, 2, 0).numpy().astype(np.float64)
            prev_img = prev_images.get(size_key((H, W)), {}).get(c)
            preds = {"triplane": rgb[k].permute(1, 2, 0).numpy().astype(np.float64),
                     **floor_images(gt, c, plan.means, None if prev_img is None else
                                    prev_img.permute(1, 2, 0).numpy().astype(np.float64), len(cams), plan.floats)}
            keep = None
            if c in plan.masks:
                keep = cv2.resize(plan.masks[c], (W, H), interpolation=cv2.INTER_NEAREST) == 0
            for method, p in preds.items():
                rows.append({"scene": ref.scene, "frame_index": ref.frame_index, "cam_set": set_name,
                             **({"previous": [prev_ref.scene, prev_ref.frame_index]} if method == "previous_frame"
                                else {}),
                             "resolution": f"{H}x{W}", "camera": c, "method": method,
                             **score_image(gt, p, keep, plan.lpips, device)})
        if req.report_dir is not None:
            pictures.append({"scene": ref.scene, "frame_index": ref.frame_index, "cam_set": set_name,
                             "resolution": f"{H}x{W}", "cams": cams,
                             "gt": torch.stack(gts).numpy(), "pred": rgb.numpy(), "depth": depth[0].cpu().numpy(),
                             "planes": [p[0].cpu().numpy() for p in planes]})


def _result(run, data: Path, req: EvalRequest, plan: _Plan, rows: list[dict], frame_times: list[dict]) -> dict:
    """metrics.json's content."""
    refs, floats = plan.refs, plan.floats
    return {
        "tritool_version": __version__,
        "checkpoint": str(run.path),
        "checkpoint_sha256": sha256_file(run.path),
        "data": str(data),
        "manifest_sha256": manifest_hash(Path(data)),
        "split": plan.split,
        "scenes": sorted({r.scene for r in refs}),
        "frames": len(refs),
        "trained_on_cameras": run.cameras,
        "train_scenes": run.train_scenes,
        "heldout_scenes": run.heldout_scenes,
        "mean_colour_scenes": plan.mean_scenes,
        "metric_settings": METRIC_SETTINGS,
        "psnr_inf_policy": 'identical images give PSNR = inf, written as the string "inf" (strict JSON: every '
                           'non-finite number is "inf", "-inf" or "nan"); a mean over any inf is inf',
        "masks": str(req.masks_dir) if req.masks_dir else None,
        "baselines": {
            "mean_colour": "every pixel = that camera's mean colour over mean_colour_scenes (the run's training "
                           "scenes when the data holds them)",
            "equal_budget": f"each camera downsampled so all cameras keep <= {floats} floats (the triplane's "
                            "D_f*(SxSy+SxSz+SySz)), upsampled bicubically",
            "previous_frame": f"the same camera's image of the previous frame on the rig: {PREVIOUS_FRAME_RULE}; "
                              "scored only on images that have one (summary: images, and triplane_same_images)",
        },
        "previous_frames": {f"{r.scene}/{r.frame_index}": (None if p is None else [p.scene, p.frame_index])
                            for r in refs for p in [plan.previous[(r.scene, r.frame_index)]]},
        "triplane_floats": floats,
        "train_mean_colours": plan.means,
        "frame_seconds": frame_times,
        "summary": summarise(rows, plan.cam_sets, plan.resolutions, plan.lpips is not None),
        "per_image": rows,
    }


def summarise(rows: list[dict], cam_sets, resolutions, with_lpips: bool) -> list[dict]:
    """Mean/std per (camera set, resolution, method) and per camera within it (metrics.scoring.summary); the
    previous-frame entry also gives the triplane's means on exactly the images it was scored on."""
    out = []
    metrics = ("psnr", "ssim", "lpips") if with_lpips else ("psnr", "ssim")
    for set_name, cams in cam_sets:
        for (H, W) in resolutions:
            res = f"{H}x{W}"
            for method in METHODS:
                sel = [r for r in rows if r["cam_set"] == set_name and r["resolution"] == res and r["method"] == method]
                entry = {"cam_set": set_name, "cameras": cams, "resolution": res, "method": method,
                         **summary(sel, metrics, cams)}
                if method == "previous_frame":
                    # a log's first frame has no previous frame: the triplane on exactly these images, beside it
                    keys = {(r["scene"], r["frame_index"], r["camera"]) for r in sel}
                    tri = [r for r in rows if r["cam_set"] == set_name and r["resolution"] == res
                           and r["method"] == "triplane" and (r["scene"], r["frame_index"], r["camera"]) in keys]
                    entry["triplane_same_images"] = metric_means(tri, metrics)
                out.append(entry)
    return out
