"""DGP JSON records -> tritool values: timestamps, poses, calibrations, point clouds (pure, per record).

Facts (TRI-ML/dgp protos `dgp/proto/{geometry,dataset,sample,image,point_cloud}.proto`, its loader
`dgp/datasets/base_dataset.py`, `dgp/utils/camera.py`; checked on ../shared/data/dgp-scene-3cam, notes in
/work/notes/i24-research.md b.1-b.2):
- JSON is protobuf's JSON mapping (proto3): a field at its default (0, "", false) may be left out, so an
  absent number is 0 and an identity rotation may be written {"qw": 1}.
- Pose{translation{x,y,z}, rotation{qw,qx,qy,qz}}: fields by name (w-first is our order, not the JSON's).
- Calibration extrinsics are vehicle <- sensor; a datum's `pose` is world <- sensor (the loader's pose_WC;
  the sample: T_world_cam == T_world_lidar @ T_vehicle_cam exactly).
- Intrinsics {fx, fy, cx, cy, skew, ...distortion}: K = [[fx, skew, cx], [0, fy, cy], [0, 0, 1]] with pixel
  centres at integers (camera.py scales cx by (cx + 0.5) * s - 0.5, OpenCV's convention).
- DatumId.timestamp is a google.protobuf.Timestamp (RFC 3339 text in JSON); DGP reports it in microseconds,
  and file names carry that integer. DDAD (and the shared scene) wrote 100 ns ticks into it: read as
  written, the scene lies in year 2463 and its 10 Hz samples are 1 s apart.
- Point clouds: `.npz` with one array `data` (N, C), columns named by `point_format` (X, Y, Z, INTENSITY,
  ...), in the sensor's frame.
"""

from __future__ import annotations

import calendar
import io
import math
import re
import zipfile
from datetime import datetime

import numpy as np

from tritool.data.sources.base import BadRecord
from tritool.data.sources.lidar import MAX_POINT_CLOUD_BYTES
from tritool.geometry.camera import make_K
from tritool.geometry.se3 import T_from_quat_wxyz

# Year 2200 in seconds since the epoch: a Timestamp beyond it is not a time a log was recorded.
_IMPLAUSIBLE_S = 7_258_118_400
_RFC3339 = re.compile(r"^(\d{4}-\d{2}-\d{2}T\d{2}:\d{2}:\d{2})(?:\.(\d{1,9}))?Z$")
# Intrinsics fields DGP may carry beyond the pinhole (proto3: absent = 0 / false). Non-zero ones describe a
# distortion this reader does not apply, so such a camera is refused rather than read as a pinhole.
_DISTORTION_FIELDS = ("k1", "k2", "k3", "k4", "k5", "k6", "p1", "p2", "s1", "s2", "s3", "s4", "taux", "tauy",
                      "alpha", "beta", "w", "xi", "fisheye", "equirectangular")


def timestamp_us(text) -> int | None:
    """A JSON Timestamp ("2463-05-15T00:38:58.203752Z") as DGP reports it: integer microseconds since the
    epoch (fractions below 1 us dropped, as protobuf's ToMicroseconds does). None if it is not one."""
    m = _RFC3339.match(text) if isinstance(text, str) else None
    if m is None:
        return None
    try:
        seconds = calendar.timegm(datetime.strptime(m.group(1), "%Y-%m-%dT%H:%M:%S").timetuple())
    except ValueError:
        return None
    return seconds * 1_000_000 + int((m.group(2) or "0").ljust(9, "0")) // 1000


def ticks_are_100ns(first_us: int) -> bool:
    """The "auto" rule: a Timestamp past year 2200 holds 100 ns ticks (DDAD's converter), else real time."""
    return first_us // 1_000_000 > _IMPLAUSIBLE_S


def _number(d: dict, key: str) -> float:
    v = d.get(key, 0)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"{key}={v!r} is not a number")
    return float(v)


