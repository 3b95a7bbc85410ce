"""Decode at the size you need: libjpeg-turbo DCT-scaled decodes (1/2, 1/4, 1/8) + resize, with K by the
pixel-centre rule, against a full decode + INTER_AREA of the same image; PNGs decode at their stored size."""

import json

import cv2
import numpy as np
import pytest
import torch

from tritool.data.dataset import _resize_extent, load_view, load_views
from tritool.data.frame import CameraImage
from tritool.data.images import decode_rgb, encode_jpeg, encode_png, jpeg_reduction
from tritool.geometry.camera import make_K, project, resize_intrinsics
from tritool.geometry.se3 import make_T

R_FWD = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0.0]])  # OpenCV camera looking along ego +x


def test_reduction_is_the_largest_power_of_two_that_still_covers_every_target():
    assert jpeg_reduction((900, 1600), [(320, 512)]) == 2  # 450x800; 1/4 would be 225 rows < 320
    assert jpeg_reduction((900, 1600), [(64, 96)]) == 8  # 112.5 x 200
    assert jpeg_reduction((900, 1600), [(113, 200)]) == 4  # 900 / 8 = 112.5 < 113: never upsample after it
    assert jpeg_reduction((900, 1600), [(450, 800)]) == 2 and jpeg_reduction((900, 1600), [(451, 800)]) == 1
    assert jpeg_reduction((900, 1600), [(64, 96), (320, 512)]) == 2  # one decode serves every size
    assert jpeg_reduction((1280, 1920), [(320, 512)]) == 2  # 1920 / 4 = 480 < 512
    assert jpeg_reduction((16, 24), [(32, 48)]) == 1  # upsampling


