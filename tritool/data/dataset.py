"""Torch dataset over frame shards: decode (OpenCV), undistort, resize with K rescaled, pick cameras.

Rows are read through the memory-mapped `ShardSet`, so each DataLoader worker streams only the frames it
is asked for. Nothing here knows which dataset the shards came from.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from tritool.data.images import decode_depth, decode_rgb
from tritool.data.shards import ShardSet
from tritool.errors import TritoolError
from tritool.geometry.camera import resize_intrinsics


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
    return names


def parse_hw(text: str) -> tuple[int, int]:
    """'320x512' -> (320, 512), with a clear error for '0x10' or 'abc'."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise TritoolError(f"resolution {text!r} must look like HxW, e.g. 320x512") from None
    if h <= 0 or w <= 0:
        raise TritoolError(f"resolution {text!r}: height and width must be positive")
    return h, w


def decode_view(cam, with_depth: bool = False, where: str = ""):
    """One CameraImage at its stored size, undistorted to the pinhole the model assumes:
    (RGB uint8 (H, W, 3), K (3, 3) float64, depth (H, W) float32 metres or None)."""
    img = decode_rgb(cam.image_bytes, cam.image_format, where, cam.width, cam.height)
    K = np.asarray(cam.K, dtype=np.float64)
    D = np.asarray(cam.distortion, dtype=np.float64)
    if cam.distortion_model == "plumb_bob" and np.any(D != 0):
        img = cv2.undistort(img, K, D)  # same K: the model assumes a pinhole
    elif cam.distortion_model == "equidistant" and np.any(D != 0):
        img = cv2.fisheye.undistortImage(img, K, D[:4], Knew=K)
    depth = decode_depth(cam.depth_bytes, cam.depth_scale, where) if with_depth and cam.depth_bytes else None
    return img, K, depth


def resize_view(img: np.ndarray, K: np.ndarray, depth: np.ndarray | None, image_hw: tuple[int, int] | None):
    """A decoded view resized to image_hw (INTER_AREA down, linear up; depth nearest) with K rescaled ->
    (image (3, H, W) float32 [0, 1], K (3, 3) float32, depth (H, W) or None) as tensors."""
    h0, w0 = img.shape[:2]
    if image_hw is not None and (h0, w0) != tuple(image_hw):
        H, W = image_hw
        interp = cv2.INTER_AREA if H < h0 else cv2.INTER_LINEAR
        img = cv2.resize(img, (W, H), interpolation=interp)
        K = resize_intrinsics(K, (h0, w0), (H, W))
        if depth is not None:
            depth = cv2.resize(depth, (W, H), interpolation=cv2.INTER_NEAREST)
    image = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).float().div_(255.0)
    return image, torch.from_numpy(K).float(), None if depth is None else torch.from_numpy(depth)


def load_view(cam, image_hw: tuple[int, int] | None, with_depth: bool = False, where: str = ""):
    """decode_view + resize_view: (image (3,H,W) float32 [0,1], K (3,3) float32, depth (H,W) or None)."""
    return resize_view(*decode_view(cam, with_depth, where), image_hw)


class FrameDataset(torch.utils.data.Dataset):
    """Frames of one split. Item: images (N,3,H,W) in [0,1], K (N,3,3), T_ego_cam (N,4,4), T_world_ego (4,4),
    optional depth (N,H,W) metres (0 = none), plus scene / frame_index / timestamp_ns / cameras."""

    def __init__(self, root, split: str = "train", cameras=None, image_hw: tuple[int, int] | None = None,
                 with_depth: bool = False, scenes: list[str] | None = None):
        self.shards = ShardSet(root)
        if not self.shards.rig:
            raise TritoolError("shards have no camera calibrations (empty rig in manifest.json)", self.shards.root)
        self.cameras = resolve_cameras(self.shards.camera_names, cameras)
        self.image_hw = image_hw
        self.with_depth = with_depth
        self.split = split
        self.refs = self.shards.refs(split=split, scenes=scenes)
        if not self.refs:
            have = {s["name"]: s["split"] for s in self.shards.manifest["scenes"]}
            raise TritoolError(f"split {split!r} has no frames (scenes and splits: {have})", self.shards.root)

    def __len__(self) -> int:
        return len(self.refs)

    def __getitem__(self, i: int) -> dict:
        ref = self.refs[i]
        frame = self.shards.read_frame(ref)
        by_name = {c.name: c for c in frame.cameras}
        images, Ks, Ts, depths = [], [], [], []
        for name in self.cameras:
            cam = by_name.get(name)
            if cam is None:
                raise TritoolError(f"frame has no camera {name}", frame.source_ref)
            img, K, depth = load_view(cam, self.image_hw, self.with_depth, f"{frame.source_ref} {name}")
            images.append(img)
            Ks.append(K)
            Ts.append(torch.from_numpy(np.asarray(cam.T_ego_cam)).float())
            if self.with_depth:
                depths.append(depth if depth is not None else torch.zeros(img.shape[1:]))
        item = {
            "images": torch.stack(images),
            "K": torch.stack(Ks),
            "T_ego_cam": torch.stack(Ts),
            "T_world_ego": torch.from_numpy(frame.T_world_ego).double(),
            "scene": frame.scene,
            "frame_index": frame.frame_index,
            "timestamp_ns": frame.timestamp_ns,
        }
        if self.with_depth:
            item["depth"] = torch.stack(depths)
        return item
