"""`tritool view`: shards (+ a trained run, + exported tokens) -> one Rerun recording (.rrd).

What is logged where: `tritool.view.entities` (one layout, defined once). Per frame, on the "time" timeline
(the frame's timestamp) and the "frame" timeline (its index), so scrubbing plays the drive:

- the rig: the ego under T_world_ego, each camera under the pose the data path gives it in the frame's
  reference ego frame (`data.dataset.reference_poses`: T_ego_cam, motion-compensated where the image has its
  own ego pose), as a pinhole (K, image size) with its image; an undistorted JPEG / PNG is logged as stored
  (never re-encoded), a distorted camera as the data path sees it (`load_views`: undistorted, pinhole K, so
  the pinhole is true; re-encoded as JPEG), with the shards' depth where they have it (16-bit PNG, as stored
  where the camera is undistorted);
- with a run: the frame encoded exactly as eval-recon does (`frame_inputs` at the run's training size,
  motion compensation as the run trained), rendered per camera at --resolution (default: the training
  size): reconstruction and ERROR_GAIN x |error| (PNG), rendered depth (16-bit PNG, centimetres), PSNR/SSIM
  as scalars; the three planes as meshes at their true ego positions (tritool.view.planes) coloured by one
  PCA fitted on the scene's first frame shown and applied to every frame (a colour means the same feature
  across the drive; nothing is held back, so memory does not grow with the scene), the grid's boxes;
- with tokens: the export's ego trajectory of the row (valid waypoints only, past and future strips).

The recording is written to a temporary name and renamed when complete; the blueprint (tritool.view.blueprint)
is stored in it.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import rerun as rr
import torch

from tritool import __version__
from tritool.atomic import atomic_path
from tritool.data.dataset import (frame_inputs, is_distorted, load_views, reference_poses, resolve_cameras,
                                  size_key)
from tritool.data.frame import CameraImage, Frame
from tritool.data.images import DEFAULT_MAX_IMAGE_PIXELS, check_encoded, encode_jpeg, encode_png
from tritool.data.frame_shards import ShardSet, manifest_hash
from tritool.errors import TritoolError
from tritool.geometry.camera import K_pixel_corner_origin
from tritool.metrics.image import psnr, ssim
from tritool.metrics.report import abs_error_u8, pca_basis, pca_colours, to_u8
from tritool.metrics.scoring import SSIM_MIN_SIDE  # below it SSIM is not logged
from tritool.view import planes as tri
from tritool.view.blueprint import blueprint, eye_for_grid
from tritool.view.entities import Paths

APPLICATION_ID = "tritool-view"
IMAGE_PLANE_M = 1.0  # where the image sits in its frustum in the 3D view
DEPTH_POINT_FILL = 0.3  # depth points in 3D (once shown): 0.3 of a pixel footprint; 1.0 makes walls
RENDER_DEPTH_PER_M = 100  # rendered depth PNG units per metre (cm: 0.01 m steps, up to 655 m)
MEDIA = {"jpeg": "image/jpeg", "png": "image/png"}
# Rows go into chunks when 8 MB of them wait, never by time: Rerun's default (every 8 ms) makes a chunk per row
# while frames render, each with its own schema (0.3 -> 0.17 MB for the 3-frame test recording), and any
# timer would make the file's size depend on the machine's speed.
BATCHER = rr.ChunkBatcherConfig(flush_tick=timedelta(days=1), flush_num_bytes=8 << 20)


@dataclass
class ViewRequest:
    scenes: list[str] | None = None  # None: the run's first held-out scene present, else the first scene
    frames: str | None = None  # "START:STOP" (frame indices, STOP excluded) or "I,J,K"; None: every frame
    cams: str = "all"  # a count, all, or NAME,NAME
    run: Path | None = None
    tokens: Path | None = None
    resolution: tuple[int, int] | None = None  # render size (None: the run's training size)
    device: str = "cpu"
    render_chunk: int = 16384
    max_image_pixels: int | None = DEFAULT_MAX_IMAGE_PIXELS
    jpeg_quality: int = 90  # images that must be re-encoded (undistorted, raw)


@dataclass
class ViewSummary:
    path: Path
    scenes: list[str]
    frames: int
    cameras: list[str]
    render_hw: tuple[int, int] | None
    trajectories: int = 0
    seconds: dict = field(default_factory=dict)  # read+log, encode+render
    image_bytes: int = 0  # encoded camera images logged (JPEG as stored, or re-encoded)
    depth_bytes: int = 0  # ground-truth depth PNGs logged
    render_bytes: int = 0  # reconstruction + error + rendered-depth PNGs logged
    bytes: int = 0  # the .rrd


# ------------------------------------------------------------------------------------------ selection


def select_scenes(ds: ShardSet, scenes: list[str] | None, run) -> list[str]:
    have = ds.scenes()
    if scenes:
        unknown = [s for s in scenes if s not in have]
        if unknown:
            raise TritoolError(f"--scenes: unknown scene(s) {unknown}; the shards have {have}", ds.root)
        return list(dict.fromkeys(scenes))
    if run is not None:
        held = [s for s in have if s in set(run.heldout_scenes or [])]
        if held:
            return held[:1]
    if not have:
        raise TritoolError("the shards have no scenes", ds.root)
    return have[:1]


def select_frames(refs: list, spec: str | None, scene: str) -> list:
    """refs of one scene (sorted by frame_index) chosen by "START:STOP" or "I,J,K" frame indices."""
    if spec is None or spec.strip() in ("", ":"):
        return refs
    index = {r.frame_index: r for r in refs}
    have = f"{refs[0].frame_index}..{refs[-1].frame_index}" if refs else "none"
    text = spec.strip()
    try:
        if ":" in text:
            lo, hi = text.split(":", 1)
            lo_i = int(lo) if lo.strip() else None
            hi_i = int(hi) if hi.strip() else None
            chosen = [r for r in refs
                      if (lo_i is None or r.frame_index >= lo_i) and (hi_i is None or r.frame_index < hi_i)]
        else:
            wanted = [int(v) for v in text.split(",") if v.strip()]
            missing = [i for i in wanted if i not in index]
            if missing:
                raise TritoolError(f"--frames: scene {scene!r} has no frame(s) {missing} (frames {have})")
            chosen = [index[i] for i in dict.fromkeys(wanted)]
    except ValueError:
        raise TritoolError(f"--frames {spec!r} must be START:STOP or I,J,K (frame indices)") from None
    if not chosen:
        raise TritoolError(f"--frames {spec!r}: no frames of scene {scene!r} (frames {have})")
    return chosen


# ------------------------------------------------------------------------------------------ tokens


def load_trajectories(tokens: Path, ds: ShardSet) -> tuple[dict, int]:
    """{(scene, frame_index): (xy (S, 2), valid (S,))} of a token export, and its past_steps. The export must
    come from these shards (its source manifest hash)."""
    from tritool.tokens.reader import TokenDataset

    td = TokenDataset(tokens)
    m = td.manifest
    if m.get("source_manifest_sha256") != manifest_hash(ds.root):
        raise TritoolError("--tokens were exported from other shards (tokens_manifest.json source_manifest_sha256 "
                           f"differs from {ds.root}/manifest.json)", tokens)
    past = int(m["trajectory"]["past_steps"])
    out = {}
    for k in range(len(td)):
        row = td.read_columns(k, ["scene", "frame_index", "traj_xy", "traj_valid"])
        out[(row["scene"], int(row["frame_index"]))] = (np.asarray(row["traj_xy"], np.float64).reshape(-1, 2),
                                                        np.asarray(row["traj_valid"], bool))
    return out, past


def valid_runs(xy: np.ndarray, valid: np.ndarray) -> list[np.ndarray]:
    """Contiguous runs of valid waypoints (at least two) as (n, 3) strips on the ground (z = 0)."""
    runs, cur = [], []
    for p, v in zip(xy, valid):
        if v:
            cur.append([p[0], p[1], 0.0])
        else:
            if len(cur) > 1:
                runs.append(np.array(cur))
            cur = []
    if len(cur) > 1:
        runs.append(np.array(cur))
    return runs


# ------------------------------------------------------------------------------------------ logging


def _transform(T: np.ndarray) -> rr.Transform3D:
    T = np.asarray(T, np.float64)
    return rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3])


def rig_image(cam: CameraImage, where: str, max_pixels: int | None, quality: int):
    """The image and depth of one camera as the data path sees it at its stored size:
    (encoded bytes, media type, K (3, 3), (H, W), depth PNG bytes or None, depth units per metre)."""
    fmt = cam.image_format
    H, W = int(cam.height), int(cam.width)
    if not is_distorted(cam) and fmt in MEDIA:  # the stored image is the data path's at this size
        check_encoded(cam.image_bytes, fmt, where, W, H, max_pixels)
        depth, per_m = None, None
        if cam.depth_bytes:
            check_encoded(cam.depth_bytes, "png", f"{where} depth", max_pixels=max_pixels)
            depth, per_m = bytes(cam.depth_bytes), 1.0 / float(cam.depth_scale)
        return bytes(cam.image_bytes), MEDIA[fmt], np.asarray(cam.K, np.float64), (H, W), depth, per_m
    img, K, d = load_views(cam, [None], with_depth=bool(cam.depth_bytes), where=where, max_pixels=max_pixels,
                           as_arrays=True)[0]
    depth, per_m = None, None
    if d is not None:
        per_m = 1.0 / float(cam.depth_scale)
        depth = encode_png(np.clip(np.round(d * per_m), 0, 65535).astype(np.uint16))
    return encode_jpeg(img, quality), MEDIA["jpeg"], K, (H, W), depth, per_m


def _pinhole(K: np.ndarray, hw: tuple[int, int]) -> rr.Pinhole:
    return rr.Pinhole(image_from_camera=K_pixel_corner_origin(np.asarray(K, np.float64)), resolution=[hw[1], hw[0]],
                      image_plane_distance=IMAGE_PLANE_M)


def _set_frame_time(rec: rr.RecordingStream, frame_index: int, timestamp_ns: int) -> None:
    rec.set_time("time", timestamp=np.datetime64(int(timestamp_ns), "ns"))
    rec.set_time("frame", sequence=int(frame_index))


class _Renderer:
    """A run's model on one frame, exactly as eval-recon encodes and renders it."""

    def __init__(self, run, cams: list[str], hw: tuple[int, int] | None, device: str, chunk: int,
                 max_pixels: int | None):
        self.run, self.cams, self.device, self.chunk, self.max_pixels = run, cams, device, chunk, max_pixels
        self.enc_hw = tuple(run.cfg.model.image_hw)
        self.hw = tuple(hw) if hw else self.enc_hw
        self.mc = run.cfg.train.motion_compensation

    def __call__(self, frame: Frame) -> dict:
        extra = [] if self.hw == self.enc_hw else [self.hw]
        item = frame_inputs(frame, self.cams, self.enc_hw, extra_hw=extra, motion_compensation=self.mc,
                            max_pixels=self.max_pixels)
        at = item if self.hw == self.enc_hw else item["extra"][size_key(self.hw)]
        T = item["T_ego_cam"][None].to(self.device)
        model = self.run.model
        with torch.no_grad():
            planes = model.encode(item["images"][None].to(self.device), item["K"][None].to(self.device), T)
            rgb, depth, _ = model.renderer.render_image(planes, at["K"][None].to(self.device), T, *self.hw,
                                                        chunk=self.chunk)
        return {"gt": at["images"].numpy(), "K": at["K"].double().numpy(), "pred": rgb[0].clamp(0, 1).cpu().numpy(),
                "depth": depth[0].cpu().numpy(), "planes": [p[0].float().cpu().numpy() for p in planes]}


