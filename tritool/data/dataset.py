"""Torch dataset over frame shards: frames -> model inputs (images, K, camera poses) at the sizes asked for.

The data path, once for fit, eval-recon and export-tokens (`frame_inputs`):

1. decode each JPEG straight at the smallest libjpeg-turbo DCT scale (1/2, 1/4, 1/8) that is still at
   least the largest size needed (`images.jpeg_reduction`); PNG / raw images decode at their stored size;
2. INTER_AREA to each requested size (bilinear up to 1.6x and when upsampling), K rescaled by the pixel-centre rule
   (SPEC §1), which composes exactly across the reduced decode and the resize; a distorted image (plumb_bob,
   equidistant, or f-theta, to the pinhole its K names) instead goes from the decoded image straight to
   each size through remap tables computed once per (calibration, size) and cached (`load_views`), its
   depth labels through the same undistortion (nearest);
3. express every camera in the frame's reference ego frame (motion compensation, SPEC §1):
   T_ref_cam = inv(T_world_ego_ref) @ T_world_ego_img @ T_ego_cam.

Rows are read through the memory-mapped `ShardSet`, so each DataLoader worker streams only the frames it
is asked for. Nothing here knows which dataset the shards came from.
"""

from __future__ import annotations

import functools
from typing import Iterator, Sequence

import cv2
import numpy as np
import torch

from tritool.data.frame import CameraImage, Frame
from tritool.data.images import DEFAULT_MAX_IMAGE_PIXELS, decode_depth, decode_rgb, jpeg_reduction
from tritool.data.frame_shards import ShardSet
from tritool.errors import TritoolError
from tritool.geometry.camera import (FTHETA_COEFFS, ftheta_project, pixel_grid, resize_intrinsics,
                                     scale_intrinsics)
from tritool.geometry.se3 import invert_T

# Remap tables kept per process: 7 cameras x a few sizes; one table set is ~6 bytes per output pixel
# (1 MB at 320x512, 3.5 MB at 576x1024), so 32 of them stay well under the memory of one batch.
UNDISTORT_CACHE_SIZE = 32
# After a reduced decode the image is 1-2x the size asked for. Up to 1.6x, bilinear (a 2-pixel tent) is as
# close to a full decode + INTER_AREA as OpenCV's fractional INTER_AREA is, at 1/6 of its cost: the six
# nuScenes images at 1.41x / 1.56x (320x512 from the 1/2 decode) +0.0 to +0.7 dB; in a sweep over 1.1-2.0x
# on them and three Waymo images bilinear falls behind from 1.6x (-0.4 to -1.8 dB at 1.6, -3 to -6 at 1.9).
LINEAR_MAX_RATIO = 1.6


def resolve_cameras(rig: list[str], spec: str | int | list[str] | None) -> list[str]:
    """Camera selection: a count (first N of the rig order, front-facing first), "all", or names."""
    if spec is None or spec == "all":
        return list(rig)
    if isinstance(spec, list):
        names = spec
    elif isinstance(spec, int) or str(spec).strip().isdigit():
        n = int(spec)
        if n < 1:
            raise TritoolError(f"--cams {n}: need at least one camera")
        if n > len(rig):
            raise TritoolError(f"--cams {n}: the rig has only {len(rig)} cameras ({', '.join(rig)})")
        return list(rig[:n])
    else:
        names = [s.strip() for s in str(spec).split(",") if s.strip()]
    unknown = [n for n in names if n not in rig]
    if unknown or not names:
        raise TritoolError(f"--cams: unknown camera(s) {unknown or names}; the rig has {', '.join(rig)}")
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:  # each camera would be encoded and scored twice
        raise TritoolError(f"--cams: camera(s) {twice} named more than once in {','.join(names)}")
    return names


# ------------------------------------------------------------------------------------------ undistortion


def _distortion(cam: CameraImage) -> tuple[str, tuple[float, ...]] | None:
    """(model, coefficients) when the camera has a non-zero distortion, else None. For "ftheta":
    (fx, fy, cx, cy of the stored K, fw_poly_0..4): the remap needs the forward polynomial and the stored
    pixel frame it is in (`_ftheta_maps`)."""
    D = np.asarray(cam.distortion, dtype=np.float64).reshape(-1)
    if cam.distortion_model == "ftheta":
        K = np.asarray(cam.K, dtype=np.float64)
        return "ftheta", (K[0, 0], K[1, 1], K[0, 2], K[1, 2], *D[:FTHETA_COEFFS].tolist())
    if cam.distortion_model not in ("plumb_bob", "equidistant") or not np.any(D != 0):
        return None
    return cam.distortion_model, tuple(D[:4].tolist() if cam.distortion_model == "equidistant" else D.tolist())


