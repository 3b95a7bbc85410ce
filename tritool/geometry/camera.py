"""Cameras in OpenCV convention (x right, y down, z forward; pixel centres at integers): the pinhole the
model sees, and the f-theta model of NVIDIA's cameras (PhysicalAI-AV), which the data path undistorts to a
pinhole (`ftheta_pinhole_K`, `tritool.data.dataset.undistort_maps`).

Functions accept numpy arrays or torch tensors alike (only indexing, broadcasting and matmul), so
ingest validation, the model and the tests share one implementation; they compute in the input's dtype.

f-theta (`ftheta_project`, `ftheta_unproject`), as NVIDIA's devkit defines it (`physical_ai_av` 0.2.3,
`utils/camera_models.py` `FThetaCameraModel.ray2pixel` / `pixel2ray`, identical on NVlabs/physical_ai_av
GitHub HEAD; cross-checked in tests/geometry/test_ftheta.py):

* forward (ray -> pixel): theta = angle between the ray and +z; r = fw(theta) = sum fw_i theta^i (pixels,
  coefficients in increasing degree, 5 of them); (u, v) = (cx, cy) + r * (x, y) / |(x, y)|.
* backward (pixel -> ray): r = |(u, v) - (cx, cy)|; theta = bw(r) = sum bw_i r^i;
  ray = (sin(theta) (u - cx) / r, sin(theta) (v - cy) / r, cos(theta)), unit length.

The two polynomials are independent fits of each other's inverse (the dataset ships both), so
unproject(project(ray)) is exact only to the fit (~1e-4..1e-3 rad). Differences from the devkit, on
purpose: theta = atan2(|(x, y)|, z) instead of arccos(z / |ray|), which loses up to 0.3 px in float32 near
the axis (atan2 keeps 2e-6 px there, notes/i24-research.md a.2); the optical axis maps to (cx, cy) and the
principal point to (0, 0, 1) (the devkit returns NaN: 0 / 0); `ftheta_project` flags rays beyond the
forward polynomial's monotone range (`ftheta_max_angle`) as invalid, where the devkit returns a pixel for
every ray, even behind the camera.

Pixel frame: (cx, cy) and (u, v) are in one frame, whichever the caller uses; tritool's is OpenCV's
(pixel i's centre at i). NVIDIA's camera stack puts pixel i's centre at i + 0.5 (NCore
`pixels_to_image_points`): the PhysicalAI-AV adapter converts its cx, cy, an assumption stated there.
"""

from __future__ import annotations

import functools
import math

import numpy as np

# Waymo's camera frame is x forward, y left, z up. Columns are the OpenCV axes expressed in Waymo
# camera axes: x_cv (right) = -y_w, y_cv (down) = -z_w, z_cv (forward) = +x_w.
R_WAYMOCAM_CVCAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
T_WAYMOCAM_CVCAM = np.eye(4)
T_WAYMOCAM_CVCAM[:3, :3] = R_WAYMOCAM_CVCAM


