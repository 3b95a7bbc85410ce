"""The floors a reconstruction is scored beside, on the same images (eval-recon and the capacity ladder):

- mean colour: every pixel predicted as the mean colour of that camera over the training scenes
  (`train_mean_colours`);
- previous frame: the same camera's image of the frame just before in time on the same rig
  (`previous_frame_refs`, PREVIOUS_FRAME_RULE; also across a log split into a trained and a held-out scene).
  For a moving rig this is the honest floor of a held-out frame; a log's first frame has none;
- equal budget: each camera image downsampled so that all cameras together keep as many floats as the
  triplane (D_f * (Sx*Sy + Sx*Sz + Sy*Sz), `triplane_floats`), then upsampled back bicubically.

`floor_images` gives every floor's prediction of one image, in the order their rows are written.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from tritool.data.dataset import frame_inputs, load_view, size_key
from tritool.data.frame_shards import ShardSet
from tritool.data.images import DEFAULT_MAX_IMAGE_PIXELS
from tritool.errors import TritoolError

FLOORS = ("mean_colour", "previous_frame", "equal_budget")
PREV_TOLERANCE_INTERVALS = 2.5  # a previous frame at most this many median frame intervals earlier
PREV_MAX_SPEED_MPS = 50.0  # ... and whose ego moved at most this fast (plus 1 m): the same rig, not another log
PREVIOUS_FRAME_RULE = ("the frame before in the same scene; for a scene's first frame, the last frame of the scene "
                       f"that ends latest before it, if at most {PREV_TOLERANCE_INTERVALS} median frame intervals "
                       f"earlier and the ego moved at most {PREV_MAX_SPEED_MPS:g} m/s x the gap + 1 m (a log split "
                       "into scenes); none otherwise")


def triplane_floats(grid_shape, feat_dim: int) -> int:
    """Floats a triplane of this grid and feature width holds: D_f * (Sx*Sy + Sx*Sz + Sy*Sz)."""
    sx, sy, sz = grid_shape
    return feat_dim * (sx * sy + sx * sz + sy * sz)


def equal_budget_is_exact(floats: int, n_cameras: int, hw) -> bool:
    """The budget holds the images exactly (no reference to beat at this size)."""
    return floats >= n_cameras * 3 * hw[0] * hw[1]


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


def floor_images(gt: np.ndarray, camera: str, means: dict, previous: np.ndarray | None, n_cameras: int,
                 floats: int, equal_budget: bool = True) -> dict[str, np.ndarray]:
    """Each floor's prediction of one image gt (H, W, 3) float64 of `camera`, in row order: mean colour, the
    equal budget (unless `equal_budget` is False), the previous frame's image (H, W, 3) when there is one."""
    out = {"mean_colour": np.broadcast_to(np.asarray(means[camera]), gt.shape)}
    if equal_budget:
        out["equal_budget"] = equal_budget_baseline(gt, n_cameras, floats)[0]
    if previous is not None:
        out["previous_frame"] = previous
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
        first, *rest = self.resolutions
        item = frame_inputs(frame, have, first, extra_hw=rest, max_pixels=self.max_pixels)
        views = {size_key(first): item, **{size_key(hw): item["extra"][size_key(hw)] for hw in rest}}
        return {k: dict(zip(have, v["images"])) for k, v in views.items()}
