"""Image payloads of MCAP camera messages: raw pixel buffers -> rgb8, the format of compressed ones.

Raw encodings (ROS `sensor_msgs/Image` / Foxglove `RawImage` names): rgb8, bgr8, rgba8, bgra8, mono8, mono16,
8UC1, 8UC3, 8UC4, 16UC1, rgb16, bgr16, bayer_*8, uyvy/yuv422, yuyv/yuv422_yuy2. Compressed images
(JPEG/PNG) pass through unchanged; their format is sniffed from the bytes, else taken from the message.
"""

from __future__ import annotations

import numpy as np

from tritool.data.images import sniff_format

_RAW_LAYOUT = {  # encoding -> (channels, bytes per channel)
    "rgb8": (3, 1), "bgr8": (3, 1), "8uc3": (3, 1), "rgba8": (4, 1), "bgra8": (4, 1), "8uc4": (4, 1),
    "mono8": (1, 1), "8uc1": (1, 1), "mono16": (1, 2), "16uc1": (1, 2), "rgb16": (3, 2), "bgr16": (3, 2),
    "bayer_rggb8": (1, 1), "bayer_bggr8": (1, 1), "bayer_gbrg8": (1, 1), "bayer_grbg8": (1, 1),
    "uyvy": (2, 1), "yuv422": (2, 1), "yuyv": (2, 1), "yuv422_yuy2": (2, 1),
}


def raw_to_rgb8(data: bytes, width: int, height: int, encoding: str, step: int = 0, bigendian: bool = False) -> bytes:
    """Raw pixel buffer (ROS / Foxglove encodings, rows `step` bytes apart) -> H*W*3 uint8 RGB bytes."""
    import cv2

    enc = encoding.strip().lower()
    if enc not in _RAW_LAYOUT:
        raise ValueError(f"raw image encoding {encoding!r} not supported (supported: {sorted(_RAW_LAYOUT)})")
    if width <= 0 or height <= 0:
        raise ValueError(f"raw image has size {width}x{height}")
    ch, nbytes = _RAW_LAYOUT[enc]
    row = width * ch * nbytes
    step = step or row
    if step < row or len(data) < step * (height - 1) + row:
        raise ValueError(f"raw {encoding} image {width}x{height} (step {step}) needs {step * height} bytes, has {len(data)}")
    buf = np.frombuffer(data, dtype=np.uint8)
    if len(buf) < step * height:  # last row may lack padding
        buf = np.concatenate([buf, np.zeros(step * height - len(buf), np.uint8)])
    rows = buf[: step * height].reshape(height, step)[:, :row]
    if nbytes == 2:
        a16 = np.ascontiguousarray(rows).view(">u2" if bigendian else "<u2").reshape(height, width, ch)
        a = (a16 >> 8).astype(np.uint8)
    else:
        a = np.ascontiguousarray(rows).reshape(height, width, ch)
    if enc in ("rgb8", "rgb16"):
        rgb = a
    elif enc in ("bgr8", "8uc3", "bgr16"):
        rgb = a[..., ::-1]
    elif enc == "rgba8":
        rgb = a[..., :3]
    elif enc in ("bgra8", "8uc4"):
        rgb = a[..., 2::-1]
    elif enc in ("mono8", "8uc1", "mono16", "16uc1"):
        rgb = np.repeat(a, 3, axis=2)
    elif enc.startswith("bayer_"):
        # ROS pattern names the top-left 2x2; OpenCV names the pattern from the second row/column
        # (as cv_bridge maps them): rggb -> BayerBG, bggr -> BayerRG, gbrg -> BayerGR, grbg -> BayerGB.
        code = {"bayer_rggb8": cv2.COLOR_BayerBG2RGB, "bayer_bggr8": cv2.COLOR_BayerRG2RGB,
                "bayer_gbrg8": cv2.COLOR_BayerGR2RGB, "bayer_grbg8": cv2.COLOR_BayerGB2RGB}[enc]
        rgb = cv2.cvtColor(a[..., 0], code)
    elif enc in ("uyvy", "yuv422"):
        rgb = cv2.cvtColor(a, cv2.COLOR_YUV2RGB_UYVY)
    else:  # yuyv, yuv422_yuy2
        rgb = cv2.cvtColor(a, cv2.COLOR_YUV2RGB_YUYV)
    return np.ascontiguousarray(rgb, dtype=np.uint8).tobytes()


def compressed_format(declared: str, data: bytes) -> str:
    sniffed = sniff_format(data)
    if sniffed:
        return sniffed
    d = declared.lower()
    if "jpeg" in d or "jpg" in d:
        return "jpeg"
    if "png" in d:
        return "png"
    return d or "unknown"