def make_K(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def scale_intrinsics(K, sx: float, sy: float):
    """K (..., 3, 3) for an image resized by (sx, sy): pixel-centre aware (SPEC §1).

    fx*=sx, fy*=sy, cx=(cx+0.5)*sx-0.5, cy=(cy+0.5)*sy-0.5.
    """
    K2 = K.clone() if hasattr(K, "clone") else np.array(K, dtype=np.float64, copy=True)
    K2[..., 0, 0] = K[..., 0, 0] * sx
    K2[..., 0, 1] = K[..., 0, 1] * sx
    K2[..., 1, 1] = K[..., 1, 1] * sy
    K2[..., 0, 2] = (K[..., 0, 2] + 0.5) * sx - 0.5
    K2[..., 1, 2] = (K[..., 1, 2] + 0.5) * sy - 0.5
    return K2


def resize_intrinsics(K, src_hw: tuple[int, int], dst_hw: tuple[int, int]):
    """K for an image resized from (H, W) = src_hw to dst_hw."""
    return scale_intrinsics(K, dst_hw[1] / src_hw[1], dst_hw[0] / src_hw[0])


def K_pixel_corner_origin(K):
    """K (..., 3, 3) in our pixel convention (pixel centres at integers, SPEC §1) -> the same camera for a
    viewer whose pixel i spans [i, i + 1] (centres at i + 0.5: Rerun, OpenGL textures): cx + 0.5, cy + 0.5.
    Focal lengths and skew are unchanged: only the origin of pixel coordinates moves."""
    K2 = K.clone() if hasattr(K, "clone") else np.array(K, dtype=np.float64, copy=True)
    K2[..., 0, 2] = K[..., 0, 2] + 0.5
    K2[..., 1, 2] = K[..., 1, 2] + 0.5
    return K2


def world_to_camera(T_ego_cam, p_ego):
    """Points (..., 3) in ego frame -> camera frame, with T_ego_cam (..., 4, 4) rigid.

    p_cam = R^T (p_ego - t), written as a row-vector product so numpy and torch both work.
    """
    R = T_ego_cam[..., :3, :3]
    t = T_ego_cam[..., :3, 3]
    return ((p_ego - t)[..., None, :] @ R)[..., 0, :]


def project(K, T_ego_cam, p_ego, eps: float = 1e-6):
    """Project ego-frame points (..., 3) into pixels.

    Returns (uv (..., 2), depth (...,) = z in camera frame, in_front (...,) bool = depth > eps).
    K (..., 3, 3) and T_ego_cam (..., 4, 4) broadcast against the points.
    """
    p_cam = world_to_camera(T_ego_cam, p_ego)
    z = p_cam[..., 2]
    in_front = z > eps
    z_safe = z.clamp(min=eps) if hasattr(z, "clamp") else np.maximum(z, eps)
    x = p_cam[..., 0] / z_safe
    y = p_cam[..., 1] / z_safe
    u = K[..., 0, 0] * x + K[..., 0, 1] * y + K[..., 0, 2]
    v = K[..., 1, 1] * y + K[..., 1, 2]
    uv = _stack([u, v])
    return uv, z, in_front


def in_image(uv, width: int, height: int):
    """True where a pixel coordinate falls inside the image (pixel centres at integers)."""
    return (uv[..., 0] >= -0.5) & (uv[..., 0] <= width - 0.5) & (uv[..., 1] >= -0.5) & (uv[..., 1] <= height - 0.5)


def unproject(K, T_ego_cam, uv, depth):
    """Pixels (..., 2) with camera-frame z depth (...,) -> ego-frame points (..., 3)."""
    fx, fy, cx, cy, s = K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2], K[..., 0, 1]
    y = (uv[..., 1] - cy) / fy
    x = (uv[..., 0] - cx - s * y) / fx
    p_cam = _stack([x * depth, y * depth, depth])
    R = T_ego_cam[..., :3, :3]
    return (p_cam[..., None, :] * R).sum(-1) + T_ego_cam[..., :3, 3]


def pixel_rays(K, T_ego_cam, uv):
    """Rays through pixels (..., 2): origins (..., 3) and unnormalised directions d = R K^-1 [u v 1].

    The direction has unit camera-frame z, so t along the ray equals camera depth.
    """
    ones = uv[..., 0] * 0 + 1
    p = unproject(K, T_ego_cam, uv, ones)
    origin = T_ego_cam[..., :3, 3] + p * 0
    return origin, p - origin


def pixel_grid(height: int, width: int) -> np.ndarray:
    """(H, W, 2) pixel-centre coordinates (u, v) = (column, row)."""
    v, u = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij")
    return np.stack([u, v], axis=-1)


def fov_deg(K, width: int, height: int) -> tuple[float, float]:
    """Horizontal and vertical field of view (degrees) of a pinhole camera."""
    K = np.asarray(K, dtype=np.float64)
    h = np.degrees(np.arctan((K[0, 2] + 0.5) / K[0, 0]) + np.arctan((width - 0.5 - K[0, 2]) / K[0, 0]))
    v = np.degrees(np.arctan((K[1, 2] + 0.5) / K[1, 1]) + np.arctan((height - 0.5 - K[1, 2]) / K[1, 1]))
    return float(h), float(v)


# ------------------------------------------------------------------------------------------ f-theta