def pose_T(pose, where: str) -> np.ndarray | BadRecord:
    """Pose{translation, rotation} -> T (4, 4), or a BadRecord (missing, non-numeric, NaN, zero quaternion)."""
    if not isinstance(pose, dict) or not isinstance(pose.get("rotation"), dict):
        return BadRecord(where, "pose (translation + rotation) missing")
    t, r = pose.get("translation", {}), pose["rotation"]
    try:
        if not isinstance(t, dict):
            raise ValueError("translation is not an object")
        xyz = [_number(t, k) for k in ("x", "y", "z")]
        wxyz = [_number(r, k) for k in ("qw", "qx", "qy", "qz")]
    except ValueError as e:
        return BadRecord(where, f"pose: {e}")
    if not all(map(math.isfinite, xyz + wxyz)):
        return BadRecord(where, f"NaN/inf in pose translation {xyz} or rotation (w, x, y, z) {wxyz}")
    if math.sqrt(sum(q * q for q in wxyz)) < 1e-6:
        return BadRecord(where, f"pose rotation {wxyz} (w, x, y, z) is a zero quaternion, not a rotation")
    return T_from_quat_wxyz(wxyz, xyz)


def camera_K(intrinsics, where: str) -> np.ndarray | BadRecord:
    """CameraIntrinsics -> K (3, 3) with skew, or a BadRecord (non-positive focal length, a distortion)."""
    if not isinstance(intrinsics, dict):
        return BadRecord(where, "intrinsics missing")
    try:
        fx, fy, cx, cy, skew = (_number(intrinsics, k) for k in ("fx", "fy", "cx", "cy", "skew"))
    except ValueError as e:
        return BadRecord(where, f"intrinsics: {e}")
    if not all(map(math.isfinite, (fx, fy, cx, cy, skew))) or fx <= 0 or fy <= 0:
        return BadRecord(where, f"intrinsics fx={fx}, fy={fy}, cx={cx}, cy={cy}, skew={skew}: focal lengths must "
                                "be positive and all finite")
    distorted = {k: intrinsics[k] for k in _DISTORTION_FIELDS if intrinsics.get(k) not in (None, 0, 0.0, False)}
    if distorted:
        return BadRecord(where, f"intrinsics carry a distortion ({distorted}) this reader does not apply; only "
                                "pinhole cameras (with skew) are read")
    K = make_K(fx, fy, cx, cy)
    K[0, 1] = skew
    return K


def calibration_table(calib, where: str) -> dict[str, tuple] | BadRecord:
    """SampleCalibration {names, intrinsics, extrinsics} (parallel lists) -> name -> (intrinsics dict,
    T_vehicle_sensor or BadRecord)."""
    if not isinstance(calib, dict):
        return BadRecord(where, "calibration is not an object")
    names, intr, extr = calib.get("names"), calib.get("intrinsics"), calib.get("extrinsics")
    if not (isinstance(names, list) and isinstance(intr, list) and isinstance(extr, list)
            and len(names) == len(intr) == len(extr) and all(isinstance(n, str) for n in names)):
        return BadRecord(where, "calibration needs lists names, intrinsics and extrinsics of one length")
    if len(set(names)) != len(names):
        return BadRecord(where, f"calibration names a sensor twice: {names}")
    return {n: (i, pose_T(e, f"{where} extrinsics of {n}")) for n, i, e in zip(names, intr, extr)}


def read_points(data: bytes, point_format, where: str) -> np.ndarray | BadRecord:
    """An `.npz` point cloud -> XYZ (N, 3) float64 in the sensor frame (rows with NaN/inf dropped). The npz
    member is bounded before it is read (MAX_POINT_CLOUD_BYTES) and nothing is unpickled."""
    if not (isinstance(point_format, list) and all(isinstance(c, str) for c in point_format)
            and all(c in point_format for c in "XYZ")):
        return BadRecord(where, f"point_format {point_format!r} does not name columns X, Y and Z")
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            info = next((i for i in zf.infolist() if i.filename == "data.npy"), None)
            if info is None:
                return BadRecord(where, f"no array 'data' in the npz (members {zf.namelist()[:5]})")
            if info.file_size > MAX_POINT_CLOUD_BYTES:  # uncompressed: the file itself was bounded when read
                return BadRecord(where, f"point array of {info.file_size} bytes is over the "
                                        f"{MAX_POINT_CLOUD_BYTES} byte limit")
            with zf.open(info) as f:
                arr = np.lib.format.read_array(f, allow_pickle=False)
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, NotImplementedError) as e:
        return BadRecord(where, f"not a readable .npz point cloud ({str(e)[:120]})")
    if arr.ndim != 2 or arr.shape[1] != len(point_format) or arr.dtype.kind not in "fiu":
        return BadRecord(where, f"point array {arr.dtype} {arr.shape} does not match point_format "
                                f"{point_format} ({len(point_format)} numeric columns)")
    xyz = arr[:, [point_format.index(c) for c in "XYZ"]].astype(np.float64)
    return xyz[np.isfinite(xyz).all(axis=1)]
