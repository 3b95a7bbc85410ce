"""`tritool eval-recon`: encode held-out frames into triplanes, render every selected camera at each
requested resolution, score against ground truth with the pinned metrics (SPEC §6), next to three baselines
computed on the same images:

- mean colour: every pixel predicted as the mean colour of that camera over the run's training scenes;
- previous frame: the same camera's image of the frame just before in time on the same rig
  (`previous_frame_refs`; also across a log split into a trained and a held-out scene). For a moving rig
  this is the honest floor of a held-out frame; a log's first frame has none, so its summary says on how
  many images it was scored and gives the triplane's mean on exactly those images beside it;
- equal budget: each camera image downsampled so that all cameras together keep as many floats as the
  triplane (D_f * (Sx*Sy + Sx*Sz + Sy*Sz)), then upsampled back bicubically.

Which frames (SPEC §1 Held-out): by default exactly the run's held-out scenes, as its checkpoint records
them (`heldout_scenes`); a scene the run trained on (`train_scenes`) is refused unless the split is
"train", and then every table and metrics.json say "train".
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import torch

from tritool import __version__
from tritool.data.dataset import auto_workers, frame_loader, load_view, resolve_cameras, size_key
from tritool.data.images import DEFAULT_MAX_IMAGE_PIXELS
from tritool.data.frame_shards import ShardSet, manifest_hash
from tritool.errors import TritoolError
from tritool.metrics.image import METRIC_SETTINGS, mean_std, psnr, ssim
from tritool.metrics.report import REPORT_TITLE
from tritool.store.writer import sha256_file

METHODS = ("triplane", "mean_colour", "previous_frame", "equal_budget")
PREV_TOLERANCE_INTERVALS = 2.5  # a previous frame at most this many median frame intervals earlier
PREV_MAX_SPEED_MPS = 50.0  # ... and whose ego moved at most this fast (plus 1 m): the same rig, not another log
PREVIOUS_FRAME_RULE = ("the frame before in the same scene; for a scene's first frame, the last frame of the scene "
                       f"that ends latest before it, if at most {PREV_TOLERANCE_INTERVALS} median frame intervals "
                       f"earlier and the ego moved at most {PREV_MAX_SPEED_MPS:g} m/s x the gap + 1 m (a log split "
                       "into scenes); none otherwise")
SPLITS = ("heldout", "train")  # "val" is read as "heldout"
SSIM_MIN_SIDE = 11  # skimage's window for gaussian_weights=True, sigma=1.5: 2 * int(3.5 * 1.5 + 0.5) + 1


def check_score_sizes(sizes, option: str = "resolution") -> None:
    """Every (H, W) a score is taken at is large enough for SSIM's window; else a one-line TritoolError."""
    for H, W in sizes:
        if min(H, W) < SSIM_MIN_SIDE:
            raise TritoolError(f"{option} {H}x{W}: SSIM's Gaussian window (sigma 1.5) needs at least "
                               f"{SSIM_MIN_SIDE} pixels per side")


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


# What evaluate() allocates per pixel of a render resolution (float32 4 B, float64 8 B), for the bound
# check_eval_memory puts on a request before any of it is allocated:
# per camera of a set, all at once: its rays (pixel grid 8, origins 12, directions 12), the rendered RGB,
# depth and opacity (20) and their concatenation over chunks (20), the clamped RGB (12);
BYTES_PER_CAMERA_PIXEL = 8 + 12 + 12 + 20 + 20 + 12
# per image scored, one at a time: ground truth and prediction as float64 (48), the equal-budget baseline
# (float32 copy, upsample and clip: 36), SSIM's float64 working set (skimage, ~12 maps of one channel: 96);
BYTES_PER_SCORED_PIXEL = 48 + 36 + 96
# per camera of every frame in the loader's hands (the item scored and those decoded ahead): RGB float32;
BYTES_PER_LOADED_PIXEL = 12
# with --report, per camera of every frame, set and resolution: ground truth, prediction and depth kept.
BYTES_PER_REPORT_PIXEL = 12 + 12 + 4
LOADER_PREFETCH = 4  # items each DataLoader worker decodes ahead (FrameLoader's prefetch)
CV_MAX_VALUES = 2**31 - 1  # OpenCV's Mat: H*W*channels must fit an int


