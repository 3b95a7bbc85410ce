"""PhysicalAI-AV ingest throughput against decoding the same MP4s alone (issue 24 acceptance: ratio >= 0.5).

    python benchmarks/physical_ai_av_ingest.py --out result.json          # 7 cameras, 1920x1080, 2 s at 30 fps
    python benchmarks/physical_ai_av_ingest.py --quick --out result.json  # 180x320, 0.5 s (smoke test)

The clip: one synthetic clip in the dataset's layout (tritool/synthetic/write_physical_ai_av.py: 7 f-theta
cameras, chunk zips, timestamps and egomotion tables), H.264 yuv420p at 30 fps, a keyframe every 30 frames,
at an average 8 Mbit/s per camera: the dataset's rate (a camera's chunk zip is ~2 GB for up to 100 clips of
20 s, research notes a.4). Ray-casting 1080p frames takes ~16 s each here, so each camera's view is ray-cast
once at half size, upscaled, and moved per frame (a 0.3 %/frame zoom about the image centre, as driving
forward looks) with sensor-like noise (sigma 2 levels, fixed seed): content that x264 needs the 8 Mbit/s
for. Built once into --cache (default under the temp folder) and reused.

Measured in one process, alternating, --repeats times each (best and median reported):
  decode  every frame of the 7 MP4s decoded by PyAV alone (the library ingest uses, the same thread
          settings: thread_type AUTO, thread_count 0), each opened as a stream inside its chunk zip, as
          ingest opens it; no pixel conversion.
  ingest  `tritool.jobs.ingest.ingest` of the clip with the defaults: frames at 10 Hz, JPEG quality 95
          (RGB conversion + libjpeg-turbo encode on 2 threads while the next frames decode), shards,
          manifest; into a fresh folder each time.
Reported: seconds, frames/s (video frames decoded, images stored), and ratio = decode_s / ingest_s, i.e.
ingest's throughput in video frames per second over the decoder's alone.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
import zlib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

BIT_RATE = 8_000_000
NOISE_SIGMA = 2.0
ZOOM_PER_FRAME = 0.003


def build_clip(root: Path, seconds: float, hw: tuple[int, int], seed: int = 0) -> dict:
    import cv2
    import numpy as np

    from tritool.synthetic.write_physical_ai_av import VIDEO_FPS, lens_for, render_ftheta, write_physical_ai_av

    base: dict[str, np.ndarray] = {}
    H, W = hw

    def render(clip, cam, lens, t_us):
        if cam.name not in base:  # ray-cast once at half size, through the half-size lens, then upscaled
            half = lens_for(cam, (H // 2, W // 2))
            img = render_ftheta(clip.scene, cam, half, int(t_us), clip.start_ns)
            base[cam.name] = cv2.resize(img, (W, H), interpolation=cv2.INTER_CUBIC)
        k = int(round(t_us * VIDEO_FPS / 1e6))
        z = 1.0 + ZOOM_PER_FRAME * k
        M = np.array([[z, 0.0, (1 - z) * (W / 2)], [0.0, z, (1 - z) * (H / 2)]])
        img = cv2.warpAffine(base[cam.name], M, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        rng = np.random.default_rng([seed, k, zlib.crc32(cam.name.encode())])
        return np.clip(img + rng.normal(0.0, NOISE_SIGMA, img.shape), 0, 255).astype(np.uint8)

    return write_physical_ai_av(root, clips=(("bench-clip-0000", seed),), duration_s=seconds, image_hw=hw, gop=30,
                                render=render, bit_rate=BIT_RATE)


def decode_alone(root: Path) -> tuple[float, int]:
    """Every frame of every camera's MP4, PyAV alone, streams inside the zips: (seconds, frames)."""
    import av

    from tritool.data.sources.physical_ai_av.layout import ChunkZip, Layout

    layout = Layout(root)
    clip, chunk = next(iter(layout.clip_chunks.items()))
    t = time.perf_counter()
    n = 0
    for cam in layout.cameras():
        with ChunkZip(layout.chunk_file(cam, chunk), "zip") as zf, av.open(zf.open(layout.member(cam, "video", clip))) as c:
            s = c.streams.video[0]
            s.thread_type, s.thread_count = "AUTO", 0
            for _ in c.decode(s):
                n += 1
    return time.perf_counter() - t, n