def is_distorted(cam: CameraImage) -> bool:
    """True when load_views remaps this camera's image: a non-zero plumb_bob / equidistant distortion, or an
    f-theta camera (always: its image is remapped to the pinhole K chosen at ingest)."""
    return _distortion(cam) is not None


def _ftheta_maps(K_src: np.ndarray, D: tuple, K_new: np.ndarray, hw: tuple[int, int]):
    """Float remap tables (map_x, map_y (H, W) float32) for an f-theta image: each output pixel's pinhole
    ray (K_new) through the forward polynomial (`ftheta_project`, in the stored pixels of D's K), then into
    the source image of K_src by the affine between the two Ks (the pixel-centre resize rule, which
    scale_intrinsics applies to K: u_src = sx u + (cx_src - sx cx)). Rays past the lens's rising range
    map outside the image (black)."""
    fx0, fy0, cx0, cy0, *fw = D
    sx, sy = K_src[0, 0] / fx0, K_src[1, 1] / fy0
    uv = pixel_grid(*hw)
    y = (uv[..., 1] - K_new[1, 2]) / K_new[1, 1]
    x = (uv[..., 0] - K_new[0, 2] - K_new[0, 1] * y) / K_new[0, 0]
    src, valid = ftheta_project(np.stack([x, y, np.ones_like(x)], -1), cx0, cy0, fw)
    map_x = np.where(valid, sx * src[..., 0] + (K_src[0, 2] - sx * cx0), -1e4).astype(np.float32)
    map_y = np.where(valid, sy * src[..., 1] + (K_src[1, 2] - sy * cy0), -1e4).astype(np.float32)
    return map_x, map_y


@functools.lru_cache(maxsize=UNDISTORT_CACHE_SIZE)
def _maps(model: str, K_src: tuple, D: tuple, K_new: tuple, hw: tuple[int, int]):
    K_src, K_new = np.array(K_src).reshape(3, 3), np.array(K_new).reshape(3, 3)
    size = (hw[1], hw[0])
    if model == "ftheta":
        m1, m2 = cv2.convertMaps(*_ftheta_maps(K_src, D, K_new, hw), cv2.CV_16SC2)
    elif model == "equidistant":
        m1, m2 = cv2.fisheye.initUndistortRectifyMap(K_src, np.array(D), np.eye(3), K_new, size, cv2.CV_16SC2)
    else:
        m1, m2 = cv2.initUndistortRectifyMap(K_src, np.array(D), np.eye(3), K_new, size, cv2.CV_16SC2)
    m1.flags.writeable = m2.flags.writeable = False  # shared by every call: nobody edits them
    return m1, m2


def undistort_maps(model: str, D, K_src: np.ndarray, K_new: np.ndarray, hw: tuple[int, int]):
    """Remap tables (map1 (H, W, 2) int16, map2 (H, W) uint16: OpenCV's fixed-point CV_16SC2 pair, the
    format cv2.undistort builds internally) that take an image with distortion `D` (model "plumb_bob" or
    "equidistant") and pinhole `K_src` to the undistorted (H, W) = hw image of pinhole K_new; for "ftheta",
    D is `_distortion`'s (stored K's fx, fy, cx, cy, fw_poly_0..4) and K_src the stored K rescaled to the
    source image's size. Computed once per (calibration, size) in each process (LRU of
    UNDISTORT_CACHE_SIZE)."""
    return _maps(model, tuple(np.asarray(K_src, np.float64).reshape(-1).tolist()), tuple(D),
                 tuple(np.asarray(K_new, np.float64).reshape(-1).tolist()), (int(hw[0]), int(hw[1])))


# ------------------------------------------------------------------------------------------ one camera


