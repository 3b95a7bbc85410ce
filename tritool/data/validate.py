"""Checks on frames: the cheap ones run at ingest on every frame, the full ones in `inspect --validate`."""

from __future__ import annotations

import numpy as np

from tritool.data.frame import DISTORTION_MODELS, Frame
from tritool.data.images import check_encoded, decode_rgb
from tritool.errors import TritoolError
from tritool.geometry.se3 import rotation_error


_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])


def _pose_problem(T, what: str) -> str | None:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        return f"{what} has shape {T.shape}, expected (4, 4)"
    if not np.isfinite(T).all():
        return f"{what} has NaN/inf values"
    err = rotation_error(T[:3, :3])
    if err > 1e-4:
        return f"{what} rotation is not orthonormal (error {err:.2g})"
    if np.abs(T[3] - _LAST_ROW).max() > 1e-8:
        return f"{what} last row is {T[3].tolist()}, expected [0, 0, 0, 1]"
    return None


def _poses_fine(poses: list) -> list[bool]:
    """For each pose, True when it certainly passes `_pose_problem` (checked on all of them at once);
    False means "ask `_pose_problem`", which words the problem (or finds none, close to the limit)."""
    mats = []
    for T in poses:
        T = np.asarray(T, dtype=np.float64)
        mats.append(T if T.shape == (4, 4) else np.full((4, 4), np.nan))
    if not mats:
        return []
    A = np.stack(mats)
    R = A[:, :3, :3]
    gram = np.abs(np.einsum("nki,nkj->nij", R, R) - _I3).reshape(len(mats), -1).max(axis=1)
    det = np.einsum("ni,ni->n", R[:, 0], np.cross(R[:, 1], R[:, 2]))
    # rotation_error < 1e-4 with a wide margin for rounding; the last-row test is the same as below.
    ok = (np.isfinite(A).reshape(len(mats), -1).all(axis=1) & (gram < 5e-5) & (np.abs(det - 1.0) < 5e-5)
          & (np.abs(A[:, 3] - _LAST_ROW).max(axis=1) <= 1e-8))
    return ok.tolist()


_I3 = np.eye(3)


def frame_problems(frame: Frame, full_decode: bool = False) -> list[str]:
    """Every problem found in one frame, as short sentences naming the camera."""
    out = []
    poses = [frame.T_world_ego]
    for c in frame.cameras:
        poses.append(c.T_ego_cam)
        if c.T_world_ego is not None:
            poses.append(c.T_world_ego)
    fine = iter(_poses_fine(poses))
    if not next(fine) and (p := _pose_problem(frame.T_world_ego, "T_world_ego")):
        out.append(p)
    if not frame.cameras:
        out.append("frame has no cameras")
    names = [c.name for c in frame.cameras]
    if len(set(names)) != len(names):
        out.append(f"duplicate camera names {names}")
    for c in frame.cameras:
        where = f"camera {c.name}" + (f" ({c.source_ref})" if c.source_ref else "")
        if not next(fine) and (p := _pose_problem(c.T_ego_cam, f"{where} T_ego_cam")):
            out.append(p)
        if c.T_world_ego is not None and not next(fine) and (
                p := _pose_problem(c.T_world_ego, f"{where} T_world_ego")):
            out.append(p)
        K = np.asarray(c.K, dtype=np.float64)
        if K.shape != (3, 3) or not np.isfinite(K).all():
            out.append(f"{where} K is not a finite 3x3 matrix")
        elif K[0, 0] <= 0 or K[1, 1] <= 0:
            out.append(f"{where} focal lengths must be positive (fx={K[0, 0]}, fy={K[1, 1]})")
        if c.width <= 0 or c.height <= 0:
            out.append(f"{where} has size {c.width}x{c.height}")
        if c.distortion_model not in DISTORTION_MODELS:
            out.append(f"{where} unknown distortion model {c.distortion_model!r}")
        if not np.isfinite(np.asarray(c.distortion, dtype=np.float64)).all():
            out.append(f"{where} distortion has NaN/inf")
        try:
            if full_decode:
                img = decode_rgb(c.image_bytes, c.image_format, where, c.width, c.height)
                if img.shape[:2] != (c.height, c.width):
                    out.append(f"{where} decodes to {img.shape[1]}x{img.shape[0]}, calibration says {c.width}x{c.height}")
            else:
                check_encoded(c.image_bytes, c.image_format, where, c.width, c.height)
        except TritoolError as e:
            out.append(e.one_line())
    return out
