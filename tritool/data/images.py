"""Image bytes <-> arrays through libjpeg-turbo (simplejpeg), OpenCV and Pillow (never a hand-written codec).

Shards are untrusted: every decode first reads the header and refuses an image whose header claims more
than `max_pixels` (default DEFAULT_MAX_IMAGE_PIXELS) before anything of that size is allocated.
"""

from __future__ import annotations

import io

import cv2
import numpy as np

from tritool.errors import TritoolError

_MAGIC = {b"\xff\xd8\xff": "jpeg", b"\x89PNG\r\n\x1a\n": "png"}

# 64 MP: above every automotive camera (8 MP) and most photos (48 MP sensors), far below the ~3 GB
# an RGB decode would take at OpenCV's own limit of 2^30 pixels. `--max-image-pixels` raises it.
DEFAULT_MAX_IMAGE_PIXELS = 64_000_000
# libjpeg-turbo's DCT scalings that tritool uses: decode at 1/s of the stored size, s = 8, 4, 2 (their IDCTs
# are SIMD; the other n/8 scalings libjpeg-turbo offers are not, and measured no faster here).
JPEG_REDUCTIONS = (8, 4, 2)
_CV2_REDUCED = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                8: cv2.IMREAD_REDUCED_COLOR_8}


def sniff_format(data: bytes) -> str | None:
    for magic, name in _MAGIC.items():
        if data[: len(magic)] == magic:
            return name
    return None


def _check_pixels(w: int, h: int, max_pixels: int | None, where: str) -> None:
    if max_pixels is not None and w * h > max_pixels:
        raise TritoolError(f"image is {w}x{h} ({w * h / 1e6:.0f} MP), over the limit of {max_pixels / 1e6:g} MP "
                           "(--max-image-pixels raises it)", where)


def check_encoded(data: bytes, fmt: str, where: str, width: int | None = None, height: int | None = None,
                  max_pixels: int | None = DEFAULT_MAX_IMAGE_PIXELS) -> tuple[int, int]:
    """Cheap structural check of an encoded image (header via libjpeg-turbo / Pillow, no full decode): returns
    (W, H).

    Catches empty files, wrong magic, truncated JPEGs (missing end-of-image marker), size mismatches and
    headers claiming more than `max_pixels` pixels (None: no limit); `inspect --validate` does the full decode.
    """
    if fmt.startswith("raw:"):
        if width is None or height is None or len(data) != width * height * 3:
            raise TritoolError(f"raw image has {len(data)} bytes, expected {width}x{height}x3", where)
        _check_pixels(width, height, max_pixels, where)
        return width, height
    if not data:
        raise TritoolError("empty image", where)
    sniffed = sniff_format(data)
    if sniffed != fmt:
        raise TritoolError(f"image bytes are not {fmt} (looks like {sniffed or 'unknown data'})", where)
    # data[-2:] first: rstrip copies the whole image, and only padded JPEGs need it
    if fmt == "jpeg" and data[-2:] != b"\xff\xd9" and bytes(data).rstrip(b"\x00")[-2:] != b"\xff\xd9":
        raise TritoolError("corrupt JPEG: truncated (no end-of-image marker)", where)
    w = h = ihdr = None
    if fmt == "png" and len(data) >= 24 and bytes(data[12:16]) == b"IHDR":
        # The size sits at a fixed offset of the first chunk (PNG spec 11.2.2): a bomb is refused here in
        # tritool's words, before Pillow's own (larger) bound words it in its own.
        ihdr = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
        if max_pixels is not None and ihdr[0] * ihdr[1] > max_pixels:
            w, h = ihdr
    if fmt == "jpeg":
        import simplejpeg

        try:  # libjpeg-turbo's header parse: ~2 us against Pillow's ~29 us (pure Python) per image
            h, w, _, _ = simplejpeg.decode_jpeg_header(data)
        except ValueError:  # it also refuses some valid headers (unusual subsampling): Pillow decides
            pass
    if w is None:
        from PIL import Image

        try:
            # Only the sniffed format's plugin: Image.open would otherwise also try the others' signatures.
            with Image.open(io.BytesIO(data), formats=[fmt.upper()]) as im:
                w, h = im.size
        except Image.DecompressionBombError as e:
            # Pillow's own bound (2 x Image.MAX_IMAGE_PIXELS, ~179 MP), met when max_pixels is raised above
            # it: Pillow read the header to get there, so a PNG's IHDR size stands; a JPEG's is unknown.
            if ihdr is None:
                limit = "none" if max_pixels is None else f"{max_pixels:,}"
                raise TritoolError(f"image header claims more pixels than Pillow reads ({e}); tritool's limit is "
                                   f"{limit} (--max-image-pixels)", where) from None
            w, h = ihdr
        except Exception as e:  # Pillow raises several types for corrupt headers
            raise TritoolError(f"corrupt {fmt} header ({e})", where) from None
    _check_pixels(w, h, max_pixels, where)
    if (width is not None and w != width) or (height is not None and h != height):
        raise TritoolError(f"image is {w}x{h}, calibration says {width}x{height}", where)
    return w, h


def jpeg_reduction(src_hw: tuple[int, int], targets_hw) -> int:
    """The DCT scale denominator s for decoding a (H, W) JPEG that is resized to every (h, w) of targets_hw:
    the largest s of JPEG_REDUCTIONS with H / s >= h and W / s >= w for all targets (never upsampling after a
    reduced decode), else 1."""
    H, W = src_hw
    for s in JPEG_REDUCTIONS:
        if all(H >= h * s and W >= w * s for h, w in targets_hw):
            return s
    return 1