@contextlib.contextmanager
def _recording(out: Path, bp) -> Iterator[rr.RecordingStream]:
    """A recording saved to a temporary name beside `out`, renamed onto it when the block succeeds. Logging
    errors raise (strict mode) instead of becoming warnings in a recording that silently lacks data."""
    was_strict = rr.strict_mode()
    rr.set_strict_mode(True)
    try:
        with atomic_path(out) as tmp:
            rec = rr.RecordingStream(APPLICATION_ID, batcher_config=BATCHER)
            rec.set_log_time_enabled(False)  # wall-clock of logging: noise in a recording of a drive
            rec.set_log_tick_enabled(False)
            rec.save(tmp, default_blueprint=bp)
            try:
                yield rec
                rec.flush()
            finally:
                rec.disconnect()
    finally:
        rr.set_strict_mode(was_strict)


def write_recording(data: Path, out: Path, req: ViewRequest,
                    on_progress: Callable[[int, int], None] | None = None) -> ViewSummary:
    from tritool.engine.checkpoint import load_run

    ds = ShardSet(data)
    cams = resolve_cameras(ds.camera_names, req.cams)
    run = load_run(req.run, req.device) if req.run is not None else None
    scenes = select_scenes(ds, req.scenes, run)
    per_scene = {s: select_frames(sorted(ds.refs(scenes=[s]), key=lambda r: r.frame_index), req.frames, s)
                 for s in scenes}
    trajectories, past = load_trajectories(req.tokens, ds) if req.tokens is not None else ({}, 0)
    render = _Renderer(run, cams, req.resolution, req.device, req.render_chunk, req.max_image_pixels) if run else None
    mc = render.mc if render else True
    summary = ViewSummary(Path(out), scenes, 0, cams, render.hw if render else None)
    total = sum(len(v) for v in per_scene.values())
    t_render = 0.0
    t0 = time.perf_counter()
    first = ds.read_frame(per_scene[scenes[0]][0])
    depth_cams = {c.name for c in first.cameras if c.depth_bytes and c.name in cams}  # for the blueprint's rows
    bp = blueprint([Paths(s) for s in scenes], cams, render is not None, depth_cams,
                   eye_for_grid(run.model.grid_spec) if run is not None else None)
    with _recording(Path(out), bp) as rec:
        rec.send_recording_name(f"tritool view: {', '.join(scenes)}")
        for scene in scenes:
            paths = Paths(scene)
            refs = per_scene[scene]
            rec.log(paths.world, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
            note = _info(data, scene, refs, run, req, mc)
            rec.log(paths.root + "/info", rr.TextDocument(note, media_type="text/plain"), static=True)
            ego_xyz = [np.asarray(ds.read_columns(r, ["T_world_ego"])["T_world_ego"], np.float64).reshape(4, 4)[:3, 3]
                       for r in refs]
            rec.log(paths.ego_path, rr.LineStrips3D([np.stack(ego_xyz)], colors=[[90, 90, 90]], radii=0.05),
                    static=True)
            if render is not None:
                _log_grid(rec, paths, run.model.grid_spec)
            basis = None
            for ref in refs:
                frame = ds.read_frame(ref)
                _set_frame_time(rec, frame.frame_index, frame.timestamp_ns)
                rec.log(paths.ego, _transform(frame.T_world_ego))
                by = {c.name: c for c in frame.cameras}
                missing = [c for c in cams if c not in by]
                if missing:
                    raise TritoolError(f"frame lacks camera(s) {missing}", frame.source_ref)
                chosen = [by[c] for c in cams]
                poses = reference_poses(frame, chosen, mc)
                for k, c in enumerate(chosen):
                    where = f"{frame.source_ref} {c.name}"
                    data_bytes, media, K, hw, depth, per_m = rig_image(c, where, req.max_image_pixels, req.jpeg_quality)
                    rec.log(paths.camera(c.name), _transform(poses[k]))
                    rec.log(paths.image(c.name), _pinhole(K, hw),
                            rr.EncodedImage(contents=data_bytes, media_type=media))
                    summary.image_bytes += len(data_bytes)
                    if depth is not None:
                        rec.log(paths.image(c.name) + "/depth", rr.EncodedDepthImage(
                            depth, media_type="image/png", meter=per_m, point_fill_ratio=DEPTH_POINT_FILL))
                        summary.depth_bytes += len(depth)
                if render is not None:
                    t1 = time.perf_counter()
                    r = render(frame)
                    t_render += time.perf_counter() - t1
                    summary.render_bytes += _log_render(rec, paths, cams, render.hw, r)
                    if basis is None:
                        basis = pca_basis(r["planes"])
                    _log_planes(rec, paths, r["planes"], basis)
                if req.tokens is not None:
                    row = trajectories.get((scene, frame.frame_index))
                    summary.trajectories += _log_trajectory(rec, paths, row, past)
                summary.frames += 1
                if on_progress:
                    on_progress(summary.frames, total)
    summary.seconds = {"total": time.perf_counter() - t0, "encode_render": t_render}
    summary.bytes = Path(out).stat().st_size
    return summary


def _info(data: Path, scene: str, refs: list, run, req: ViewRequest, mc: bool) -> str:
    split = "held out by the run" if run is not None and scene in (run.heldout_scenes or []) else (
        "trained on by the run" if run is not None and scene in (run.train_scenes or []) else "not used by the run")
    # plain text, not markdown: scene names and paths come from files, and markdown would render links in them
    lines = [f"scene {scene}", f"- shards: {data}",
             f"- frames: {len(refs)} ({refs[0].frame_index}..{refs[-1].frame_index})",
             f"- motion compensation: {'on' if mc else 'off'}", f"- tritool {__version__}"]
    if run is not None:
        lines += [f"- run: {run.path} ({split})",
                  "- planes: P_xy on the ground (z = 0), P_xz at the grid's left wall, P_yz at its front wall; "
                  "cells at their ego positions (inner and outer); colours: one PCA, fitted on this scene's first "
                  "frame shown, for every frame"]
    if req.tokens is not None:
        lines.append(f"- trajectories: {req.tokens} (valid waypoints only)")
    return "\n".join(lines)


def _log_grid(rec: rr.RecordingStream, paths: Paths, spec) -> None:
    centres, halves, _ = tri.grid_boxes(spec)  # inner orange, outer blue (labels would sit on the rig)
    rec.log(paths.grid, rr.Boxes3D(centers=centres, half_sizes=halves, colors=[[255, 170, 0], [120, 120, 255]],
                                   radii=0.05), static=True)
    for p in tri.PLANES:
        pos, tris = tri.plane_mesh(spec, p)
        rec.log(paths.plane(p), rr.Mesh3D(vertex_positions=pos, triangle_indices=tris, face_rendering="DoubleSided"),
                static=True)


def _log_render(rec: rr.RecordingStream, paths: Paths, cams: list[str], hw: tuple[int, int], r: dict) -> int:
    nbytes = 0
    for k, cam in enumerate(cams):
        base = paths.render(cam)
        gt = r["gt"][k].transpose(1, 2, 0).astype(np.float64)
        pred = r["pred"][k].transpose(1, 2, 0).astype(np.float64)
        recon, err = encode_png(to_u8(r["pred"][k])), encode_png(abs_error_u8(r["gt"][k], r["pred"][k]))
        depth = encode_png(np.clip(np.round(r["depth"][k] * RENDER_DEPTH_PER_M), 0, 65535).astype(np.uint16))
        rec.log(base, _pinhole(r["K"][k], hw))
        rec.log(f"{base}/recon", rr.EncodedImage(contents=recon, media_type="image/png"))
        rec.log(f"{base}/error", rr.EncodedImage(contents=err, media_type="image/png"))
        rec.log(f"{base}/depth", rr.EncodedDepthImage(depth, media_type="image/png", meter=RENDER_DEPTH_PER_M))
        rec.log(paths.metric("psnr", cam), rr.Scalars(psnr(gt, pred)))
        if min(hw) >= SSIM_MIN_SIDE:
            rec.log(paths.metric("ssim", cam), rr.Scalars(ssim(gt, pred)))
        nbytes += len(recon) + len(err) + len(depth)
    return nbytes


def _log_planes(rec: rr.RecordingStream, paths: Paths, planes: list[np.ndarray], basis) -> None:
    """The frame's cell colours (the meshes' positions are static: _log_grid)."""
    for name, plane in zip(tri.PLANES, planes):
        colours = tri.cell_vertex_colours(pca_colours(plane, basis))
        rec.log(paths.plane(name), rr.Mesh3D.from_fields(vertex_colors=colours))


def _log_trajectory(rec: rr.RecordingStream, paths: Paths, row, past: int) -> int:
    """The row's past (up to now) and future (from now) valid waypoints; empty strips for a frame without one."""
    parts = {"past": [], "future": []}
    if row is not None:
        xy, valid = row
        parts = {"past": valid_runs(xy[: past + 1], valid[: past + 1]),
                 "future": valid_runs(xy[past:], valid[past:])}
    for part, colour in (("past", [80, 160, 255]), ("future", [255, 120, 0])):
        rec.log(paths.trajectory(part), rr.LineStrips3D(parts[part], colors=[colour] * len(parts[part]), radii=0.08))
    return int(row is not None)