def _smooth(h, w, seed=0):
    rng = np.random.default_rng(seed)
    return cv2.resize(rng.integers(0, 256, (h // 4 + 1, w // 4 + 1, 3), dtype=np.uint8), (w, h),
                      interpolation=cv2.INTER_CUBIC)


def test_reduced_decode_rounds_the_size_up_like_libjpeg():
    data = encode_jpeg(_smooth(37, 53), quality=95)
    assert decode_rgb(data, "jpeg").shape == (37, 53, 3)
    assert decode_rgb(data, "jpeg", reduce=2).shape == (19, 27, 3)
    assert decode_rgb(data, "jpeg", reduce=4).shape == (10, 14, 3)
    assert decode_rgb(data, "jpeg", reduce=8).shape == (5, 7, 3)
    with pytest.raises(ValueError, match="only JPEGs"):
        decode_rgb(encode_png(_smooth(8, 8)), "png", reduce=2)


def test_opencv_fallback_gives_the_same_reduced_size(monkeypatch):
    """Where libjpeg-turbo's TurboJPEG API refuses an image (CMYK, odd subsampling), OpenCV's reduced decode
    takes over with the same size rule."""
    import simplejpeg

    def refuse(*a, **k):
        raise ValueError("unsupported")

    data = encode_jpeg(_smooth(37, 53), quality=95)
    fast = decode_rgb(data, "jpeg", reduce=4)
    monkeypatch.setattr(simplejpeg, "decode_jpeg", refuse)
    slow = decode_rgb(data, "jpeg", reduce=4)
    assert slow.shape == fast.shape == (10, 14, 3)
    assert np.abs(slow.astype(int) - fast).max() <= 8  # two libjpeg builds, same DCT scaling


def _nuscenes_front(shared_data) -> CameraImage:
    root = shared_data / "nuscenes-one-sample"
    rows = json.loads((root / "v1.0-trimmed" / "sample_data.json").read_text())
    cal = {c["token"]: c for c in json.loads((root / "v1.0-trimmed" / "calibrated_sensor.json").read_text())}
    row = next(r for r in rows if "/CAM_FRONT/" in r["filename"])
    K = np.array(cal[row["calibrated_sensor_token"]]["camera_intrinsic"], dtype=np.float64)
    return CameraImage(name="CAM_FRONT", timestamp_ns=0, image_bytes=(root / row["filename"]).read_bytes(),
                       image_format="jpeg", width=row["width"], height=row["height"], K=K,
                       T_ego_cam=make_T(R_FWD, [1.7, 0.0, 1.5]))


def _psnr(a, b) -> float:
    return float(10 * np.log10(1.0 / np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2)))


def _shifts(a, b) -> np.ndarray:
    """Sub-pixel translation between two images, in the top, bottom, left and right halves (a scale error
    shows as different shifts in opposite halves), by phase correlation on even-sized crops."""
    ga, gb = (cv2.cvtColor(np.float32(x), cv2.COLOR_RGB2GRAY).astype(np.float64) for x in (a, b))
    h, w = (ga.shape[0] // 4) * 4, (ga.shape[1] // 4) * 4
    ga, gb = ga[:h, :w], gb[:h, :w]
    halves = [np.s_[: h // 2], np.s_[h // 2:], np.s_[:, : w // 2], np.s_[:, w // 2:]]
    return np.array([cv2.phaseCorrelate(np.ascontiguousarray(ga[s]), np.ascontiguousarray(gb[s]))[0] for s in halves])


@pytest.mark.parametrize("hw,scale", [((320, 512), 2), ((64, 96), 8)])
def test_scaled_decode_matches_full_decode_on_the_real_nuscenes_image(shared_data, hw, scale):
    """1600x900 nuScenes CAM_FRONT: 320x512 decodes at 1/2, 64x96 at 1/8 (900 / 8 = 112.5: libjpeg gives 113
    rows, the last half padding). Against a full decode + INTER_AREA: PSNR > 40 dB, the same K, a 3D point
    projected to the same pixel, and no sub-pixel shift of the content anywhere (a resize of all 113 rows
    to 64 would shift the bottom half by ~0.16 px)."""
    cam = _nuscenes_front(shared_data)
    assert jpeg_reduction((cam.height, cam.width), [hw]) == scale
    img, K, _ = load_view(cam, hw)
    full = cv2.cvtColor(cv2.imdecode(np.frombuffer(cam.image_bytes, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    ref = cv2.resize(full, (hw[1], hw[0]), interpolation=cv2.INTER_AREA).astype(np.float64) / 255
    K_ref = resize_intrinsics(cam.K, (cam.height, cam.width), hw)
    ours = img.permute(1, 2, 0).numpy()
    assert ours.shape == ref.shape
    assert _psnr(ours, ref) > 40
    np.testing.assert_allclose(K.numpy(), K_ref, rtol=1e-6)
    # cx by hand: 1600 -> 512 is sx = 0.32: cx' = (cx + 0.5) * 0.32 - 0.5
    assert float(K[0, 2]) == pytest.approx((cam.K[0, 2] + 0.5) * hw[1] / 1600 - 0.5, abs=1e-4)
    p = np.array([12.0, 3.0, 2.2])  # ego frame, ahead-left of the camera
    uv, _, front = project(K.double().numpy(), cam.T_ego_cam, p)
    uv_ref, _, _ = project(K_ref, cam.T_ego_cam, p)
    assert front and np.abs(uv - uv_ref).max() < 0.5
    assert np.abs(_shifts(ours, ref)).max() < 0.06


def test_one_decode_serves_several_sizes(shared_data):
    """Eval asks for the encoder's size and each render size: one decode at the scale of the largest."""
    cam = _nuscenes_front(shared_data)
    both = load_views(cam, [(64, 96), (320, 512)])
    for (img, K, _), hw in zip(both, [(64, 96), (320, 512)]):
        alone, K_alone, _ = load_view(cam, hw)
        assert img.shape == (3, *hw)
        np.testing.assert_array_equal(K.numpy(), K_alone.numpy())
        if hw == (320, 512):
            assert torch.equal(img, alone)
        else:  # 64x96 from the 1/2 decode here, from the 1/8 one alone
            assert _psnr(img, alone) > 40


def test_png_decodes_at_stored_size_then_inter_area():
    """No DCT scaling for PNG: the view is exactly cv2.resize(INTER_AREA) of the full image, K by the rule."""
    full = _smooth(40, 60, seed=3)
    cam = CameraImage(name="C", timestamp_ns=0, image_bytes=encode_png(full), image_format="png", width=60,
                      height=40, K=make_K(50.0, 50.0, 29.5, 19.5), T_ego_cam=np.eye(4))
    img, K, _ = load_view(cam, (20, 24))
    ref = cv2.resize(full, (24, 20), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal((img.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8), ref)
    # by hand: sx = 24/60 = 0.4, sy = 0.5: fx 20, fy 25, cx (29.5+0.5)*0.4-0.5 = 11.5, cy (19.5+0.5)*0.5-0.5 = 9.5
    np.testing.assert_allclose(K.numpy(), [[20, 0, 11.5], [0, 25, 9.5], [0, 0, 1]], rtol=1e-6)
    same, K0, _ = load_view(cam, None)
    np.testing.assert_array_equal((same.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8), full)
    np.testing.assert_allclose(K0.numpy(), cam.K, rtol=1e-6)


def test_raw_images_keep_their_path():
    full = _smooth(8, 12, seed=5)
    cam = CameraImage(name="C", timestamp_ns=0, image_bytes=full[..., ::-1].tobytes(), image_format="raw:bgr8",
                      width=12, height=8, K=make_K(10.0, 10.0, 5.5, 3.5), T_ego_cam=np.eye(4))
    img, _, _ = load_view(cam, None)
    np.testing.assert_array_equal((img.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8), full)


def test_resize_maps_the_stored_extent_not_the_padded_decode():
    """A 13-pixel-wide image decoded at 1/2 is 7 pixels, the last half padding: [0, 6.5) is the image. To 5
    pixels (1.3x, bilinear) on a ramp whose value is the decoded x coordinate, output pixel j must read
    x = (j + 0.5) * 6.5 / 5 - 0.5 exactly (the pixel-centre rule); resizing all 7 pixels would read
    (j + 0.5) * 7 / 5 - 0.5."""
    ramp = np.tile(np.arange(7, dtype=np.float32), (4, 1))[..., None].repeat(3, axis=2)
    out = _resize_extent(ramp, (2.0, 6.5), (2, 5))
    assert out.shape == (2, 5, 3)
    np.testing.assert_allclose(out[0, :, 0], (np.arange(5) + 0.5) * 6.5 / 5 - 0.5, atol=1e-4)