def _resize_extent(img: np.ndarray, extent_hw: tuple[float, float], hw: tuple[int, int]) -> np.ndarray:
    """Resize an image whose first extent_hw = (H/s, W/s) pixels are the stored image (a reduced decode
    rounds its size up: the rest is the encoder's edge padding) to hw, mapping [0, extent) onto [0, hw)
    exactly: INTER_AREA downsampling by more than LINEAR_MAX_RATIO, INTER_LINEAR below (and upsampling)."""
    H, W = hw
    if img.shape[:2] == (H, W) and extent_hw == (H, W):
        return img
    ratio = max(extent_hw[0] / H, extent_hw[1] / W)
    interp = cv2.INTER_LINEAR if ratio <= LINEAR_MAX_RATIO else cv2.INTER_AREA
    if img.shape[:2] == extent_hw:
        return cv2.resize(img, (W, H), interpolation=interp)
    # Explicit scale factors: OpenCV then uses exactly them, whatever the input's size (output pixel j covers
    # input [j / f, (j + 1) / f), its centre at (j + 0.5) / f - 0.5); the size it derives, round(n * f), can
    # exceed hw by one pixel over the padding: cropped.
    out = cv2.resize(img, None, fx=W / extent_hw[1], fy=H / extent_hw[0], interpolation=interp)
    return out[:H, :W]


def images_to_tensor(imgs: Sequence[np.ndarray]) -> torch.Tensor:
    """(H, W, 3) uint8 images -> (N, 3, H, W) float32 in [0, 1]: one strided conversion for the whole stack
    (per image and then torch.stack costs ~2.4x more: the float images are copied twice), contiguous (a
    plain .float() of the permuted view keeps channels-last strides, and convolutions then round differently
    from a batch that came through a worker)."""
    x = torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2)
    return x.to(torch.float32, memory_format=torch.contiguous_format).div_(255.0)