def decode_rgb(data: bytes, fmt: str, where: str = "", width: int | None = None, height: int | None = None,
               max_pixels: int | None = DEFAULT_MAX_IMAGE_PIXELS, reduce: int = 1) -> np.ndarray:
    """Encoded bytes -> (H', W', 3) uint8 RGB: the stored pixel array (EXIF orientation is not applied:
    calibrations describe the stored pixels). The header is checked first (check_encoded: size against the
    calibration's width x height when given, and max_pixels).

    reduce (JPEG only; 1, 2, 4 or 8): decode straight at 1/reduce of the stored size through libjpeg-turbo's
    DCT scaling: H' = ceil(H / reduce), W' = ceil(W / reduce) (libjpeg rounds up). Output pixel i covers stored
    pixels [reduce*i, reduce*i + reduce) (the last one partly the encoder's edge padding when reduce does not
    divide the size), so with pixel centres at integers u' = (u + 0.5) / reduce - 0.5 (SPEC §1 resize rule).
    """
    if reduce != 1 and (fmt != "jpeg" or reduce not in _CV2_REDUCED):
        raise ValueError(f"reduce={reduce}: only JPEGs decode reduced, by {JPEG_REDUCTIONS}")
    if fmt.startswith("raw:"):
        check_encoded(data, fmt, where, width, height)
        img = np.frombuffer(data, dtype=np.uint8).reshape(height, width, 3)
        return img[..., ::-1].copy() if fmt == "raw:bgr8" else img.copy()
    w, h = check_encoded(data, fmt, where, width, height, max_pixels)
    want = (-(-h // reduce), -(-w // reduce))
    if fmt == "jpeg":
        import simplejpeg

        try:  # libjpeg-turbo through TurboJPEG: ~2x faster than cv2.imdecode's full decode here
            img = simplejpeg.decode_jpeg(data, colorspace="RGB", min_height=want[0] if reduce > 1 else 0,
                                         min_width=want[1] if reduce > 1 else 0)
            if img.shape[:2] == want:
                return img
        except ValueError:  # CMYK, unusual subsampling, or a recoverable error (strict): OpenCV decides
            pass
    try:
        img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), _CV2_REDUCED[reduce] | cv2.IMREAD_IGNORE_ORIENTATION)
    except cv2.error as e:  # e.g. over OpenCV's own size limit when max_pixels was raised past it
        raise TritoolError(f"cannot decode {fmt} image (OpenCV: {str(e).strip().splitlines()[-1][:160]})", where) from None
    if img is None:
        raise TritoolError(f"cannot decode {fmt} image", where)
    if img.shape[:2] != want:
        raise TritoolError(f"{fmt} image decodes to {img.shape[1]}x{img.shape[0]}, its header says "
                           f"{want[1]}x{want[0]}", where)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


# PNG settings for sparse images (LiDAR depth: ~0.2-0.5% of the pixels set): no row filter, run-length zlib.
# A 1936x1216 DGP LiDAR depth PNG: 23.5 kB in ~20 ms, against 25.2 kB in ~150-200 ms with the default filters
# and strategy at level 9 (measured on the shared scene, 2 busy cores).
SPARSE_PNG = (cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE)


def encode_png(img: np.ndarray, sparse: bool = False) -> bytes:
    """(H, W, 3) uint8 RGB or (H, W) uint8/uint16 -> PNG bytes (sparse: SPARSE_PNG settings; same pixels)."""
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 9, *(SPARSE_PNG if sparse else ())])
    if not ok:
        raise TritoolError("PNG encoding failed")
    return buf.tobytes()


def encode_jpeg(img_rgb: np.ndarray, quality: int = 90) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img_rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise TritoolError("JPEG encoding failed")
    return buf.tobytes()


def encode_depth_png(depth_m: np.ndarray, scale: float, far: str = "clip", sparse: bool = False) -> bytes:
    """(H, W) metres (0 = none) -> 16-bit PNG bytes in units of `scale` metres (decode_depth's format). Depth
    beyond 65535 units is clipped to it (far="clip": rendered labels) or left out (far="drop": measurements,
    which must not claim a range they did not see). sparse: encode_png's settings for mostly-empty images."""
    if far not in ("clip", "drop"):
        raise ValueError(f"far must be 'clip' or 'drop', got {far!r}")
    d = np.asarray(depth_m)
    at = np.flatnonzero(d.reshape(-1) > 0)  # only the pixels with depth are converted (LiDAR: a few thousand)
    q = np.round(d.reshape(-1)[at].astype(np.float64) / scale)
    if far == "drop":
        at, q = at[q <= 65535], q[q <= 65535]
    out = np.zeros(d.size, dtype=np.uint16)
    out[at] = np.clip(q, 1, 65535)
    return encode_png(out.reshape(d.shape), sparse=sparse)


def decode_depth(data: bytes, scale: float, where: str = "",
                 max_pixels: int | None = DEFAULT_MAX_IMAGE_PIXELS) -> np.ndarray:
    """16-bit PNG depth -> (H, W) float32 metres; 0 where there is no depth. The header is checked first
    (max_pixels)."""
    check_encoded(data, "png", where, max_pixels=max_pixels)
    try:
        d = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as e:
        raise TritoolError(f"cannot decode depth PNG (OpenCV: {str(e).strip().splitlines()[-1][:160]})", where) from None
    if d is None or d.dtype != np.uint16 or d.ndim != 2:
        raise TritoolError("cannot decode 16-bit depth PNG", where)
    return d.astype(np.float32) * np.float32(scale)