def physical_memory_bytes() -> int | None:
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def eval_memory_bytes(resolutions, enc_hw, cam_sets, n_cams: int, frames: int, workers: int,
                      report: bool) -> int:
    """Bytes evaluate() holds at its peak for this request (the BYTES_PER_* table above): the loader's frames
    at every size, the largest camera set rendered and scored at the largest resolution, and the report's
    pictures of every frame."""
    sizes = [tuple(enc_hw)] + [tuple(hw) for hw in resolutions if tuple(hw) != tuple(enc_hw)]
    loaded = sum(h * w for h, w in sizes) * n_cams * BYTES_PER_LOADED_PIXEL * (1 + workers * LOADER_PREFETCH)
    widest = max(len(cams) for _, cams in cam_sets)
    render = max(h * w for h, w in resolutions) * (widest * BYTES_PER_CAMERA_PIXEL + BYTES_PER_SCORED_PIXEL)
    pictures = (frames * sum(len(cams) for _, cams in cam_sets) * sum(h * w for h, w in resolutions)
                * BYTES_PER_REPORT_PIXEL) if report else 0
    return loaded + render + pictures


def check_eval_memory(resolutions, enc_hw, cam_sets, n_cams: int, frames: int, workers: int, report: bool,
                      limit: int | None = None) -> None:
    """Refuse, in one line with the size it would need, a request whose arrays cannot fit this machine's
    memory (`limit`, default: physical memory) or an image OpenCV cannot hold, before anything is allocated
    (a 100000x100000 render was a cv2.error traceback asking for 30 GB)."""
    limit = physical_memory_bytes() if limit is None else limit
    need = eval_memory_bytes(resolutions, enc_hw, cam_sets, n_cams, frames, workers, report)
    if limit is not None and need > limit:
        H, W = max(resolutions, key=lambda hw: hw[0] * hw[1])
        widest = max(len(cams) for _, cams in cam_sets)
        raise TritoolError(f"--resolution {H}x{W} with {widest} camera(s) would need about {need / 1e9:,.1f} GB for "
                           f"the arrays eval-recon holds ({H * W:,} pixels x cameras x bytes per pixel"
                           f"{', report pictures of every frame' if report else ''}), more than this machine's "
                           f"{limit / 1e9:,.1f} GB of memory; choose a smaller --resolution, fewer --cams, --limit "
                           "or no --report")
    for H, W in resolutions:
        if H * W * 3 > CV_MAX_VALUES:
            raise TritoolError(f"--resolution {H}x{W}: {H * W * 3:,} values per RGB image, more than OpenCV's "
                               f"limit of {CV_MAX_VALUES:,}")


def triplane_floats(model) -> int:
    sx, sy, sz = model.grid_spec.shape
    return model.cfg.feat_dim * (sx * sy + sx * sz + sy * sz)


