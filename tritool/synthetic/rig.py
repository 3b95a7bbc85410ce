"""The synthetic 7-camera rig: 4 front-facing cameras and 3 rear-facing ones, like the paper's vehicles.

Conventions (SPEC §1): ego frame x forward, y left, z up, metres, origin on the ground under the rear
axle; cameras OpenCV (x right, y down, z forward); `T_ego_cam` maps camera points into the ego frame;
`K` is for the stored image size with pixel centres at integer coordinates, so the ray of pixel (u, v)
goes through K^-1 [u, v, 1].

Every mount is given as a position plus yaw / pitch / roll, composed as
`R_ego_cam = Rz(yaw) @ Ry(pitch) @ R_FORWARD @ Rz(roll)`, where `R_FORWARD` is the OpenCV camera looking
along ego +x (x_cv = -y_ego, y_cv = -z_ego, z_cv = +x_ego), yaw turns the optical axis to the left
(+y), positive pitch tilts it down and roll turns the image about the optical axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tritool.geometry.camera import R_WAYMOCAM_CVCAM, make_K
from tritool.geometry.se3 import make_T

# An OpenCV camera looking along ego +x: its axes in the ego frame (x fwd, y left, z up), which is the same
# matrix as Waymo-camera<-OpenCV-camera because the Waymo camera frame has the ego-frame axes.
R_EGO_CVCAM_FORWARD = R_WAYMOCAM_CVCAM

DEFAULT_IMAGE_HW = (160, 256)  # stored (H, W) of the sample set


def _Rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _Ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


@dataclass(frozen=True)
class CameraSpec:
    """One camera of the rig.

    position: camera centre in the ego frame (m). yaw_deg: optical axis heading about ego +z
    (0 = forward, +90 = left). pitch_deg: positive = looking down. roll_deg: about the optical axis.
    hfov_deg: horizontal field of view for a centred principal point (square pixels, fy = fx).
    principal_offset: principal point shift from the image centre as a fraction of (W, H).
    time_offset_ns: this camera's exposure time relative to the frame time (multiple of 1000 ns).
    """

    name: str
    hfov_deg: float
    position: tuple[float, float, float]
    yaw_deg: float
    pitch_deg: float
    roll_deg: float = 0.0
    principal_offset: tuple[float, float] = (0.0, 0.0)
    time_offset_ns: int = 0
    facing: str = "front"  # "front" or "rear"

    @property
    def R_ego_cam(self) -> np.ndarray:
        return (
            _Rz(np.radians(self.yaw_deg))
            @ _Ry(np.radians(self.pitch_deg))
            @ R_EGO_CVCAM_FORWARD
            @ _Rz(np.radians(self.roll_deg))
        )

    @property
    def T_ego_cam(self) -> np.ndarray:
        return make_T(self.R_ego_cam, self.position)

    def K(self, image_hw: tuple[int, int] = DEFAULT_IMAGE_HW) -> np.ndarray:
        """Intrinsics for a stored image of size (H, W); pixel centres at integers."""
        H, W = int(image_hw[0]), int(image_hw[1])
        fx = (W / 2.0) / np.tan(np.radians(self.hfov_deg) / 2.0)
        cx = (W - 1) / 2.0 + self.principal_offset[0] * W
        cy = (H - 1) / 2.0 + self.principal_offset[1] * H
        return make_K(fx, fx, cx, cy)


# The rig. Time offsets are k * 5 ms in this order; CAM_FRONT_WIDE fires at the frame time itself.
RIG: tuple[CameraSpec, ...] = (
    CameraSpec("CAM_FRONT_WIDE", 120.0, (1.90, 0.00, 1.55), 0.0, 4.0, 0.0, (0.0, 0.0), 0, "front"),
    CameraSpec("CAM_FRONT_TELE", 40.0, (1.95, 0.12, 1.50), 0.0, 1.0, 0.3, (0.01, -0.01), 5_000_000, "front"),
    CameraSpec("CAM_FRONT_LEFT", 100.0, (2.10, 0.85, 1.10), 60.0, 3.0, -0.5, (-0.01, 0.01), 10_000_000, "front"),
    CameraSpec("CAM_FRONT_RIGHT", 100.0, (2.10, -0.85, 1.10), -60.0, 3.0, 0.5, (0.01, 0.01), 15_000_000, "front"),
    CameraSpec("CAM_REAR", 70.0, (-1.00, 0.00, 1.45), 180.0, 5.0, 0.0, (0.0, 0.015), 20_000_000, "rear"),
    CameraSpec("CAM_REAR_LEFT", 100.0, (1.05, 0.98, 1.20), 135.0, 3.0, 0.4, (0.0, 0.0), 25_000_000, "rear"),
    CameraSpec("CAM_REAR_RIGHT", 100.0, (1.05, -0.98, 1.20), -135.0, 3.0, -0.4, (0.0, 0.0), 30_000_000, "rear"),
)

CAMERA_NAMES: tuple[str, ...] = tuple(c.name for c in RIG)
FRONT_CAMERAS: tuple[str, ...] = tuple(c.name for c in RIG if c.facing == "front")
REAR_CAMERAS: tuple[str, ...] = tuple(c.name for c in RIG if c.facing == "rear")


def camera_spec(name: str) -> CameraSpec:
    for c in RIG:
        if c.name == name:
            return c
    raise KeyError(f"no camera {name!r} in the synthetic rig; it has {list(CAMERA_NAMES)}")


def rig_cameras(names=None) -> tuple[CameraSpec, ...]:
    """The rig's cameras in rig order, optionally only `names` (kept in rig order)."""
    if names is None:
        return RIG
    wanted = set(names)
    unknown = wanted - set(CAMERA_NAMES)
    if unknown:
        raise KeyError(f"unknown synthetic camera(s) {sorted(unknown)}; the rig has {list(CAMERA_NAMES)}")
    return tuple(c for c in RIG if c.name in wanted)


def rig_calibration(image_hw: tuple[int, int] = DEFAULT_IMAGE_HW) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """camera name -> (K (3, 3) for image_hw, T_ego_cam (4, 4))."""
    return {c.name: (c.K(image_hw), c.T_ego_cam) for c in RIG}