FTHETA_COEFFS = 5  # fw_poly_0..4 and bw_poly_0..4: the devkit's polynomial_degree=4, the dataset's columns


def _xp(a):
    """numpy or torch, whichever `a` belongs to (the pure functions below run on both)."""
    if hasattr(a, "clamp"):
        import torch

        return torch
    return np


def _poly(coeffs, x):
    """sum coeffs[i] * x**i by Horner's rule, in x's dtype (coefficients in increasing degree)."""
    out = x * 0 + float(coeffs[-1])
    for c in reversed(coeffs[:-1]):
        out = out * x + float(c)
    return out


def _coeffs(poly, what: str) -> list[float]:
    c = [float(v) for v in np.asarray(poly, dtype=np.float64).reshape(-1)]
    if not c or not all(np.isfinite(c)):
        raise ValueError(f"{what}: need finite polynomial coefficients, got {c}")
    return c


def ftheta_max_angle(fw_poly, limit: float = math.pi) -> float:
    """The largest angle (rad) up to which the forward polynomial r = fw(theta) rises: the first root of
    dr/dtheta in (0, limit], else `limit`. Beyond it two angles map to one radius, so projecting there is
    meaningless (a real fit rises over the lens's field of view and may turn after it)."""
    return _max_angle(tuple(_coeffs(fw_poly, "fw_poly")), float(limit))


@functools.lru_cache(maxsize=256)  # ingest validates every camera of every frame: one root-finding per lens
def _max_angle(c: tuple, limit: float) -> float:
    d = np.polynomial.Polynomial(c).deriv()
    if d(0.0) <= 0:
        raise ValueError(f"fw_poly {list(c)} does not rise at theta = 0 (need fw_poly_1 > 0)")
    roots = [r.real for r in d.roots() if abs(r.imag) < 1e-12 and 0 < r.real <= limit] if d.degree() > 0 else []
    return float(min(roots)) if roots else float(limit)


def ftheta_project(p_cam, cx: float, cy: float, fw_poly, max_angle: float | None = None):
    """Camera-frame points or rays (..., 3) (any length) -> (uv (..., 2), valid (...,) bool) through the
    f-theta forward polynomial (module docstring). valid: the angle from +z is at most `max_angle` (None:
    `ftheta_max_angle(fw_poly)`) and the point is not the camera centre. The optical axis maps to (cx, cy).
    In the input's dtype: theta comes from atan2, exact in float32 to ~1e-6 px near the axis."""
    xp = _xp(p_cam)
    fw = _coeffs(fw_poly, "fw_poly")
    limit = ftheta_max_angle(fw) if max_angle is None else float(max_angle)
    x, y, z = p_cam[..., 0], p_cam[..., 1], p_cam[..., 2]
    rho = xp.hypot(x, y)
    theta = xp.arctan2(rho, z)
    on_axis = rho == 0
    # r / rho, with rho = 1 where the ray is on the axis (its direction is undefined; scaled by 0 there)
    scale = xp.where(on_axis, x * 0, _poly(fw, theta) / xp.where(on_axis, x * 0 + 1, rho))
    uv = _stack([cx + scale * x, cy + scale * y])
    valid = (theta <= limit) & ((rho > 0) | (z > 0))
    return uv, valid


def ftheta_unproject(uv, cx: float, cy: float, bw_poly):
    """Pixels (..., 2) -> unit camera-frame rays (..., 3) through the f-theta backward polynomial (module
    docstring); the principal point gives (0, 0, 1). In the input's dtype."""
    xp = _xp(uv)
    bw = _coeffs(bw_poly, "bw_poly")
    du, dv = uv[..., 0] - cx, uv[..., 1] - cy
    r = xp.hypot(du, dv)
    theta = _poly(bw, r)
    at_centre = r == 0
    s = xp.where(at_centre, r * 0, xp.sin(theta) / xp.where(at_centre, r * 0 + 1, r))
    return _stack([s * du, s * dv, xp.cos(xp.where(at_centre, r * 0, theta))])


