"""Small hand-built frames for the adapter/writer tests (known K, poses, timestamps, image bytes)."""

from __future__ import annotations

import numpy as np

from tritool.data.frame import CameraImage, Frame
from tritool.data.images import encode_jpeg
from tritool.geometry.camera import R_WAYMOCAM_CVCAM, make_K
from tritool.geometry.se3 import make_T

T0_NS = 1_700_000_000_000_000_000  # a multiple of 1 us (Waymo stores microseconds)
FRAME_DT_NS = 100_000_000
CAMS = {  # name -> (yaw of the optical axis in the ego frame, time offset of its image)
    "FRONT": (0.0, 0),
    "FRONT_LEFT": (np.pi / 4, 4_000_000),
    "SIDE_LEFT": (np.pi / 2, 8_000_000),
}


def Rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def T_ego_cam(yaw: float, t=(1.5, 0.1, 1.6)) -> np.ndarray:
    """An OpenCV camera looking along ego azimuth `yaw` (z_cv = ego x rotated by yaw), mounted at t."""
    return make_T(Rz(yaw) @ R_WAYMOCAM_CVCAM, t)


def T_world_ego_at(t_ns: int) -> np.ndarray:
    s = (t_ns - T0_NS) / 1e9
    return make_T(Rz(0.1 + 0.3 * s), [100.0 + 5.0 * s, -20.0 + 0.5 * s, 0.2])


def solid_jpeg(rgb, w=32, h=24) -> bytes:
    return encode_jpeg(np.full((h, w, 3), rgb, np.uint8), quality=90)


def make_frames(n: int = 4, scene: str = "scene-a", cams=CAMS, raw: bool = False, w: int = 32, h: int = 24,
                distortion: bool = True) -> list[Frame]:
    frames = []
    for i in range(n):
        ts = T0_NS + i * FRAME_DT_NS
        cameras = []
        for j, (name, (yaw, dt)) in enumerate(cams.items()):
            colour = (40 * j + 20, 200 - 30 * i, 90)
            if raw:
                img = np.zeros((h, w, 3), np.uint8)
                img[...] = colour
                img[0, 0] = (255, 0, 0)  # asymmetric, so a channel swap is visible
                data, fmt = img.tobytes(), "raw:rgb8"
            else:
                data, fmt = solid_jpeg(colour, w, h), "jpeg"
            cameras.append(CameraImage(
                name=name, timestamp_ns=ts + dt, image_bytes=data, image_format=fmt, width=w, height=h,
                K=make_K(20.0 + j, 21.0 + j, (w - 1) / 2 + 0.25, (h - 1) / 2 - 0.5),
                T_ego_cam=T_ego_cam(yaw, (1.5, 0.1 * j, 1.6)),
                distortion_model="plumb_bob" if distortion else "none",
                distortion=np.array([0.01 * (j + 1), -0.002, 0.0005, -0.0001, 0.0003]) if distortion else np.zeros(0),
                T_world_ego=T_world_ego_at(ts + dt),
            ))
        frames.append(Frame(scene=scene, frame_index=i, timestamp_ns=ts, T_world_ego=T_world_ego_at(ts),
                            cameras=cameras))
    return frames


def assert_same_frames(got: list[Frame], want: list[Frame], atol: float = 1e-9, check_distortion: bool = True):
    assert len(got) == len(want), (len(got), len(want))
    for g, w in zip(got, want):
        assert g.timestamp_ns == w.timestamp_ns
        np.testing.assert_allclose(g.T_world_ego, w.T_world_ego, atol=atol)
        assert [c.name for c in g.cameras] == [c.name for c in w.cameras]
        for gc, wc in zip(g.cameras, w.cameras):
            assert gc.timestamp_ns == wc.timestamp_ns, gc.name
            assert gc.image_bytes == wc.image_bytes, gc.name
            assert gc.image_format == wc.image_format
            assert (gc.width, gc.height) == (wc.width, wc.height)
            np.testing.assert_allclose(gc.K, wc.K, atol=atol)
            np.testing.assert_allclose(gc.T_ego_cam, wc.T_ego_cam, atol=atol)
            np.testing.assert_allclose(gc.T_world_ego, wc.T_world_ego, atol=atol)
            if check_distortion:
                assert gc.distortion_model == wc.distortion_model
                np.testing.assert_allclose(gc.distortion, wc.distortion, atol=atol)
