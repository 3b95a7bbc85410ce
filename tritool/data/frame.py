"""The records every source adapter yields, already in tritool conventions (SPEC §1).

Nothing downstream of `tritool.data.sources` knows which dataset a frame came from.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Distortion models we keep (coefficients as the source gives them, OpenCV order; "ftheta": NVIDIA's
# f-theta, the forward then the backward polynomial, FTHETA_COEFFS each, geometry/camera.py).
DISTORTION_MODELS = ("none", "plumb_bob", "equidistant", "ftheta")


@dataclass
class CameraImage:
    """One camera's image at one frame.

    image_bytes: encoded exactly as in the source (JPEG/PNG passed through, never re-encoded);
        for raw sources `image_format` is e.g. "raw:rgb8" and the bytes are H*W*3 uint8.
    K: (3, 3) for the stored image size, the pinhole the data path undistorts to; for "plumb_bob" and
        "equidistant" also the camera's own K. For "ftheta" (distortion = fw_poly_0..4, bw_poly_0..4, in
        stored pixels) K's principal point is the f-theta's and its focal lengths those of the pinhole
        chosen at ingest (`geometry.camera.ftheta_pinhole_K`). T_ego_cam: (4, 4) camera(OpenCV) -> ego.
    T_world_ego: (4, 4) ego pose at this image's own timestamp, or None when the source lacks it.
    depth_bytes: optional 16-bit PNG of camera-z depth, `depth_scale` metres per unit (0 = no return).
    """

    name: str
    timestamp_ns: int
    image_bytes: bytes
    image_format: str
    width: int
    height: int
    K: np.ndarray
    T_ego_cam: np.ndarray
    distortion_model: str = "none"
    distortion: np.ndarray = field(default_factory=lambda: np.zeros(0))
    T_world_ego: np.ndarray | None = None
    depth_bytes: bytes | None = None
    depth_scale: float = 0.0
    extra_json: str = "{}"  # source metadata we keep but do not interpret (e.g. rolling shutter)
    source_ref: str = ""  # file this image came from, for error messages (not stored in shards)


@dataclass
class Frame:
    """One multi-camera frame: the cameras in the rig's stable order."""

    scene: str
    frame_index: int
    timestamp_ns: int
    T_world_ego: np.ndarray
    cameras: list[CameraImage]
    source_ref: str = ""  # file/row this frame came from, for error messages

    def camera(self, name: str) -> CameraImage:
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(name)