def equal_budget_baseline(gt: np.ndarray, n_cameras: int, floats: int) -> tuple[np.ndarray, tuple[int, int]]:
    """gt (H, W, 3) -> (reconstruction (H, W, 3), kept (h, w)) with h*w*3*n_cameras <= floats."""
    H, W = gt.shape[:2]
    pixels = floats / (3 * n_cameras)
    scale = min(1.0, math.sqrt(pixels / (H * W)))
    h, w = max(1, int(H * scale)), max(1, int(W * scale))
    small = cv2.resize(gt.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    return np.clip(cv2.resize(small, (W, H), interpolation=cv2.INTER_CUBIC), 0, 1), (h, w)


def train_mean_colours(ds: ShardSet, cameras: list[str], scenes: list[str], hw=(32, 48),
                       max_pixels: int | None = DEFAULT_MAX_IMAGE_PIXELS) -> dict:
    """Per camera mean RGB over the frames of `scenes` (small decode for speed; a mean is resolution-free)."""
    sums = {c: np.zeros(3) for c in cameras}
    count = 0
    for frame in ds.iter_frames(scenes=scenes):
        by = {c.name: c for c in frame.cameras}
        for c in cameras:
            if c in by:
                img, _, _ = load_view(by[c], hw, where=f"{frame.source_ref} {c}", max_pixels=max_pixels)
                sums[c] += img.mean(dim=(1, 2)).double().numpy()
        count += 1
    if count == 0:
        raise TritoolError(f"no frames in scenes {scenes}: cannot compute the mean-colour baseline", ds.root)
    return {c: (s / count).tolist() for c, s in sums.items()}


def previous_frame_refs(ds: ShardSet, refs: list) -> dict:
    """For each ref (`RowRef`), the ref of the frame just before it in time on the same rig, or None
    (PREVIOUS_FRAME_RULE). Keys are (scene, frame_index). Reads only timestamps and poses, of the scored
    scenes and of the scene (from the manifest's time spans) that ends latest before a scene's first frame."""
    stamps: dict[str, list[tuple[int, object]]] = {}

    def scene_rows(scene: str) -> list[tuple[int, object]]:
        if scene not in stamps:
            rows = [(int(ds.read_columns(r, ["timestamp_ns"])["timestamp_ns"]), r) for r in ds.refs(scenes=[scene])]
            stamps[scene] = sorted(rows, key=lambda x: x[0])
        return stamps[scene]

    def interval(rows) -> float | None:
        return float(np.median(np.diff([t for t, _ in rows]))) if len(rows) > 1 else None

    def position(ref) -> np.ndarray:
        return np.asarray(ds.read_columns(ref, ["T_world_ego"])["T_world_ego"], dtype=np.float64).reshape(4, 4)[:3, 3]

    spans = [(s["name"], int(s["t_start_ns"]), int(s["t_end_ns"])) for s in ds.manifest["scenes"]
             if s.get("t_end_ns") is not None]
    out = {}
    for ref in refs:
        rows = scene_rows(ref.scene)
        t = next(ts for ts, r in rows if r == ref)
        earlier = [(ts, r) for ts, r in rows if ts < t]
        prev = earlier[-1][1] if earlier else None
        if prev is None:
            before = [(end, name) for name, start, end in spans if name != ref.scene and end < t]
            if before:
                end, name = max(before)
                other = scene_rows(name)
                step = interval(rows) or interval(other)
                gap = (t - end) / 1e9
                cand = other[-1][1]
                if step is not None and t - end <= PREV_TOLERANCE_INTERVALS * step and \
                        np.linalg.norm(position(cand) - position(ref)) <= PREV_MAX_SPEED_MPS * gap + 1.0:
                    prev = cand
        out[(ref.scene, ref.frame_index)] = prev
    return out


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
    """The output folder rules of the other commands for --out / --report (store.folder.output_folder): new, empty
    or eval-recon's own (EVAL_MARKERS), checked again, created and locked for the block; removed again if
    the block fails and this call created it."""
    from tritool.store.folder import output_folder

    return output_folder(Path(path), "metrics.json", "tritool eval-recon", markers=EVAL_MARKERS, option=option)


def check_output_dir(path: Path, option: str) -> None:
    """Fail before any work when `path` cannot become an output folder: an existing file, a file above it,
    a folder that is not writable, or one that holds files eval-recon did not write (a user's metrics.json
    or index.html is never replaced)."""
    from tritool.store.folder import check_output_folder

    p = Path(path)
    if p.exists():
        if not p.is_dir():
            raise TritoolError(f"{option} is an existing file, not a folder", p)
        if not os.access(p, os.W_OK | os.X_OK):
            raise TritoolError(f"{option}: folder is not writable", p)
        check_output_folder(p, "metrics.json", "tritool eval-recon", markers=EVAL_MARKERS, option=option)
        return
    check_can_create(p, option)


def check_can_create(path: Path, option: str) -> None:
    """Fail when nothing can be created at `path` (which does not exist yet): a file above it, or a nearest
    existing folder that is not writable."""
    p = Path(path)
    parent = p.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise TritoolError(f"{option}: {parent} is a file, so no folder can be made below it", p)
    if not os.access(parent, os.W_OK | os.X_OK):
        raise TritoolError(f"{option}: cannot create anything in {parent} (not writable)", p)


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


def evaluate(run_dir: Path, data: Path, req: EvalRequest, device: str = "cpu",
             on_progress: Callable[[int, int], None] | None = None,
             on_render: Callable[..., None] | None = None) -> tuple[dict, list[dict]]:
    """on_render(ref, cam_set, hw, cams, T_ref_cam, gt, K, pred), numpy, after each rendering: eval-recon
    --mcap's writer (tritool.view.eval_mcap.EvalMcap.add)."""
    from tritool.engine.checkpoint import load_run

    run = load_run(run_dir, device)
    model, cfg, ckpt_path = run.model, run.cfg, run.path
    ds = ShardSet(data)
    rig = ds.camera_names
    trained_on = run.cameras
    cam_sets = []
    for spec in req.cam_sets:
        try:
            cams = resolve_cameras(rig, spec)
        except TritoolError as e:
            raise TritoolError(f"{e.message} (checkpoint {ckpt_path.name} was trained on {trained_on})", data) from None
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
    means = train_mean_colours(ds, all_cams, mean_scenes, max_pixels=req.max_image_pixels)
    masks = _load_masks(req.masks_dir, all_cams)
    floats = triplane_floats(model)
    lpips_fn = None
    if req.lpips:
        from tritool.model.lpips_weights import build_lpips

        lpips_fn = build_lpips("alex").to(device).eval()

    previous = previous_frame_refs(ds, refs)
    prev_views = PreviousViews(ds, all_cams, resolutions, req.max_image_pixels)

    rows: list[dict] = []
    frame_times = []
    pictures = []
    total = len(refs) * len(cam_sets)
    done = 0
    # Each frame decoded once (at the scale its largest size needs) by loader workers, every size from it,
    # cameras in the frame's reference ego frame as the run was trained (frame_inputs).
    enc_hw = tuple(cfg.model.image_hw)
    loader = frame_loader(ds, refs, all_cams, enc_hw, extra_hw=[hw for hw in resolutions if tuple(hw) != enc_hw],
                          motion_compensation=cfg.train.motion_compensation, max_pixels=req.max_image_pixels,
                          workers=req.workers, device=device)
    for ref, item in zip(refs, loader):
        def view(hw):
            return item if tuple(hw) == enc_hw else item["extra"][size_key(hw)]

        prev_ref = previous[(ref.scene, ref.frame_index)]
        prev_images = prev_views.get(prev_ref)
        prev_views.remember(ref, {size_key(hw): dict(zip(all_cams, view(hw)["images"])) for hw in resolutions})

        for set_name, cams in cam_sets:
            idx = [all_cams.index(c) for c in cams]
            t0 = time.perf_counter()
            images = view(enc_hw)["images"][idx][None].to(device)
            K_enc = view(enc_hw)["K"][idx][None].to(device)
            T = item["T_ego_cam"][idx][None].to(device)
            with torch.no_grad():
                planes = model.encode(images, K_enc, T)
            for (H, W) in resolutions:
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
                    pred = rgb[k].permute(1, 2, 0).numpy().astype(np.float64)
                    keep = None
                    if c in masks:
                        keep = cv2.resize(masks[c], (W, H), interpolation=cv2.INTER_NEAREST) == 0
                    preds = {
                        "triplane": pred,
                        "mean_colour": np.broadcast_to(np.asarray(means[c]), gt.shape),
                        "equal_budget": equal_budget_baseline(gt, len(cams), floats)[0],
                    }
                    prev_img = prev_images.get(size_key((H, W)), {}).get(c)
                    if prev_img is not None:
                        preds["previous_frame"] = prev_img.permute(1, 2, 0).numpy().astype(np.float64)
                    for method, p in preds.items():
                        row = {"scene": ref.scene, "frame_index": ref.frame_index, "cam_set": set_name,
                               **({"previous": [prev_ref.scene, prev_ref.frame_index]} if method == "previous_frame" else {}),
                               "resolution": f"{H}x{W}", "camera": c, "method": method,
                               "psnr": psnr(gt, p, keep), "ssim": ssim(gt, p, keep)}
                        if lpips_fn is not None:
                            row["lpips"] = _lpips(lpips_fn, gt, p, device)
                        rows.append(row)
                if req.report_dir is not None:
                    pictures.append({"scene": ref.scene, "frame_index": ref.frame_index, "cam_set": set_name,
                                     "resolution": f"{H}x{W}", "cams": cams,
                                     "gt": torch.stack(gts).numpy(), "pred": rgb.numpy(), "depth": depth[0].cpu().numpy(),
                                     "planes": [p[0].cpu().numpy() for p in planes]})
            done += 1
            if on_progress:
                on_progress(done, total)

    summary = summarise(rows, cam_sets, resolutions, lpips_fn is not None)
    result = {
        "tritool_version": __version__,
        "checkpoint": str(ckpt_path),
        "checkpoint_sha256": sha256_file(ckpt_path),
        "data": str(data),
        "manifest_sha256": manifest_hash(Path(data)),
        "split": split,
        "scenes": sorted({r.scene for r in refs}),
        "frames": len(refs),
        "trained_on_cameras": trained_on,
        "train_scenes": run.train_scenes,
        "heldout_scenes": run.heldout_scenes,
        "mean_colour_scenes": mean_scenes,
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
                            for r in refs for p in [previous[(r.scene, r.frame_index)]]},
        "triplane_floats": floats,
        "train_mean_colours": means,
        "frame_seconds": frame_times,
        "summary": summary,
        "per_image": rows,
    }
    return result, pictures