def ftheta_angle_at_radius(fw_poly, radius, max_angle: float | None = None) -> np.ndarray:
    """The angle theta (rad, float64) with fw(theta) = radius (pixels), by bisection on the forward
    polynomial's rising range [0, max_angle] (None: ftheta_max_angle): the exact inverse of
    `ftheta_project`, which the backward polynomial only approximates. Radii beyond fw(max_angle) give
    max_angle."""
    fw = _coeffs(fw_poly, "fw_poly")
    hi_angle = ftheta_max_angle(fw) if max_angle is None else float(max_angle)
    r = np.asarray(radius, dtype=np.float64)
    lo, hi = np.zeros_like(r), np.full_like(r, hi_angle)
    for _ in range(60):  # 2^-60 of the range: below float64 resolution
        mid = 0.5 * (lo + hi)
        below = _poly(fw, mid) < r
        lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
    return 0.5 * (lo + hi)


def ftheta_fit_backward(fw_poly, max_angle: float, samples: int = 2000) -> np.ndarray:
    """Backward polynomial bw (FTHETA_COEFFS coefficients, bw_0 = 0) fitted by least squares to the inverse
    of fw over theta in [0, max_angle]: what a calibration ships beside fw (the two are independent fits),
    for synthetic cameras. Float64."""
    fw = _coeffs(fw_poly, "fw_poly")
    theta = np.linspace(0.0, float(max_angle), samples)
    r = _poly(fw, theta)
    A = np.stack([r ** i for i in range(1, FTHETA_COEFFS)], -1)  # no constant: the axis is at r = 0
    scale = np.abs(A).max(0)  # columns span r^1..r^4 ~ 1e3..1e12: scaled for a well-conditioned solve
    sol = np.linalg.lstsq(A / scale, theta, rcond=None)[0] / scale
    return np.concatenate([[0.0], sol])


# The widest half-angle a pinhole is given: tan(80°) = 5.7, so the pinhole's edge is already ~5x less
# sharp than its centre; a lens with a wider half field of view keeps its image to 80° from the axis.
PINHOLE_MAX_HALF_ANGLE = math.radians(80.0)


def ftheta_pinhole_K(cx: float, cy: float, fw_poly, width: int, height: int) -> np.ndarray:
    """The pinhole K (3, 3) an f-theta camera's (H, W) = (height, width) image is undistorted to: same
    principal point, and fx (fy) such that the pinhole's left and right (top and bottom) image edges see
    the angles at which the f-theta image ends along its horizontal (vertical) axis through the principal
    point: f = max over the two sides of d / tan(theta(d)), with d the distance from the principal point to
    that side's outer pixel edge and theta(d) the angle the forward polynomial maps to it
    (`ftheta_angle_at_radius`).

    So the pinhole keeps the whole field of view along both image axes (a 120° camera stays 120° wide, to
    the side nearer in angle where the principal point is off-centre) and, for a lens whose radius grows
    slower than tan(theta) (barrel distortion: fisheye and wide lenses), every one of its pixels lies inside
    the stored image; the stored image's corners, beyond what a pinhole of that size can hold without black
    corners, are cut. Half-angles are capped at PINHOLE_MAX_HALF_ANGLE. The focal lengths differ for a wide
    lens (fx < fy for a 16:9 fisheye: the centre is sampled less densely across than down), which K
    expresses exactly. The cost of a pinhole for a wide lens: at 60° off-axis one pinhole pixel spans a
    quarter of the angle it spans at the centre, so the centre has fewer pixels per degree than the stored
    image."""
    fw = _coeffs(fw_poly, "fw_poly")
    limit = min(ftheta_max_angle(fw), PINHOLE_MAX_HALF_ANGLE)
    sides = np.array([cx + 0.5, width - 0.5 - cx, cy + 0.5, height - 0.5 - cy], dtype=np.float64)
    if not np.all(sides > 0):
        raise ValueError(f"principal point ({cx}, {cy}) lies outside the {width}x{height} image")
    theta = np.minimum(ftheta_angle_at_radius(fw, sides), limit)
    f = sides / np.tan(theta)
    return make_K(float(max(f[0], f[1])), float(max(f[2], f[3])), float(cx), float(cy))


def _stack(parts):
    if hasattr(parts[0], "clamp"):
        import torch

        return torch.stack(parts, dim=-1)
    return np.stack(parts, axis=-1)
