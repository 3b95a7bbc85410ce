"""The f-theta camera model (geometry/camera.py): hand-computed cases in float64 and float32 (numpy and
torch), the undistortion pinhole, and a cross-check against NVIDIA's own `FThetaCameraModel` (devkit
`physical-ai-av`, a test dependency) on random rays: ray -> pixel to 1e-3 px, pixel -> ray to 1e-5 rad,
each on its own; the round trip through both (independently fitted) polynomials gets its own, looser bound."""

import math
import os

import numpy as np
import pytest
import torch

from tritool.geometry import camera

# A 120° 1920x1080 lens: r(60°) = 983.9 px (the research notes' realistic numbers), principal point a little
# off-centre so that x and y, left and right, are not interchangeable.
FW = [0.0, 1000.0, -15.0, -45.0, 4.0]
CX, CY = 953.25, 547.75
W, H = 1920, 1080
MAX_FIT = math.radians(80.0)
BW = camera.ftheta_fit_backward(FW, MAX_FIT)


def _angle(a, b):
    """Angle (rad) between rays (..., 3), by atan2 (arccos of the dot loses half the digits near 0)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), (a * b).sum(-1))


def _random_rays(n, rng, theta_lo=1e-4, theta_hi=math.radians(75.0)):
    theta = rng.uniform(theta_lo, theta_hi, n)
    phi = rng.uniform(-math.pi, math.pi, n)
    length = rng.uniform(0.5, 50.0, n)
    return length[:, None] * np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)


def test_forward_hand_computed():
    # Equidistant r = 500 theta: a ray 45° off-axis towards +x lands 500 pi / 4 px right of the principal
    # point; one 30° towards +y (down), 500 pi / 6 px below it; length does not matter.
    fw = [0.0, 500.0, 0.0, 0.0, 0.0]
    uv, ok = camera.ftheta_project(np.array([[3.0, 0.0, 3.0], [0.0, 0.5, math.sqrt(3) / 2]]), 10.0, 20.0, fw)
    np.testing.assert_allclose(uv, [[10.0 + 500 * math.pi / 4, 20.0], [10.0, 20.0 + 500 * math.pi / 6]], atol=1e-9)
    assert ok.tolist() == [True, True]
    # The devkit's own example: fw = [0, 1000, -20, -30, 2], c = (959.5, 539.5), ray (0.1, 0.2, 1):
    # theta = atan(sqrt(0.05)), r = 1000 t - 20 t^2 - 30 t^3 + 2 t^4, (u, v) = c + r (0.1, 0.2) / sqrt(0.05).
    t = math.atan(math.sqrt(0.05))
    r = 1000 * t - 20 * t ** 2 - 30 * t ** 3 + 2 * t ** 4
    expect = [959.5 + r * 0.1 / math.sqrt(0.05), 539.5 + r * 0.2 / math.sqrt(0.05)]
    uv, _ = camera.ftheta_project(np.array([0.1, 0.2, 1.0]), 959.5, 539.5, [0, 1000, -20, -30, 2])
    np.testing.assert_allclose(uv, expect, atol=1e-9)
    np.testing.assert_allclose(uv, [1057.30801919, 735.11603838], atol=1e-7)  # devkit ray2pixel's output


def test_backward_hand_computed():
    # bw = 0.002 r: the pixel 300 px right and 400 px below the principal point is r = 500 px, 1 rad off-axis
    # in the direction (0.6, 0.8).
    ray = camera.ftheta_unproject(np.array([310.0, 420.0]), 10.0, 20.0, [0.0, 0.002, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(ray, [math.sin(1) * 0.6, math.sin(1) * 0.8, math.cos(1)], atol=1e-12)


def test_axis_and_principal_point_are_defined():
    uv, ok = camera.ftheta_project(np.array([[0.0, 0.0, 5.0], [0.0, 0.0, -5.0], [0.0, 0.0, 0.0]]), CX, CY, FW)
    np.testing.assert_array_equal(uv[0], [CX, CY])
    assert ok.tolist() == [True, False, False]  # straight back is 180° off-axis; the camera centre is no ray
    np.testing.assert_array_equal(camera.ftheta_unproject(np.array([CX, CY]), CX, CY, BW), [0.0, 0.0, 1.0])


def test_rays_beyond_the_rising_range_are_invalid():
    # r = 1000 t - 500 t^2 rises up to t = 1 rad, then falls: a ray 1.2 rad off-axis has no unique pixel.
    fw = [0.0, 1000.0, -500.0, 0.0, 0.0]
    assert camera.ftheta_max_angle(fw) == pytest.approx(1.0)
    rays = np.array([[math.sin(a), 0.0, math.cos(a)] for a in (0.9, 1.2)])
    assert camera.ftheta_project(rays, 0.0, 0.0, fw)[1].tolist() == [True, False]
    with pytest.raises(ValueError, match="rise"):
        camera.ftheta_max_angle([0.0, -1.0, 0, 0, 0])


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_precision_near_the_axis_and_across_the_field(dtype):
    """Computed in the input's dtype; float32 stays within 1e-3 px of float64 from 1e-4 rad off-axis to 75°
    (arccos, the devkit's formula, is 0.3 px off in float32 near the axis), and pixel -> ray within 1e-5 rad."""
    rng = np.random.default_rng(0)
    rays = np.concatenate([_random_rays(2000, rng, 1e-4, 1e-2), _random_rays(2000, rng)])
    ref, _ = camera.ftheta_project(rays, CX, CY, FW)
    uv, ok = camera.ftheta_project(rays.astype(dtype), CX, CY, FW)
    assert uv.dtype == dtype and ok.all()
    assert np.abs(uv - ref).max() < (1e-3 if dtype == np.float32 else 1e-9)
    pix = np.stack([rng.uniform(0, W - 1, 4000), rng.uniform(0, H - 1, 4000)], -1)
    ray_ref = camera.ftheta_unproject(pix, CX, CY, BW)
    ray = camera.ftheta_unproject(pix.astype(dtype), CX, CY, BW)
    assert ray.dtype == dtype
    assert _angle(ray, ray_ref).max() < (1e-5 if dtype == np.float32 else 1e-12)
    np.testing.assert_allclose(np.linalg.norm(ray.astype(np.float64), axis=-1), 1.0, atol=1e-6)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_torch_matches_numpy(dtype):
    rng = np.random.default_rng(1)
    rays = _random_rays(500, rng)
    uv, ok = camera.ftheta_project(rays, CX, CY, FW)
    uv_t, ok_t = camera.ftheta_project(torch.tensor(rays, dtype=dtype), CX, CY, FW)
    assert uv_t.dtype == dtype
    np.testing.assert_allclose(uv_t.double().numpy(), uv, atol=1e-3 if dtype == torch.float32 else 1e-9)
    assert ok_t.tolist() == ok.tolist()
    pix = uv[:50]
    ray_t = camera.ftheta_unproject(torch.tensor(pix, dtype=dtype), CX, CY, BW)
    assert _angle(ray_t.double().numpy(), camera.ftheta_unproject(pix, CX, CY, BW)).max() < 1e-5


def test_angle_at_radius_inverts_the_forward_polynomial():
    theta = camera.ftheta_angle_at_radius(FW, np.array([0.0, 1.0, 500.0, 983.0]))
    np.testing.assert_allclose(camera._poly(FW, theta), [0.0, 1.0, 500.0, 983.0], atol=1e-9)
    assert camera.ftheta_angle_at_radius([0.0, 1000.0, -500.0, 0, 0], 600.0) == pytest.approx(1.0)  # past the top


def test_pinhole_hand_computed():
    # Equidistant f = 150 / pi px/rad, 100x60, principal point at the centre (49.5, 29.5): the horizontal edges
    # are 50 px = pi/3 rad (60°) off-axis, the vertical ones 30 px = 0.2 pi rad (36°):
    # fx = 50 / tan(60°), fy = 30 / tan(36°).
    fw = [0.0, 150.0 / math.pi, 0.0, 0.0, 0.0]
    K = camera.ftheta_pinhole_K(49.5, 29.5, fw, 100, 60)
    np.testing.assert_allclose(K, [[50 / math.tan(math.pi / 3), 0, 49.5], [0, 30 / math.tan(0.2 * math.pi), 29.5],
                                   [0, 0, 1]], rtol=1e-12)
    assert camera.fov_deg(K, 100, 60) == pytest.approx((120.0, 72.0))
    # Off-centre: left edge 40.5 px away, right 59.5 px; the larger f of the two sides (the nearer one in
    # angle) keeps both edges inside the image.
    K = camera.ftheta_pinhole_K(40.0, 29.5, fw, 100, 60)
    f_left, f_right = 40.5 / math.tan(40.5 * math.pi / 150), 59.5 / math.tan(59.5 * math.pi / 150)
    assert K[0, 0] == pytest.approx(max(f_left, f_right)) and K[0, 2] == 40.0
    with pytest.raises(ValueError, match="outside"):
        camera.ftheta_pinhole_K(120.0, 29.5, fw, 100, 60)


def test_pinhole_keeps_the_120_degree_image_and_every_pixel_inside_it():
    K = camera.ftheta_pinhole_K(CX, CY, FW, W, H)
    h_fov, _ = camera.fov_deg(K, W, H)
    assert 116.0 < h_fov < 118.0  # the stored image is 116.8° wide along its horizontal axis (r(58.4°) = 960 px)
    # Every pinhole pixel's ray lands inside the stored image; the edge midpoints on the nearer edge.
    uv = camera.pixel_grid(H, W).reshape(-1, 2)
    rays = np.concatenate([(uv - K[:2, 2]) / np.diag(K)[:2], np.ones((len(uv), 1))], -1)
    src, ok = camera.ftheta_project(rays, CX, CY, FW)
    assert ok.all()
    assert src[:, 0].min() >= -0.5 and src[:, 0].max() <= W - 0.5
    assert src[:, 1].min() >= -0.5 and src[:, 1].max() <= H - 0.5
    # The nearer edge of each axis bounds the pinhole: the left (953.75 px from the principal point against
    # 966.25 on the right) and the bottom (531.75 px against 548.25 at the top) land on the image's edge.
    edge = np.array([[-0.5, CY], [CX, H - 0.5]])
    src, _ = camera.ftheta_project(np.concatenate([(edge - K[:2, 2]) / np.diag(K)[:2], [[1.0], [1.0]]], -1),
                                   CX, CY, FW)
    np.testing.assert_allclose(src, edge, atol=1e-6)


# ------------------------------------------------------------------------------------------ the devkit


@pytest.fixture(scope="module")
def devkit_camera():
    """NVIDIA's FThetaCameraModel built the way its devkit builds it: from one row of the dataset's
    camera_intrinsics table (fw_poly_*, bw_poly_*, cx, cy, width, height)."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # the devkit imports huggingface_hub; nothing is fetched
    import pandas as pd
    from physical_ai_av.utils.camera_models import FThetaCameraModel

    row = {"width": W, "height": H, "cx": CX, "cy": CY}
    row.update({f"fw_poly_{i}": FW[i] for i in range(5)})
    row.update({f"bw_poly_{i}": float(BW[i]) for i in range(5)})
    return FThetaCameraModel.from_camera_row(pd.Series(row))


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_ray_to_pixel_matches_the_devkit(devkit_camera, dtype):
    rng = np.random.default_rng(2)
    rays = _random_rays(5000, rng)
    theirs = devkit_camera.ray2pixel(rays)
    ours, ok = camera.ftheta_project(rays.astype(dtype), CX, CY, FW)
    assert ok.all()
    assert np.abs(ours.astype(np.float64) - theirs).max() < 1e-3


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_pixel_to_ray_matches_the_devkit(devkit_camera, dtype):
    rng = np.random.default_rng(3)
    pix = np.stack([rng.uniform(0, W - 1, 5000), rng.uniform(0, H - 1, 5000)], -1)
    theirs = devkit_camera.pixel2ray(pix)
    ours = camera.ftheta_unproject(pix.astype(dtype), CX, CY, BW)
    assert _angle(ours, theirs).max() < 1e-5


def test_round_trip_through_both_polynomials(devkit_camera):
    """fw and bw are separate fits (bw here: least squares over 0-80°), so ray -> pixel -> ray is exact only
    to the fit: within 1e-3 rad, as the devkit's own round trip; pixel -> ray -> pixel within 0.5 px."""
    rng = np.random.default_rng(4)
    rays = _random_rays(5000, rng)
    back = camera.ftheta_unproject(camera.ftheta_project(rays, CX, CY, FW)[0], CX, CY, BW)
    err = _angle(back, rays)
    theirs = _angle(devkit_camera.pixel2ray(devkit_camera.ray2pixel(rays)), rays)
    assert err.max() < 1e-3 and abs(err.max() - theirs.max()) < 1e-6
    pix = np.stack([rng.uniform(0, W - 1, 5000), rng.uniform(0, H - 1, 5000)], -1)
    again, ok = camera.ftheta_project(camera.ftheta_unproject(pix, CX, CY, BW), CX, CY, FW)
    assert ok.all() and np.abs(again - pix).max() < 0.5