def summarise(rows: list[dict], cam_sets, resolutions, with_lpips: bool) -> list[dict]:
    """Mean/std per (camera set, resolution, method) and per camera within it."""
    out = []
    metrics = ("psnr", "ssim", "lpips") if with_lpips else ("psnr", "ssim")
    for set_name, cams in cam_sets:
        for (H, W) in resolutions:
            res = f"{H}x{W}"
            for method in METHODS:
                sel = [r for r in rows if r["cam_set"] == set_name and r["resolution"] == res and r["method"] == method]
                entry = {"cam_set": set_name, "cameras": cams, "resolution": res, "method": method,
                         "images": len(sel), "frames": len({(r["scene"], r["frame_index"]) for r in sel})}
                for m in metrics:
                    entry[f"{m}_mean"], entry[f"{m}_std"] = mean_std([r[m] for r in sel])
                entry["per_camera"] = {}
                for c in cams:
                    sc = [r for r in sel if r["camera"] == c]
                    entry["per_camera"][c] = {f"{m}_mean": mean_std([r[m] for r in sc])[0] for m in metrics}
                if method == "previous_frame":
                    # a log's first frame has no previous frame: the triplane on exactly these images, beside it
                    keys = {(r["scene"], r["frame_index"], r["camera"]) for r in sel}
                    tri = [r for r in rows if r["cam_set"] == set_name and r["resolution"] == res
                           and r["method"] == "triplane" and (r["scene"], r["frame_index"], r["camera"]) in keys]
                    entry["triplane_same_images"] = {f"{m}_mean": mean_std([r[m] for r in tri])[0] for m in metrics}
                out.append(entry)
    return out


