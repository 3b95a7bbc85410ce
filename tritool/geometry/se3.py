"""SE(3) transforms and quaternions (numpy, float64).

Every quaternion argument names its order: `q_wxyz` (nuScenes, Hamilton, scalar first) or
`q_xyzw` (ROS, Foxglove, scipy). Transforms are 4x4 homogeneous matrices; `T_a_b @ p_b = p_a`.
"""

from __future__ import annotations

import math

import numpy as np


def _floats(v, n: int) -> list[float]:
    """n values of a list, tuple or array as Python floats (lists and tuples without a trip through numpy)."""
    out = list(map(float, v)) if isinstance(v, (list, tuple)) else np.asarray(v, dtype=np.float64).reshape(-1).tolist()
    if len(out) != n:
        raise ValueError(f"expected {n} values, got {len(out)}")
    return out


def _rotation_rows(q_wxyz) -> tuple[tuple[float, float, float], ...]:
    """The rows of the rotation of a quaternion (w, x, y, z), normalised here, as Python floats: numpy
    scalar arithmetic would cost ~4x more in the one-quaternion-at-a-time calls of log adapters."""
    w, x, y, z = _floats(q_wxyz, 4)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not math.isfinite(n) or n < 1e-12:
        raise ValueError(f"quaternion {[w, x, y, z]} is not a finite non-zero quaternion")
    w, x, y, z = w / n, x / n, y / n, z / n
    return (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def quat_wxyz_to_R(q_wxyz) -> np.ndarray:
    """Unit quaternion (w, x, y, z), normalised here, -> rotation matrix (3, 3); a batch (..., 4) gives
    (..., 3, 3)."""
    q = np.asarray(q_wxyz, dtype=np.float64) if not isinstance(q_wxyz, (list, tuple)) else None
    if q is None or q.ndim == 1:
        return np.array(_rotation_rows(q_wxyz))
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if not (np.isfinite(n).all() and (n >= 1e-12).all()):
        raise ValueError("quaternions must be finite and non-zero")
    w, x, y, z = np.moveaxis(q / n, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def quat_xyzw_to_R(q_xyzw) -> np.ndarray:
    """Unit quaternion (x, y, z, w) -> rotation matrix (3, 3)."""
    x, y, z, w = _floats(q_xyzw, 4)
    return quat_wxyz_to_R((w, x, y, z))


def _R_to_quat_wxyz_one(R: np.ndarray) -> np.ndarray:
    """R_to_quat_wxyz of one (3, 3) matrix with scalar arithmetic (the batch path costs ~10x more for one)."""
    tr = np.trace(R)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def R_to_quat_wxyz(R) -> np.ndarray:
    """Rotation matrix (3, 3) -> unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method: each
    quaternion from the largest of its candidate square roots, so never divided by a small number);
    a batch (..., 3, 3) gives (..., 4)."""
    R = np.asarray(R, dtype=np.float64)
    if R.ndim == 2:
        return _R_to_quat_wxyz_one(R)
    r00, r11, r22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = r00 + r11 + r22
    d21, d02, d10 = R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]
    s01, s02, s12 = R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1]
    with np.errstate(all="ignore"):  # the cases not chosen for a matrix may take roots of negatives
        s = [np.sqrt(tr + 1.0) * 2, np.sqrt(1.0 + r00 - r11 - r22) * 2, np.sqrt(1.0 + r11 - r00 - r22) * 2,
             np.sqrt(1.0 + r22 - r00 - r11) * 2]
        cases = [np.stack([0.25 * s[0], d21 / s[0], d02 / s[0], d10 / s[0]], -1),
                 np.stack([d21 / s[1], 0.25 * s[1], s01 / s[1], s02 / s[1]], -1),
                 np.stack([d02 / s[2], s01 / s[2], 0.25 * s[2], s12 / s[2]], -1),
                 np.stack([d10 / s[3], s02 / s[3], s12 / s[3], 0.25 * s[3]], -1)]
    first = tr > 0
    second = ~first & (r00 > r11) & (r00 > r22)
    third = ~first & ~second & (r11 > r22)
    q = np.select([first[..., None], second[..., None], third[..., None]], cases[:3], cases[3])
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def R_to_quat_xyzw(R) -> np.ndarray:
    w, x, y, z = R_to_quat_wxyz(R)
    return np.array([x, y, z, w])


def make_T(R, t) -> np.ndarray:
    """Rotation (3, 3) and translation (3,) -> T (4, 4)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64)
    T[:3, 3] = np.asarray(t, dtype=np.float64)
    return T


def T_from_quat_wxyz(q_wxyz, t) -> np.ndarray:
    """Quaternion (w, x, y, z) and translation (3,) -> T (4, 4), built in one go (see _rotation_rows)."""
    (r0, r1, r2), (tx, ty, tz) = _rotation_rows(q_wxyz), _floats(t, 3)
    return np.array((*r0, tx, *r1, ty, *r2, tz, 0.0, 0.0, 0.0, 1.0)).reshape(4, 4)


def T_from_quat_xyzw(q_xyzw, t) -> np.ndarray:
    x, y, z, w = _floats(q_xyzw, 4)
    return T_from_quat_wxyz((w, x, y, z), t)


def invert_T(T) -> np.ndarray:
    """Inverse of a rigid transform (..., 4, 4) using R^T, -R^T t (exact for rotations)."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ t[..., None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def transform_points(T_a_b, p_b):
    """Points (..., 3) in frame b -> frame a. Works on numpy arrays and torch tensors."""
    return (p_b[..., None, :] * T_a_b[..., :3, :3]).sum(-1) + T_a_b[..., :3, 3]