def resize_depth(depth: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Depth labels (H0, W0) metres (0 = none) at size hw = (H, W): each pixel takes the source pixel under
    its centre (INTER_NEAREST_EXACT: source pixel floor((j + 0.5) / f), the pixel-centre rule); where that
    one has no depth, the nearest of the depths whose source pixel centres fall inside the pixel. Sparse
    labels need it: LiDAR depth covers ~0.2% of a 1936x1216 DGP image, and nearest alone kept one source
    pixel in f^2 (at 64x96, ~13 of its ~5,000 points)."""
    H, W = int(hw[0]), int(hw[1])
    d = cv2.resize(depth, (W, H), interpolation=cv2.INTER_NEAREST_EXACT)
    holes = d <= 0
    if (H < depth.shape[0] or W < depth.shape[1]) and holes.any():
        r, c = np.nonzero(depth > 0)
        rows = np.minimum(((r + 0.5) * (H / depth.shape[0])).astype(np.int64), H - 1)
        cols = np.minimum(((c + 0.5) * (W / depth.shape[1])).astype(np.int64), W - 1)
        pooled = np.full(H * W, np.inf, dtype=np.float32)
        np.minimum.at(pooled, rows * W + cols, depth[r, c])
        pooled = pooled.reshape(H, W)
        d = np.where(holes & np.isfinite(pooled), pooled, d)
    return d


def load_views(cam: CameraImage, sizes: Sequence[tuple[int, int] | None], with_depth: bool = False,
               where: str = "", max_pixels: int | None = DEFAULT_MAX_IMAGE_PIXELS, as_arrays: bool = False) -> list[tuple]:
    """One camera image decoded once, at the DCT scale the largest of `sizes` allows, then per size (None: the
    stored size) resized with K rescaled and, where the camera has distortion, undistorted to the pinhole K
    the model assumes.

    A distorted image is resampled once: its undistortion tables (cached per calibration and size) map each
    output pixel straight into the decoded image, bilinearly, wherever the decoded image is at most 2x the
    size in each axis (bilinear spans 2 pixels). Beyond 2x (1920x1280 at 1/8 for 64x96 is 2.5x) it is
    undistorted at the decoded size, then INTER_AREA. Measured on the 1920x1280 Waymo FRONT image at 320x512
    against a full-size cv2.undistort + INTER_AREA: 39.6 dB at 0.9 ms (undistorting at the decoded size
    first: 43.4 dB at 9.2 ms, more than the 1/2 decode itself; resizing first, then undistorting: 36.9 dB).

    Returns per size (image (3, H, W) float32 [0, 1], K (3, 3) float32, depth (H, W) float32 metres (0 = none)
    or None) as tensors, or with as_arrays (image (H, W, 3) uint8, K (3, 3) float64, depth) as numpy. Depth
    labels are registered with their image: one nearest-neighbour lookup from their stored size through the
    same undistortion (the very same tables when both are at the stored size).
    """
    H0, W0 = int(cam.height), int(cam.width)
    hws = [(H0, W0) if hw is None else (int(hw[0]), int(hw[1])) for hw in sizes]
    s = jpeg_reduction((H0, W0), hws) if cam.image_format == "jpeg" else 1
    img = decode_rgb(cam.image_bytes, cam.image_format, where, cam.width, cam.height, max_pixels=max_pixels, reduce=s)
    depth = None
    if with_depth and cam.depth_bytes:
        depth = decode_depth(cam.depth_bytes, cam.depth_scale, where, max_pixels=max_pixels)
    K = np.asarray(cam.K, dtype=np.float64)
    dist = _distortion(cam)
    K_dec = scale_intrinsics(K, 1 / s, 1 / s)  # decoded pixel i = stored [s*i, s*i + s), padding included
    extent = (H0 / s, W0 / s) if s > 1 else (H0, W0)
    undistorted_decode = None
    out = []
    for hw in hws:
        K_t = resize_intrinsics(K, (H0, W0), hw)  # the same for a reduced decode: the pixel-centre rule composes
        if dist is None:
            im = _resize_extent(img, extent, hw)
        elif extent[0] <= 2 * hw[0] and extent[1] <= 2 * hw[1]:
            im = cv2.remap(img, *undistort_maps(*dist, K_dec, K_t, hw), cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        else:
            if undistorted_decode is None:
                undistorted_decode = cv2.remap(img, *undistort_maps(*dist, K_dec, K_dec, img.shape[:2]),
                                               cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            im = _resize_extent(undistorted_decode, extent, hw)
        d = None
        if depth is not None:
            if dist is not None:
                K_d = resize_intrinsics(K, (H0, W0), depth.shape[:2])
                d = cv2.remap(depth, *undistort_maps(*dist, K_d, K_t, hw), cv2.INTER_NEAREST,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            elif depth.shape[:2] != hw:
                d = resize_depth(depth, hw)
            else:
                d = depth
        out.append((im, K_t, d))
    if as_arrays:
        return out
    return [(images_to_tensor([im])[0], torch.from_numpy(K_t).float(), None if d is None else torch.from_numpy(d))
            for im, K_t, d in out]


def load_view(cam: CameraImage, image_hw: tuple[int, int] | None, with_depth: bool = False, where: str = "",
              max_pixels: int | None = DEFAULT_MAX_IMAGE_PIXELS):
    """load_views at one size: (image (3,H,W) float32 [0,1], K (3,3) float32, depth (H,W) or None)."""
    return load_views(cam, [image_hw], with_depth, where, max_pixels)[0]


# ------------------------------------------------------------------------------------------ one frame


def reference_poses(frame: Frame, cams: Sequence[CameraImage], motion_compensation: bool = True) -> np.ndarray:
    """(N, 4, 4) float64: each camera in the frame's reference ego frame (the ego at frame.timestamp_ns,
    frame.T_world_ego): T_ref_cam = inv(T_world_ego_ref) @ T_world_ego_img @ T_ego_cam, where the image
    carries its own ego pose; T_ego_cam where it does not, or with motion_compensation off."""
    T_ref_world = invert_T(np.asarray(frame.T_world_ego, dtype=np.float64))
    out = []
    for c in cams:
        T = np.asarray(c.T_ego_cam, dtype=np.float64)
        if motion_compensation and c.T_world_ego is not None:
            T = T_ref_world @ np.asarray(c.T_world_ego, dtype=np.float64) @ T
        out.append(T)
    return np.stack(out)


def size_key(hw: tuple[int, int]) -> str:
    return f"{int(hw[0])}x{int(hw[1])}"


def frame_inputs(frame: Frame, cameras: Sequence[str], image_hw: tuple[int, int] | None,
                 extra_hw: Sequence[tuple[int, int]] = (), motion_compensation: bool = True,
                 with_depth: bool = False, max_pixels: int | None = DEFAULT_MAX_IMAGE_PIXELS) -> dict:
    """A frame -> the model's inputs for `cameras`, every camera in the frame's reference ego frame
    (`reference_poses`): the one data path of fit, eval-recon and export-tokens.

    Returns images (N, 3, H, W) float32 [0, 1] and K (N, 3, 3) float32 at image_hw (None: stored size),
    T_ego_cam (N, 4, 4) float32 = T_ref_cam (camera -> reference ego frame, what the model calls ego),
    T_world_ego (4, 4) float64 (the reference pose), scene, frame_index, timestamp_ns, cameras, with_depth:
    depth (N, H, W) metres (0 = none); and for each size of extra_hw, extra["HxW"] = {images, K[, depth]}
    from the same decode (each image decoded once, at the scale the largest size needs).
    """
    by_name = {c.name: c for c in frame.cameras}
    missing = [n for n in cameras if n not in by_name]
    if missing:
        raise TritoolError(f"frame lacks camera(s) {missing}", frame.source_ref)
    cams = [by_name[n] for n in cameras]
    sizes = [image_hw, *extra_hw]
    per_cam = [load_views(c, sizes, with_depth, f"{frame.source_ref} {c.name}", max_pixels, as_arrays=True)
               for c in cams]

    def stacked(k: int) -> dict:
        views = [v[k] for v in per_cam]
        d = {"images": images_to_tensor([v[0] for v in views]),
             "K": torch.from_numpy(np.stack([v[1] for v in views])).float()}
        if with_depth:
            d["depth"] = torch.from_numpy(np.stack([v[2] if v[2] is not None else np.zeros(v[0].shape[:2], np.float32)
                                                    for v in views]))
        return d

    item = stacked(0)
    item.update({
        "T_ego_cam": torch.from_numpy(reference_poses(frame, cams, motion_compensation)).float(),
        "T_world_ego": torch.from_numpy(np.asarray(frame.T_world_ego, dtype=np.float64)),
        "scene": frame.scene,
        "frame_index": frame.frame_index,
        "timestamp_ns": frame.timestamp_ns,
    })
    if extra_hw:
        item["extra"] = {size_key(hw): stacked(k + 1) for k, hw in enumerate(extra_hw)}
    return item


# ------------------------------------------------------------------------------------------ dataset, loader


class FrameDataset(torch.utils.data.Dataset):
    """Frames of one split (or the given refs) as `frame_inputs` items: images (N,3,H,W) in [0,1], K (N,3,3),
    T_ego_cam (N,4,4) (reference ego frame), T_world_ego (4,4), optional depth (N,H,W) metres (0 = none),
    extra sizes, plus scene / frame_index / timestamp_ns."""

    def __init__(self, root, split: str | None = "train", cameras=None, image_hw: tuple[int, int] | None = None,
                 with_depth: bool = False, scenes: list[str] | None = None, motion_compensation: bool = True,
                 max_pixels: int | None = DEFAULT_MAX_IMAGE_PIXELS, extra_hw: Sequence[tuple[int, int]] = (),
                 refs: list | None = None):
        self.shards = root if isinstance(root, ShardSet) else ShardSet(root)
        if not self.shards.rig:
            raise TritoolError("shards have no camera calibrations (empty rig in manifest.json)", self.shards.root)
        self.cameras = resolve_cameras(self.shards.camera_names, cameras)
        self.image_hw = image_hw
        self.extra_hw = [tuple(hw) for hw in extra_hw]
        self.with_depth = with_depth
        self.motion_compensation = motion_compensation
        self.max_pixels = max_pixels
        self.split = split
        self.refs = list(refs) if refs is not None else self.shards.refs(split=split, scenes=scenes)
        if not self.refs and refs is None:
            have = {s["name"]: s["split"] for s in self.shards.manifest["scenes"]}
            raise TritoolError(f"split {split!r} has no frames (scenes and splits: {have})", self.shards.root)

    def __len__(self) -> int:
        return len(self.refs)

    def __getitem__(self, i: int) -> dict:
        frame = self.shards.read_frame(self.refs[i])
        return frame_inputs(frame, self.cameras, self.image_hw, self.extra_hw, self.motion_compensation,
                            self.with_depth, self.max_pixels)


def auto_workers() -> int:
    """DataLoader workers when none are asked for: one core per process stays with the training step,
    up to 4 decode (0 on a one-core machine); under torchrun the machine's cores are split between ranks."""
    from tritool.machine import cores_per_process

    return max(0, min(4, cores_per_process() - 1))


