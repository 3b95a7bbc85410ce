"""A clip's calibration (f-theta intrinsics, rig <- sensor extrinsics) and egomotion, from the dataset's tables.

Facts (sources in the package docstring): `camera_intrinsics.chunk_NNNN.parquet` has one row per (clip_id,
camera_name) with width, height, cx, cy, fw_poly_0..4, bw_poly_0..4 (devkit `FThetaCameraModel.from_camera_row`);
`sensor_extrinsics.chunk_NNNN.parquet` one row per (clip_id, sensor_name) with qx, qy, qz, qw (scalar last:
the devkit's `scipy Rotation.from_quat`) and x, y, z, the sensor's pose in the rig frame (rig <- sensor,
devkit calibration.py); the egomotion member one row per ~10 ms with timestamp (us), qx, qy, qz, qw,
x, y, z: the rig's pose in the clip's anchor frame (anchor <- rig, devkit egomotion.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tritool.errors import TritoolError
from tritool.geometry.camera import FTHETA_COEFFS, ftheta_pinhole_K, ftheta_max_angle
from tritool.geometry.se3 import T_from_quat_xyzw, interpolate_T, quat_wxyz_to_R

INTRINSICS_COLUMNS = ["width", "height", "cx", "cy", *(f"fw_poly_{i}" for i in range(FTHETA_COEFFS)),
                      *(f"bw_poly_{i}" for i in range(FTHETA_COEFFS))]
EXTRINSICS_COLUMNS = ["qx", "qy", "qz", "qw", "x", "y", "z"]
EGOMOTION_COLUMNS = ["timestamp", "qx", "qy", "qz", "qw", "x", "y", "z"]
# ASSUMPTION (not verified on a real clip): the dataset's cx, cy are in NVIDIA's pixel frame, where pixel i
# covers [i, i + 1) and its centre is at i + 0.5 (NCore `pixels_to_image_points` = index + 0.5; the DriveWorks
# rig example's cx 960 / cy 604 for 1920x1208 is the exact centre there). tritool puts pixel i's centre at i.
PIXEL_CENTRE_SHIFT = -0.5


@dataclass
class CameraCalibration:
    """One camera of one clip, in tritool's conventions: K the pinhole the data path undistorts to (principal
    point = the f-theta's, shifted by PIXEL_CENTRE_SHIFT), distortion fw_poly_0..4 + bw_poly_0..4,
    T_rig_cam (4, 4), width x height; the dataset's own cx, cy kept for extra_json."""

    width: int
    height: int
    K: np.ndarray
    distortion: np.ndarray
    T_rig_cam: np.ndarray
    cx: float
    cy: float


def _rows(table, key: str, clip: str, where: str) -> dict[str, dict]:
    """{key value: row} of `clip`'s rows; a name twice is refused."""
    ids = table.column("clip_id").to_pylist()
    names = table.column(key).to_pylist()
    rows = table.to_pylist()
    out: dict[str, dict] = {}
    for i, (c, n) in enumerate(zip(ids, names)):
        if c != clip:
            continue
        if n in out:
            raise TritoolError(f"clip {clip}: {key} {n!r} is listed twice", where)
        out[n] = rows[i]
    return out


def _finite(row: dict, cols: list[str], what: str, where: str) -> list[float]:
    vals = []
    for c in cols:
        v = row.get(c)
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            raise TritoolError(f"{what}: {c} is {v!r}, not a finite number", where)
        vals.append(float(v))
    return vals


