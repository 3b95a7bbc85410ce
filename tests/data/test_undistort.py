"""Undistortion through cached remap tables equals OpenCV's own undistort; depth labels go through the same
undistortion (nearest neighbour) so they stay registered with their image."""

import cv2
import numpy as np
import pytest

from tritool.data.dataset import UNDISTORT_CACHE_SIZE, _maps, load_view, undistort_maps
from tritool.data.frame import CameraImage
from tritool.data.images import decode_rgb, encode_png
from tritool.data.sources import open_source
from tritool.geometry.camera import make_K, resize_intrinsics


def _psnr(a, b, keep=None) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if keep is not None:
        a, b = a[keep], b[keep]
    return float(10 * np.log10(1.0 / np.mean((a - b) ** 2)))


def _rgb(t) -> np.ndarray:
    return t.permute(1, 2, 0).numpy()


@pytest.fixture(scope="module")
def waymo_front(shared_data) -> CameraImage:
    src = open_source(shared_data / "waymo-v1-one-frame", "waymo-v1")
    frame = next(f for f in src.frames(src.units()[0]))
    cam = frame.camera("FRONT")
    assert (cam.width, cam.height, cam.distortion_model) == (1920, 1280, "plumb_bob") and np.any(cam.distortion != 0)
    return cam


def test_cached_undistortion_equals_cv2_undistort_on_the_real_waymo_frame(waymo_front):
    """At the stored size the tables are the ones cv2.undistort builds (CV_16SC2): bit-identical output."""
    cam = waymo_front
    full = decode_rgb(cam.image_bytes, "jpeg")
    ref_full = cv2.undistort(full, cam.K, cam.distortion)
    img, K, _ = load_view(cam, None)
    np.testing.assert_array_equal((_rgb(img) * 255).round().astype(np.uint8), ref_full)
    np.testing.assert_allclose(K.numpy(), cam.K, rtol=1e-6)


@pytest.mark.parametrize("hw,floor_db", [((320, 512), 37), ((64, 96), 39)])
def test_undistortion_at_a_smaller_size_is_within_interpolation_error(waymo_front, hw, floor_db):
    """320x512: one bilinear remap from the 1/2 decode (39.6 dB); 64x96: the 1/8 decode is 2.5x the size, so
    undistorted at 240x160 and INTER_AREA (41.4 dB); against a full-size cv2.undistort + INTER_AREA, far
    closer than not undistorting at all."""
    cam = waymo_front
    full = decode_rgb(cam.image_bytes, "jpeg")
    ref = cv2.resize(cv2.undistort(full, cam.K, cam.distortion), (hw[1], hw[0]), interpolation=cv2.INTER_AREA) / 255.0
    img, K, _ = load_view(cam, hw)
    keep = np.zeros(hw, bool)
    keep[3:-3, 3:-3] = True  # the black fill outside the source image meets the edge slightly differently
    raw = cv2.resize(full, (hw[1], hw[0]), interpolation=cv2.INTER_AREA) / 255.0
    assert _psnr(_rgb(img), ref, keep) > floor_db
    assert _psnr(_rgb(img), ref, keep) > _psnr(raw, ref, keep) + 0.5  # what "not undistorted" looks like
    np.testing.assert_allclose(K.numpy(), resize_intrinsics(cam.K, (1280, 1920), hw), rtol=1e-6)


def _camera(img, model, D, K, depth=None) -> CameraImage:
    h, w = img.shape[:2]
    return CameraImage(name="C", timestamp_ns=0, image_bytes=encode_png(img), image_format="png", width=w, height=h,
                       K=K, T_ego_cam=np.eye(4), distortion_model=model, distortion=np.asarray(D, np.float64),
                       depth_bytes=None if depth is None else encode_png(depth), depth_scale=0.01)


def test_fisheye_tables_equal_cv2_fisheye_undistort_image():
    rng = np.random.default_rng(1)
    img = cv2.resize(rng.integers(0, 256, (12, 16, 3), dtype=np.uint8), (64, 48), interpolation=cv2.INTER_CUBIC)
    K = make_K(30.0, 31.0, 31.5, 23.5)
    D = [0.1, -0.05, 0.01, 0.002]
    out, _, _ = load_view(_camera(img, "equidistant", D, K), None)
    ref = cv2.fisheye.undistortImage(img, K, np.array(D), Knew=K)
    np.testing.assert_array_equal((_rgb(out) * 255).round().astype(np.uint8), ref)
    assert not np.array_equal(ref, img)


def test_tables_are_computed_once_per_calibration_and_size_and_bounded():
    K = make_K(30.0, 30.0, 15.5, 11.5)
    a = undistort_maps("plumb_bob", (-0.2, 0.05, 0.0, 0.0, 0.0), K, K, (24, 32))
    b = undistort_maps("plumb_bob", (-0.2, 0.05, 0.0, 0.0, 0.0), K.copy(), K.copy(), (24, 32))
    assert a[0] is b[0] and a[1] is b[1] and a[0].shape == (24, 32, 2) and a[0].dtype == np.int16
    assert undistort_maps("plumb_bob", (-0.21, 0.05, 0.0, 0.0, 0.0), K, K, (24, 32))[0] is not a[0]
    for i in range(UNDISTORT_CACHE_SIZE + 8):
        undistort_maps("plumb_bob", (-0.2, 0.05, 0.0, 0.0, 0.0), K, K, (8, 8 + i))
    assert _maps.cache_info().maxsize == UNDISTORT_CACHE_SIZE and _maps.cache_info().currsize <= UNDISTORT_CACHE_SIZE