class _Failed:
    """A TritoolError raised in a worker, carried to the main process as data (torch re-raises worker
    exceptions as `type(e)(traceback text)`, which would turn the one-line error into a traceback)."""

    def __init__(self, e: TritoolError):
        self.message, self.where = e.message, e.where


class _Guarded(torch.utils.data.Dataset):
    def __init__(self, dataset):
        self.dataset = dataset

    def __len__(self):
        return len(self.dataset)

    def __getitem__(self, i):
        try:
            return self.dataset[i]
        except TritoolError as e:
            return _Failed(e)


def _collate(items):
    if isinstance(items, _Failed):
        return items
    for it in items:
        if isinstance(it, _Failed):
            return it
    return torch.utils.data.default_collate(items)


def _convert(item):
    return item if isinstance(item, _Failed) else torch.utils.data.default_convert(item)


def _worker_init(_worker_id: int) -> None:
    cv2.setNumThreads(1)  # one decode per worker process: OpenCV's own threads would only compete


def worker_context():
    """Workers start from a forkserver: a fresh interpreter that has imported the data path and never ran a
    thread pool, forked per worker. Forking the caller instead copies its OpenCV / OpenMP pools mid-state:
    a forked worker hung in cv2.setNumThreads (pthread_cond_destroy on a pool condition the parent's threads
    held), as export-tokens' scene processes did in torch's first parallel op (jobs/units.run_units)."""
    import multiprocessing

    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["tritool.data.dataset"])  # imported once in the server, not per worker
    return ctx