class PreviousViews:
    """The previous frame's images for the previous-frame baseline, per size and camera: the frame scored just
    before when it is that frame (consecutive frames are decoded once), else decoded here."""

    def __init__(self, ds: ShardSet, cameras: list[str], resolutions, max_pixels):
        self.ds, self.cameras, self.resolutions, self.max_pixels = ds, cameras, list(resolutions), max_pixels
        self.last: tuple | None = None

    def remember(self, ref, images: dict) -> None:
        """images: {size_key: {camera: (3, H, W) tensor}} of the frame just scored."""
        self.last = (ref, images)

    def get(self, ref) -> dict:
        if ref is None:
            return {}
        if self.last is not None and self.last[0] == ref:
            return self.last[1]
        frame = self.ds.read_frame(ref)
        have = [c for c in self.cameras if c in {cam.name for cam in frame.cameras}]
        if not have:
            return {}
        from tritool.data.dataset import frame_inputs

        first, *rest = self.resolutions
        item = frame_inputs(frame, have, first, extra_hw=rest, max_pixels=self.max_pixels)
        views = {size_key(first): item, **{size_key(hw): item["extra"][size_key(hw)] for hw in rest}}
        return {k: dict(zip(have, v["images"])) for k, v in views.items()}


def _lpips(fn, gt, pred, device) -> float:
    a = torch.from_numpy(np.ascontiguousarray(gt)).permute(2, 0, 1)[None].float().to(device) * 2 - 1
    b = torch.from_numpy(np.ascontiguousarray(pred)).permute(2, 0, 1)[None].float().to(device) * 2 - 1
    with torch.no_grad():
        return float(fn(a, b).reshape(()))