@pytest.mark.parametrize("hw", [None, (24, 32)])
def test_depth_is_undistorted_with_its_image(hw):
    """A bright dot and a depth return at the same distorted pixel (56, 40) of a strongly distorted camera
    (k1 = -0.25 moves it ~4 px): after undistortion both sit where cv2.undistortPoints puts that pixel in the
    output pinhole, within a pixel; the depth value is kept (nearest neighbour, no blend with the 0 around)."""
    H, W = 48, 64
    K = make_K(40.0, 40.0, 31.5, 23.5)
    D = np.array([-0.25, 0.0, 0.0, 0.0, 0.0])
    img = np.zeros((H, W, 3), np.uint8)
    img[40, 56] = 255
    depth = np.zeros((H, W), np.uint16)
    depth[40, 56] = 500  # 5 m
    cam = _camera(img, "plumb_bob", D, K, depth)
    out_hw = (H, W) if hw is None else hw
    K_t = resize_intrinsics(K, (H, W), out_hw)
    expect = cv2.undistortPoints(np.array([[[56.0, 40.0]]]), K, D, P=K_t)[0, 0]
    u_old, v_old = (np.array([56.0, 40.0]) + 0.5) * (out_hw[1] / W, out_hw[0] / H) - 0.5  # not undistorted
    assert np.hypot(expect[0] - u_old, expect[1] - v_old) > (3 if hw is None else 1.5)
    rgb, K_out, d = load_view(cam, hw, with_depth=True)
    np.testing.assert_allclose(K_out.numpy(), K_t, rtol=1e-6)
    g = rgb.numpy().sum(0)
    vs, us = np.nonzero(g > 0.05 * g.max())
    wgt = g[vs, us]
    assert np.hypot((us * wgt).sum() / wgt.sum() - expect[0], (vs * wgt).sum() / wgt.sum() - expect[1]) < 1.0
    d = d.numpy()
    assert d.shape == out_hw
    vs, us = np.nonzero(d)
    assert len(us) >= 1 and set(np.round(d[vs, us], 4)) == {5.0}
    assert np.hypot(us.mean() - expect[0], vs.mean() - expect[1]) < 1.0


def test_depth_resize_picks_the_pixel_under_each_output_centre():
    """No distortion, 48x63 -> 16x21 (1/3): output pixel j covers stored [3j, 3j + 3), its centre is stored
    pixel 3j + 1 (OpenCV's INTER_NEAREST would take 3j and miss the return)."""
    img = np.zeros((48, 63, 3), np.uint8)
    depth = np.zeros((48, 63), np.uint16)
    depth[31, 43] = 1234  # 31 = 3*10 + 1, 43 = 3*14 + 1
    cam = _camera(img, "none", [], make_K(40.0, 40.0, 31.0, 23.5), depth)
    _, _, d = load_view(cam, (16, 21), with_depth=True)
    expect = np.zeros((16, 21), np.float32)
    expect[10, 14] = np.float32(1234) * np.float32(0.01)
    np.testing.assert_array_equal(d.numpy(), expect)


# ------------------------------------------------------------------------------------------ f-theta

# A 120° lens at 96x54: the research notes' 1920x1080 polynomial scaled by 1/20 (r(58°) = 48 px).
FT_FW = [0.0, 50.0, -0.75, -2.25, 0.2]
FT_HW = (54, 96)
FT_C = (47.25, 26.75)  # off-centre on purpose


def _ftheta_camera(img, depth=None, fmt="png") -> CameraImage:
    from tritool.data.images import encode_jpeg
    from tritool.geometry.camera import ftheta_fit_backward, ftheta_pinhole_K

    h, w = img.shape[:2]
    K = ftheta_pinhole_K(*FT_C, FT_FW, w, h)
    D = np.concatenate([FT_FW, ftheta_fit_backward(FT_FW, np.radians(80))])
    data = encode_png(img) if fmt == "png" else encode_jpeg(img, 98)
    return CameraImage(name="C", timestamp_ns=0, image_bytes=data, image_format=fmt, width=w, height=h, K=K,
                       T_ego_cam=np.eye(4), distortion_model="ftheta", distortion=D,
                       depth_bytes=None if depth is None else encode_png(depth), depth_scale=0.01)


def _pattern(x, y):
    """A smooth colour of the ray direction (x/z, y/z): what a pinhole sees of it is known everywhere."""
    return np.stack([0.5 + 0.4 * np.sin(2.0 * x + 0.3) * np.cos(3.0 * y), 0.5 + 0.4 * np.cos(1.5 * x - 2.5 * y),
                     0.5 + 0.4 * np.sin(2.5 * y + 1.0)], -1)