class FrameLoader:
    """Iterates a dataset through a DataLoader that overlaps decoding with the caller's work: `workers`
    processes (None: auto_workers()), persistent, 4 items prefetched each, pinned memory for CUDA. Items come
    in sampler order whatever the worker count, so results do not depend on it. A TritoolError in a worker
    surfaces here as the same one-line error.

    batch_sampler: batches of indices, collated (fit); without it, one item per index in order, uncollated."""

    def __init__(self, dataset, batch_sampler=None, workers: int | None = None, device=None, prefetch: int = 4):
        n = auto_workers() if workers is None else int(workers)
        if n < 0:
            raise TritoolError(f"--workers {n}: must be 0 or more")
        self.workers = n
        kwargs = dict(num_workers=n, pin_memory=torch.device(device or "cpu").type == "cuda")
        if n > 0:
            kwargs.update(persistent_workers=True, prefetch_factor=prefetch, worker_init_fn=_worker_init,
                          multiprocessing_context=worker_context())
        if batch_sampler is not None:
            kwargs.update(batch_sampler=batch_sampler, collate_fn=_collate)
        else:
            kwargs.update(batch_size=None, collate_fn=_convert)
        self.loader = torch.utils.data.DataLoader(_Guarded(dataset), **kwargs)

    def __len__(self) -> int:
        return len(self.loader)

    def __iter__(self) -> Iterator:
        for batch in self.loader:
            if isinstance(batch, _Failed):
                self.close()  # this loader is done for: its workers stop now, not at some later garbage collection
                raise TritoolError(batch.message, batch.where)
            yield batch

    def close(self) -> None:
        """Stop the worker processes now. Persistent workers otherwise live until the loader is freed, and a
        loader caught in a reference cycle (a raised error's traceback makes one) is freed by the cyclic garbage
        collector, which finalises the index queues' feeder threads before the iterator: the iterator's
        "stop" messages never reach the workers and each one waits out torch's 5 s join timeout (measured: a
        gc.collect() of 10 s after an error with 2 workers). torch has no public call for this."""
        it = getattr(self.loader, "_iterator", None)
        if it is not None and hasattr(it, "_shutdown_workers"):
            it._shutdown_workers()
        self.loader._iterator = None


def frame_loader(root, refs: list, cameras, image_hw, *, extra_hw=(), motion_compensation: bool = True,
                 with_depth: bool = False, max_pixels: int | None = DEFAULT_MAX_IMAGE_PIXELS,
                 workers: int | None = None, device=None) -> FrameLoader:
    """`frame_inputs` of each ref, in order, decoded ahead by DataLoader workers (eval-recon, export-tokens)."""
    ds = FrameDataset(root, split=None, cameras=cameras, image_hw=image_hw, with_depth=with_depth,
                      motion_compensation=motion_compensation, max_pixels=max_pixels, extra_hw=extra_hw,
                      refs=refs)
    return FrameLoader(ds, workers=workers, device=device)