def ingest_once(root: Path, out: Path) -> tuple[float, dict]:
    from tritool.jobs.ingest import IngestOptions, ingest
    from tritool.data.sources import open_source

    if out.exists():
        shutil.rmtree(out)
    t = time.perf_counter()
    m = ingest(open_source(root, "physical-ai-av"), out, IngestOptions(command="bench"))
    return time.perf_counter() - t, m


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--quick", action="store_true", help="180x320, 0.5 s, 1 repeat (smoke test)")
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--size", default="1080x1920", help="HxW of every camera")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cache", type=Path, default=None, help="where the clip is built (reused when present)")
    a = ap.parse_args(argv)
    if a.quick:
        a.seconds, a.size, a.repeats = 0.5, "180x320", 1
    hw = tuple(int(v) for v in a.size.split("x"))
    scratch = tempfile.TemporaryDirectory()  # --quick builds its clip here (removed at the end)
    cache = a.cache or (Path(scratch.name) / "clip" if a.quick else
                        Path(tempfile.gettempdir()) / f"tritool-bench-pai-{hw[0]}x{hw[1]}-{a.seconds:g}s")
    built_s = None
    if not (cache / "clip_index.parquet").exists():
        t = time.perf_counter()
        tmp = cache.with_name(cache.name + ".tmp")
        if tmp.exists():
            shutil.rmtree(tmp)
        build_clip(tmp, a.seconds, hw)
        tmp.rename(cache)
        built_s = time.perf_counter() - t
    mp4_bytes = sum(p.stat().st_size for p in (cache / "camera").rglob("*.zip"))
    load_before = os.getloadavg()
    dec, ing, manifest, frames = [], [], None, 0
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(a.repeats):
            s, frames = decode_alone(cache)
            dec.append(s)
            s, manifest = ingest_once(cache, Path(tmp) / "shards")
            ing.append(s)
    images = manifest["totals"]["frames"] * len(manifest["rig"])
    res = {
        "cameras": len(manifest["rig"]), "image_hw": list(hw), "seconds_of_video": a.seconds,
        "video_frames": frames, "bit_rate_per_camera_mbit_s": mp4_bytes * 8 / 1e6 / a.seconds / len(manifest["rig"]),
        "frames_ingested": manifest["totals"]["frames"], "images_stored": images,
        "shard_mb": manifest["totals"]["bytes"] / 1e6, "jpeg_quality": manifest["source"].get("jpeg_quality"),
        "decode_s": {"best": min(dec), "median": statistics.median(dec), "all": dec},
        "ingest_s": {"best": min(ing), "median": statistics.median(ing), "all": ing},
        "decode_frames_per_s": frames / min(dec), "ingest_video_frames_per_s": frames / min(ing),
        "ingest_images_per_s": images / min(ing),
        "ratio_best": min(dec) / min(ing), "ratio_median": statistics.median(dec) / statistics.median(ing),
        "target_ratio": 0.5, "loadavg_before": load_before, "loadavg_after": os.getloadavg(),
        "clip": str(cache), "clip_build_s": built_s,
    }
    scratch.cleanup()
    a.out.parent.mkdir(parents=True, exist_ok=True)
    from tritool.atomic import write_json_atomic

    write_json_atomic(a.out, res)
    print(json.dumps({k: res[k] for k in ("decode_s", "ingest_s", "ratio_best", "ratio_median",
                                          "bit_rate_per_camera_mbit_s", "loadavg_before")}, indent=1))
    return res


if __name__ == "__main__":
    main()