def camera_calibrations(intrinsics, extrinsics, clip: str, cameras: list[str], where_in: str,
                        where_ex: str) -> dict[str, CameraCalibration | str]:
    """camera -> its CameraCalibration, or a sentence saying why there is none (missing rows, bad values)."""
    intr = _rows(intrinsics, "camera_name", clip, where_in)
    extr = _rows(extrinsics, "sensor_name", clip, where_ex)
    out: dict[str, CameraCalibration | str] = {}
    for cam in cameras:
        if cam not in intr:
            out[cam] = f"{where_in}: clip {clip} has no intrinsics for {cam}"
            continue
        if cam not in extr:
            out[cam] = f"{where_ex}: clip {clip} has no extrinsics for {cam}"
            continue
        what = f"clip {clip} camera {cam}"
        try:
            v = _finite(intr[cam], INTRINSICS_COLUMNS, what, where_in)
            width, height, cx, cy = v[:4]
            fw, bw = v[4:4 + FTHETA_COEFFS], v[4 + FTHETA_COEFFS:]
            if width != int(width) or height != int(height) or width < 2 or height < 2:
                raise TritoolError(f"{what}: size {width}x{height} is not a positive whole size", where_in)
            try:
                ftheta_max_angle(fw)
                K = ftheta_pinhole_K(cx + PIXEL_CENTRE_SHIFT, cy + PIXEL_CENTRE_SHIFT, fw, int(width), int(height))
            except ValueError as e:
                raise TritoolError(f"{what}: {e}", where_in) from None
            e = _finite(extr[cam], EXTRINSICS_COLUMNS, what, where_ex)
            try:
                T = T_from_quat_xyzw(e[:4], e[4:])
            except ValueError as err:  # a zero quaternion
                raise TritoolError(f"{what}: {err}", where_ex) from None
        except TritoolError as err:
            out[cam] = err.one_line()
            continue
        out[cam] = CameraCalibration(int(width), int(height), K, np.array(fw + bw), T, cx, cy)
    return out


class Egomotion:
    """A clip's rig poses (anchor <- rig) by time: `at(t_us)` interpolates (slerp + linear, geometry/se3.py
    interpolate_T, as the other sources do) between the samples around t, never extrapolates."""

    def __init__(self, table, where: str):
        self.where = where
        ts = np.asarray(table.column("timestamp").to_numpy(zero_copy_only=False))
        if ts.dtype.kind not in "iu" or table.column("timestamp").null_count:
            raise TritoolError("egomotion timestamp must be integer microseconds without gaps", where)
        if len(ts) < 2:
            raise TritoolError(f"egomotion has {len(ts)} rows; need 2 or more", where)
        if np.any(np.diff(ts) <= 0):
            i = int(np.flatnonzero(np.diff(ts) <= 0)[0])
            raise TritoolError(f"egomotion timestamps do not increase at row {i + 1} ({ts[i]} then {ts[i + 1]})",
                               where)
        cols = {c: np.asarray(table.column(c).to_numpy(zero_copy_only=False), dtype=np.float64)
                for c in EGOMOTION_COLUMNS[1:]}
        self.t_us = ts.astype(np.int64)
        q = np.stack([cols["qx"], cols["qy"], cols["qz"], cols["qw"]], -1)
        p = np.stack([cols["x"], cols["y"], cols["z"]], -1)
        norm = np.linalg.norm(q, axis=-1)
        self.bad = ~(np.isfinite(q).all(-1) & np.isfinite(p).all(-1) & (norm > 1e-12))  # NaN, inf, zero quaternion
        self.T = np.tile(np.eye(4), (len(ts), 1, 1))
        good = ~self.bad
        if good.any():
            qn = q[good] / norm[good, None]
            self.T[good, :3, :3] = quat_wxyz_to_R(qn[:, [3, 0, 1, 2]])  # (x, y, z, w) -> (w, x, y, z)
            self.T[good, :3, 3] = p[good]

    def at(self, t_us: int) -> np.ndarray:
        """T_anchor_rig (4, 4) at t_us, or TritoolError naming why there is none (outside the samples, a bad
        sample next to it)."""
        t = int(t_us)
        if not self.t_us[0] <= t <= self.t_us[-1]:
            raise TritoolError(f"no ego pose at t={t} us: egomotion covers {self.t_us[0]}..{self.t_us[-1]} us "
                               "(never extrapolated)", self.where)
        i = int(np.searchsorted(self.t_us, t, side="right")) - 1
        j = min(i + 1, len(self.t_us) - 1)
        exact = self.t_us[i] == t
        for k in ((i,) if exact else (i, j)):
            if self.bad[k]:
                raise TritoolError(f"egomotion row {k} (t={self.t_us[k]} us), next to t={t} us, has NaN/inf values "
                                   "or a zero quaternion", self.where)
        if exact:
            return self.T[i].copy()
        alpha = (t - self.t_us[i]) / (self.t_us[j] - self.t_us[i])
        return interpolate_T(self.T[i], self.T[j], alpha)