def _ftheta_render(hw):
    """The f-theta image of _pattern: each stored pixel's ray through the exact inverse of the forward
    polynomial (not the backward fit), so only the remap's interpolation stands between it and the pinhole."""
    from tritool.geometry.camera import ftheta_angle_at_radius, pixel_grid

    uv = pixel_grid(*hw)
    du, dv = uv[..., 0] - FT_C[0] * hw[1] / 96, uv[..., 1] - FT_C[1] * hw[0] / 54
    r = np.hypot(du, dv)
    theta = ftheta_angle_at_radius(np.asarray(FT_FW) * hw[1] / 96, r)
    t = np.tan(theta) / np.maximum(r, 1e-12)
    return (np.clip(_pattern(du * t, dv * t), 0, 1) * 255).round().astype(np.uint8)


@pytest.mark.parametrize("hw", [None, (27, 48)])
def test_ftheta_image_undistorts_to_what_its_pinhole_sees(hw):
    """The f-theta image of a smooth pattern of ray directions, through load_view, equals the pattern seen by
    the pinhole K it returns: 42 dB at the stored size, 50 dB at half (8-bit values, one bilinear lookup);
    the image merely resized is 21 dB off."""
    from tritool.geometry.camera import pixel_grid

    img = _ftheta_render(FT_HW)
    cam = _ftheta_camera(img)
    out, K, _ = load_view(cam, hw)
    out_hw = FT_HW if hw is None else hw
    K = K.numpy().astype(np.float64)
    np.testing.assert_allclose(K, resize_intrinsics(cam.K, FT_HW, out_hw), rtol=1e-6)
    uv = pixel_grid(*out_hw)
    expect = _pattern((uv[..., 0] - K[0, 2]) / K[0, 0], (uv[..., 1] - K[1, 2]) / K[1, 1])
    got = _rgb(out)
    assert got.min(axis=-1).min() > 0.05  # no black: every pinhole pixel lies inside the stored image
    assert _psnr(got, expect) > 40
    raw = cv2.resize(img, (out_hw[1], out_hw[0]), interpolation=cv2.INTER_AREA) / 255.0
    assert _psnr(raw, expect) < 25


def test_ftheta_reduced_jpeg_decode_and_size_compose():
    """1/4 JPEG decode of a 384x216 f-theta image, remapped to 54x96: the tables map from the decoded image's
    pixels (the stored K rescaled), so the result matches the pinhole's view as well as the stored-size path."""
    from tritool.geometry.camera import ftheta_fit_backward, ftheta_pinhole_K, pixel_grid

    big_hw = (216, 384)
    img = _ftheta_render(big_hw)
    cam = _ftheta_camera(img, fmt="jpeg")
    fw = np.asarray(FT_FW) * 4
    cam.K = ftheta_pinhole_K(FT_C[0] * 4, FT_C[1] * 4, fw, 384, 216)
    cam.distortion = np.concatenate([fw, ftheta_fit_backward(fw, np.radians(80))])
    out, K, _ = load_view(cam, (54, 96))
    K = K.numpy().astype(np.float64)
    uv = pixel_grid(54, 96)
    expect = _pattern((uv[..., 0] - K[0, 2]) / K[0, 0], (uv[..., 1] - K[1, 2]) / K[1, 1])
    assert _psnr(_rgb(out), expect) > 33


def test_ftheta_depth_is_undistorted_with_its_image():
    """A bright dot and a depth return at one stored pixel 40 px off-axis: after undistortion both sit where the
    pinhole sees that pixel's ray (the exact inverse of the forward polynomial), within a pixel."""
    from tritool.geometry.camera import ftheta_angle_at_radius

    img = np.zeros(FT_HW + (3,), np.uint8)
    depth = np.zeros(FT_HW, np.uint16)
    u0, v0 = 86, 44
    img[v0, u0] = 255
    depth[v0, u0] = 700
    cam = _ftheta_camera(img, depth)
    du, dv = u0 - FT_C[0], v0 - FT_C[1]
    r = np.hypot(du, dv)
    t = np.tan(ftheta_angle_at_radius(FT_FW, r)) / r
    expect = cam.K[:2, 2] + np.diag(cam.K)[:2] * (du * t, dv * t)
    assert np.hypot(*(expect - (u0, v0))) > 5  # far from where it was
    rgb, _, d = load_view(cam, None, with_depth=True)
    g = rgb.numpy().sum(0)
    vs, us = np.nonzero(g > 0.05 * g.max())
    wgt = g[vs, us]
    assert np.hypot((us * wgt).sum() / wgt.sum() - expect[0], (vs * wgt).sum() / wgt.sum() - expect[1]) < 1.0
    d = d.numpy()
    vs, us = np.nonzero(d)
    assert len(us) >= 1 and set(np.round(d[vs, us], 4)) == {7.0}
    assert np.hypot(us.mean() - expect[0], vs.mean() - expect[1]) < 1.0
