"""One camera image of an MCAP frame: its image message paired with its calibration -> `CameraImage`.

Compressed images (JPEG/PNG) pass through unchanged, sized by the calibration (or, without one, by the
image header); raw images become `raw:rgb8` (mcap/pixels.py) and must match the calibration's size.

Which pinhole describes the stored image (`pinhole_for`; the choice is recorded in the camera's
`extra_json` as `intrinsics` = "K+D" | "P" | "K" and `intrinsics_rule`):
  * a topic with a part `image_raw*` (image_raw, image_raw/compressed) carries unrectified images: the
    calibration's K and D as given;
  * a topic with a part `image_rect*` (image_rect, image_rect_color, image_rect_raw, .../compressed)
    carries rectified images: K = P[:, :3], no distortion (K + D would undistort them a second time, with
    the unrectified focal length); without a usable P, K with no distortion when D is zero, else the
    camera's frames are refused;
  * any other topic: rectified (P[:, :3], no distortion) when D is zero and P[:, :3] differs from K (a
    calibration republished for rectified images), else K and D as given.
For rectified images a rectification rotation R other than identity (stereo pairs; ROS: pixel =
P[:, :3] @ R @ X_camera) is applied to the extrinsic: T_ego_cam = T_ego_camframe @ [R^T 0; 0 1]
(`rectification_R_applied` in extra_json). A usable P is 3x4 with fx, fy > 0 and rows (.., 0, .., ..)
and (0, 0, 1, ..); P[:, 3] (a stereo baseline) is not used: TF places each camera.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from tritool.data.frame import CameraImage
from tritool.data.images import check_encoded
from tritool.data.sources.mcap.messages import Calibration, ImageMsg
from tritool.data.sources.mcap.pixels import compressed_format, raw_to_rgb8
from tritool.errors import TritoolError


@dataclass(frozen=True)
class Pinhole:
    """The camera model stored for one image topic + calibration."""

    K: np.ndarray  # (3, 3)
    model: str  # distortion model name
    D: np.ndarray  # distortion coefficients
    R: np.ndarray | None  # (3, 3) rectification rotation (rectified camera <- camera frame), when applied
    intrinsics: str  # "K+D" | "P" | "K"
    rule: str  # why, in words

    def extra(self) -> dict:
        d = {"intrinsics": self.intrinsics, "intrinsics_rule": self.rule}
        if self.R is not None:
            d["rectification_R_applied"] = True
        return d


def topic_kind(topic: str) -> str:
    """"rect" | "raw" | "" from the topic's last `image_rect*` / `image_raw*` part (image_rect_raw is rect)."""
    for part in reversed([p.lower() for p in topic.split("/") if p]):
        if part.startswith("image_rect"):
            return "rect"
        if part.startswith("image_raw"):
            return "raw"
    return ""


def _usable_P(P: np.ndarray | None) -> np.ndarray | None:
    """P[:, :3] when P is a pinhole projection (fx, fy > 0, P[1, 0] = 0, last row 0 0 1), else None."""
    if P is None or P[0, 0] <= 0 or P[1, 1] <= 0 or P[1, 0] != 0 or not np.array_equal(P[2, :3], [0.0, 0.0, 1.0]):
        return None
    return P[:, :3].copy()


def _rectification(R: np.ndarray | None) -> np.ndarray | None:
    """R when it is a rotation other than identity; None when absent or identity; ValueError otherwise."""
    if R is None or np.array_equal(R, np.eye(3)):
        return None
    if not (np.allclose(R @ R.T, np.eye(3), atol=1e-6) and abs(np.linalg.det(R) - 1.0) < 1e-6):
        raise ValueError(f"rectification R is not a rotation: {R.reshape(-1).tolist()}")
    return R.copy()


def pinhole_for(topic: str, cal: Calibration) -> Pinhole:
    """The rule in the module docstring. ValueError when a rectified topic has no usable model."""
    kind = topic_kind(topic)
    P3 = _usable_P(cal.P)
    d_zero = not np.any(cal.D)
    none = np.zeros(0)
    if kind == "raw":
        return Pinhole(cal.K, cal.model, cal.D, None, "K+D", "unrectified topic (image_raw*): K and D as given")
    if kind == "rect":
        if P3 is not None:
            return Pinhole(P3, "none", none, _rectification(cal.R), "P",
                           "rectified topic (image_rect*): P[:, :3], no distortion")
        if d_zero:
            return Pinhole(cal.K, "none", none, None, "K",
                           "rectified topic (image_rect*) without a usable P, D zero: K, no distortion")
        raise ValueError("topic carries rectified images (image_rect*) but its calibration has no usable P "
                         f"(P = {None if cal.P is None else cal.P.reshape(-1).tolist()}) and a non-zero D")
    if d_zero and P3 is not None and not np.allclose(P3, cal.K, rtol=1e-9, atol=1e-9):
        return Pinhole(P3, "none", none, _rectification(cal.R), "P",
                       "D is zero and P[:, :3] differs from K (rectified images): P[:, :3], no distortion")
    return Pinhole(cal.K, cal.model, cal.D, None, "K+D", "K and D as given")


def extra_json(topic: str, frame_id: str, pinhole: Pinhole) -> str:
    return json.dumps({"topic": topic, "frame_id": frame_id, **pinhole.extra()}, sort_keys=True)


def camera_image(name: str, img: ImageMsg, cal: Calibration, pinhole: Pinhole, T_ego_cam: np.ndarray,
                 T_world_ego: np.ndarray | None, extra_json: str, source_ref: str) -> CameraImage:
    """CameraImage of camera `name` (TritoolError naming the camera when the image cannot be used).
    T_ego_cam is the camera's, already with any rectification rotation applied."""
    if img.kind == "raw":
        if cal.width and cal.height and (cal.width, cal.height) != (img.width, img.height):
            raise TritoolError(f"camera {name}: raw image is {img.width}x{img.height}, "
                               f"calibration says {cal.width}x{cal.height}")
        try:
            data = raw_to_rgb8(img.data, img.width, img.height, img.encoding, img.step, img.bigendian)
        except ValueError as e:
            raise TritoolError(f"camera {name}: {e}") from None
        fmt, w, h = "raw:rgb8", img.width, img.height
    else:
        data, fmt = img.data, compressed_format(img.fmt, img.data)
        w, h = cal.width, cal.height
        if not (w and h):  # calibration without a size: read it from the image header
            w, h = check_encoded(data, fmt, f"camera {name}")
    return CameraImage(
        name=name,
        timestamp_ns=img.stamp_ns,
        image_bytes=data,
        image_format=fmt,
        width=int(w),
        height=int(h),
        K=pinhole.K.copy(),
        T_ego_cam=T_ego_cam,
        distortion_model=pinhole.model,
        distortion=pinhole.D.copy(),
        T_world_ego=T_world_ego,
        extra_json=extra_json,
        source_ref=source_ref,
    )
