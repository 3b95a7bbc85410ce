"""Checks on frames: the cheap ones run at ingest on every frame, the full ones in `inspect --validate`."""

from __future__ import annotations

import math

import numpy as np

from tritool.data.frame import DISTORTION_MODELS, Frame
from tritool.data.images import DEFAULT_MAX_IMAGE_PIXELS, check_encoded, decode_rgb
from tritool.errors import TritoolError
from tritool.geometry.camera import FTHETA_COEFFS, ftheta_max_angle
from tritool.geometry.se3 import rotation_error


_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])


def pose_problems(poses: list, whats: list[str]) -> list[str | None]:
    """Rigid-transform check of each pose (None = fine), all in one vectorised pass: ingest checks ~15 poses
    per frame, and one at a time that cost more than the rest of the frame's checks."""
    out: list[str | None] = [None] * len(poses)
    mats, rows = [], []
    for i, T in enumerate(poses):
        T = np.asarray(T, dtype=np.float64)
        if T.shape != (4, 4):
            out[i] = f"{whats[i]} has shape {T.shape}, expected (4, 4)"
        else:
            mats.append(T)
            rows.append(i)
    if not mats:
        return out
    A = np.stack(mats)
    finite = np.isfinite(A).all(axis=(1, 2))
    err = rotation_error((A if finite.all() else np.where(finite[:, None, None], A, 0.0))[:, :3, :3])
    last = np.abs(A[:, 3] - _LAST_ROW).max(axis=1)
    for j, i in enumerate(rows):
        if not finite[j]:
            out[i] = f"{whats[i]} has NaN/inf values"
        elif err[j] > 1e-4:
            out[i] = f"{whats[i]} rotation is not orthonormal (error {err[j]:.2g})"
        elif last[j] > 1e-8:
            out[i] = f"{whats[i]} last row is {A[j, 3].tolist()}, expected [0, 0, 0, 1]"
    return out


def ftheta_problems(D: list[float]) -> list[str]:
    """An f-theta distortion vector's problems: FTHETA_COEFFS forward then as many backward coefficients,
    a forward polynomial that rises from the axis."""
    if len(D) != 2 * FTHETA_COEFFS:
        return [f"ftheta distortion has {len(D)} coefficients, expected {2 * FTHETA_COEFFS} (fw_poly_0..4, bw_poly_0..4)"]
    try:
        ftheta_max_angle(D[:FTHETA_COEFFS])
    except ValueError as e:
        return [f"ftheta {e}"]
    return []


def frame_problems(frame: Frame, full_decode: bool = False,
                   max_pixels: int | None = DEFAULT_MAX_IMAGE_PIXELS) -> list[str]:
    """Every problem found in one frame, as short sentences naming the camera. Images (and depth PNGs, which
    must be PNGs of the image's size) over `max_pixels` are problems: their headers are cheap to fake and
    their decodes are not."""
    out = []
    wheres = [f"camera {c.name}" + (f" ({c.source_ref})" if c.source_ref else "") for c in frame.cameras]
    checks = [(frame.T_world_ego, "T_world_ego", None)]  # (pose, what, camera index)
    for k, (c, where) in enumerate(zip(frame.cameras, wheres)):
        checks.append((c.T_ego_cam, f"{where} T_ego_cam", k))
        if c.T_world_ego is not None:
            checks.append((c.T_world_ego, f"{where} T_world_ego", k))
    by_camera: dict[int | None, list[str]] = {}
    for (_, _, k), msg in zip(checks, pose_problems([T for T, _, _ in checks], [w for _, w, _ in checks])):
        if msg is not None:
            by_camera.setdefault(k, []).append(msg)
    out.extend(by_camera.get(None, []))
    if not frame.cameras:
        out.append("frame has no cameras")
    names = [c.name for c in frame.cameras]
    if len(set(names)) != len(names):
        out.append(f"duplicate camera names {names}")
    for k, (c, where) in enumerate(zip(frame.cameras, wheres)):
        out.extend(by_camera.get(k, []))
        # Small arrays are checked as Python floats: a numpy reduction costs more than the 9 values.
        K = np.asarray(c.K, dtype=np.float64)
        k = K.reshape(-1).tolist()
        if K.shape != (3, 3) or not all(map(math.isfinite, k)):
            out.append(f"{where} K is not a finite 3x3 matrix")
        elif k[0] <= 0 or k[4] <= 0:
            out.append(f"{where} focal lengths must be positive (fx={k[0]}, fy={k[4]})")
        if c.width <= 0 or c.height <= 0:
            out.append(f"{where} has size {c.width}x{c.height}")
        if c.distortion_model not in DISTORTION_MODELS:
            out.append(f"{where} unknown distortion model {c.distortion_model!r}")
        D = np.asarray(c.distortion, dtype=np.float64).reshape(-1).tolist()
        if not all(map(math.isfinite, D)):
            out.append(f"{where} distortion has NaN/inf")
        elif c.distortion_model == "ftheta":
            out.extend(f"{where} {p}" for p in ftheta_problems(D))
        try:
            if full_decode:
                if not c.image_format.startswith("raw:"):  # the header's size first: never decode a bomb
                    check_encoded(c.image_bytes, c.image_format, where, max_pixels=max_pixels)
                img = decode_rgb(c.image_bytes, c.image_format, where, c.width, c.height)
                if img.shape[:2] != (c.height, c.width):
                    out.append(f"{where} decodes to {img.shape[1]}x{img.shape[0]}, calibration says {c.width}x{c.height}")
            else:
                check_encoded(c.image_bytes, c.image_format, where, c.width, c.height, max_pixels=max_pixels)
        except TritoolError as e:
            out.append(e.one_line())
        if c.depth_bytes is not None:
            try:  # header only: a 20000x20000 depth PNG is a few kB until someone decodes it
                check_encoded(c.depth_bytes, "png", f"{where} depth", c.width, c.height, max_pixels=max_pixels)
            except TritoolError as e:
                out.append(e.one_line())
    return out