_I3 = np.eye(3)


def rotation_error(R):
    """max |R^T R - I| and |det R - 1|: 0 for a proper rotation. R (3, 3) -> float; (..., 3, 3) -> (...)."""
    R = np.asarray(R, dtype=np.float64)
    # np.linalg.det, not a triple product with np.cross: 4 us against 21 us for ingest's ~13 poses a frame
    err = np.maximum(np.abs(np.swapaxes(R, -1, -2) @ R - _I3).max(axis=(-2, -1)), np.abs(np.linalg.det(R) - 1.0))
    return float(err) if err.ndim == 0 else err


def is_rigid(T, tol: float = 1e-5) -> bool:
    T = np.asarray(T, dtype=np.float64)
    return (
        T.shape == (4, 4)
        and bool(np.isfinite(T).all())
        and rotation_error(T[:3, :3]) < tol
        and np.allclose(T[3], [0, 0, 0, 1], atol=tol)
    )


def _quat_slerp_wxyz_one(q0: np.ndarray, q1: np.ndarray, alpha: float) -> np.ndarray:
    """quat_slerp_wxyz of one pair with scalar arithmetic (same formulas as the batch path)."""
    q0 = q0 / np.linalg.norm(q0)
    q1 = q1 / np.linalg.norm(q1)
    if float(np.dot(q0, q1)) < 0:
        q1 = -q1
    theta = 2.0 * float(np.arctan2(np.linalg.norm(q1 - q0), np.linalg.norm(q1 + q0)))
    if theta < 1e-9:
        q = q0 + alpha * (q1 - q0)
        return q / np.linalg.norm(q)
    return (np.sin((1 - alpha) * theta) * q0 + np.sin(alpha * theta) * q1) / np.sin(theta)


def quat_slerp_wxyz(q0, q1, alpha) -> np.ndarray:
    """Spherical interpolation between unit quaternions (w, x, y, z) (..., 4), normalised here, at alpha
    (...) in [0, 1] (0 -> q0, 1 -> q1 or -q1), the short way round -> (..., 4). float64, exact to rounding
    at every angle: the angle between them comes from atan2 (arccos of the dot product loses half the
    digits near 0), and the normalised-lerp shortcut is only taken below 1e-9 rad, where its error is
    below 1e-27 (a cut-off at dot 0.9995 cost up to 9e-7 rad at 0.06 rad apart: a 10 Hz step of a
    turning car)."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    if q0.ndim == 1 and q1.ndim == 1 and np.ndim(alpha) == 0:
        return _quat_slerp_wxyz_one(q0, q1, float(alpha))
    q0 = q0 / np.linalg.norm(q0, axis=-1, keepdims=True)
    q1 = q1 / np.linalg.norm(q1, axis=-1, keepdims=True)
    q1 = np.where((q0 * q1).sum(-1, keepdims=True) < 0, -q1, q1)  # q and -q are one rotation: short way
    a = np.asarray(alpha, dtype=np.float64)[..., None]
    # angle between q0 and q1 on the 4-sphere (half the rotation angle between the two rotations)
    theta = 2.0 * np.arctan2(np.linalg.norm(q1 - q0, axis=-1, keepdims=True),
                             np.linalg.norm(q1 + q0, axis=-1, keepdims=True))
    small = theta < 1e-9
    sin_theta = np.where(small, 1.0, np.sin(theta))
    q = (np.where(small, 1 - a, np.sin((1 - a) * theta) / sin_theta) * q0
         + np.where(small, a, np.sin(a * theta) / sin_theta) * q1)
    return np.where(small, q / np.linalg.norm(q, axis=-1, keepdims=True), q)


def interpolate_T(T0, T1, alpha) -> np.ndarray:
    """Rigid interpolation between poses T0, T1 (..., 4, 4) at alpha (...) -> (..., 4, 4), float64: slerp
    on the rotation (constant angular rate, the short way), linear on the translation; alpha 0 -> T0,
    1 -> T1. Left-invariant: interpolate_T(A @ T0, A @ T1, a) = A @ interpolate_T(T0, T1, a) for any
    rigid A (so the relative motion in the ego frame does not depend on the world frame)."""
    T0, T1 = np.asarray(T0, dtype=np.float64), np.asarray(T1, dtype=np.float64)
    if T0.ndim == 2 and T1.ndim == 2 and np.ndim(alpha) == 0:  # one pose: scalar arithmetic, ~8x faster
        q = _quat_slerp_wxyz_one(_R_to_quat_wxyz_one(T0[:3, :3]), _R_to_quat_wxyz_one(T1[:3, :3]), float(alpha))
        return T_from_quat_wxyz(q, (1 - alpha) * T0[:3, 3] + alpha * T1[:3, 3])
    a = np.asarray(alpha, dtype=np.float64)
    q = quat_slerp_wxyz(R_to_quat_wxyz(T0[..., :3, :3]), R_to_quat_wxyz(T1[..., :3, :3]), a)
    out = np.zeros(np.broadcast_shapes(T0.shape, T1.shape, a.shape + (4, 4)))
    out[..., :3, :3] = quat_wxyz_to_R(q)
    out[..., :3, 3] = (1 - a[..., None]) * T0[..., :3, 3] + a[..., None] * T1[..., :3, 3]
    out[..., 3, 3] = 1.0
    return out


def yaw_of(T) -> float:
    """Heading (rad, about +z) of a frame's x axis, from its rotation."""
    T = np.asarray(T)
    return float(np.arctan2(T[1, 0], T[0, 0]))
