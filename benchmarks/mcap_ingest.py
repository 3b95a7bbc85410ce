"""MCAP (and Waymo v2) ingest memory/time benchmark: peak RSS stays bounded, not proportional to the log.

    python benchmarks/mcap_ingest.py                     # ~200 MB log, Foxglove protobuf, 6 cameras
    python benchmarks/mcap_ingest.py --mb 50 --encoding ros2 --out result.json
    python benchmarks/mcap_ingest.py --format waymo-v2   # one ~200 MB camera_image row group, 5 cameras

Writes a synthetic log of noise JPEGs (incompressible, so the file really is --mb megabytes) with
`tritool.data.sources.mcap.write`, then ingests it in a fresh subprocess; peak RSS is that process's
VmHWM (Linux; ru_maxrss elsewhere, which can include the parent's peak).
Baselines measured in that same subprocess: RSS after imports (Python + pyarrow + mcap + OpenCV) and the
time for the mcap library alone to iterate every message of the file (Waymo v2: pyarrow alone iterating
the camera_image file in 16-row batches). Reported: peak RSS, peak RSS above
the import baseline (what the adapter + engine hold), the same as a fraction of the file size, ingest
time and its ratio to the raw iteration time, and the adapter's own `max_pending_images`.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, resource, sys, time
from pathlib import Path
sys.path.insert(0, {root!r})
from mcap.reader import make_reader
from tritool.jobs.ingest import IngestOptions, ingest
from tritool.data.sources import open_source

def rss_mb():
    # VmHWM: this process image's peak RSS (ru_maxrss would carry over the parent's peak across fork/exec)
    try:
        for line in open("/proc/self/status"):
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

import pyarrow.parquet as pq
path, out, fmt = Path({path!r}), Path({out!r}), {fmt!r}
base_rss = rss_mb()
t = time.perf_counter()
n = 0
if fmt == "mcap":
    with open(path, "rb") as f:
        for _ in make_reader(f).iter_messages():
            n += 1
else:
    pf = pq.ParquetFile(next((path / "camera_image").glob("*.parquet")), buffer_size=8 << 20, pre_buffer=False)
    for b in pf.iter_batches(batch_size=16):
        n += b.num_rows
raw_s = time.perf_counter() - t
rss_after_raw = rss_mb()
t = time.perf_counter()
src = open_source(path, fmt, {{"lookahead_s": {lookahead}}} if fmt == "mcap" else None)
m = ingest(src, out, IngestOptions(command="bench"))
ingest_s = time.perf_counter() - t
st = m["source"].get("units", {{}}).get(path.name, {{}})
print(json.dumps({{"messages": n, "raw_iterate_s": raw_s, "ingest_s": ingest_s, "rss_after_imports_mb": base_rss,
                  "rss_after_raw_iterate_mb": rss_after_raw, "peak_rss_mb": rss_mb(), "frames": m["totals"]["frames"],
                  "shard_bytes": m["totals"]["bytes"], "max_pending_images": st.get("max_pending_images")}}))
"""


def make_log(path: Path, mb: float, encoding: str, cams: int, hw: tuple[int, int], fmt: str = "mcap") -> dict:
    import numpy as np

    sys.path.insert(0, str(ROOT))
    from tests.data.io_frames import T_ego_cam, T_world_ego_at
    from tritool.data.frame import CameraImage, Frame
    from tritool.data.images import encode_jpeg
    from tritool.data.sources.mcap.write import write_mcap
    from tritool.geometry.camera import make_K

    h, w = hw
    rng = np.random.default_rng(0)
    n_pool = 4 * cams + 1
    if fmt == "waymo-v2":
        from tritool.synthetic.write_waymo_v2 import write_waymo_v2

        cams = min(cams, 5)
        n_pool = 0  # unique images: Parquet would dictionary-encode repeats
    pool = [encode_jpeg(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), quality=95) for _ in range(max(n_pool, cams))]
    per_frame = sum(len(p) for p in pool[:cams])
    n_frames = max(2, int(mb * 2**20 / per_frame))
    t0 = 1_700_000_000_000_000_000
    frames = []
    k = 0
    for i in range(n_frames):
        ts = t0 + i * 100_000_000
        cs = []
        for j in range(cams):
            data = pool[k % len(pool)] if n_pool else encode_jpeg(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), 95)
            k += 1
            name = ["FRONT", "FRONT_LEFT", "FRONT_RIGHT", "SIDE_LEFT", "SIDE_RIGHT"][j] if fmt != "mcap" else f"CAM{j}"
            cs.append(CameraImage(name=name, timestamp_ns=ts + j * 1_000_000, image_bytes=data, image_format="jpeg",
                                  width=w, height=h, K=make_K(500, 500, (w - 1) / 2, (h - 1) / 2),
                                  T_ego_cam=T_ego_cam(2 * np.pi * j / cams), T_world_ego=T_world_ego_at(ts + j * 1_000_000)))
        frames.append(Frame(scene="bench", frame_index=i, timestamp_ns=ts, T_world_ego=T_world_ego_at(ts), cameras=cs))
    t = time.perf_counter()
    if fmt == "mcap":
        write_mcap(frames, path, encoding)
        size = path.stat().st_size
    else:
        write_waymo_v2(frames, path, row_group_size=None)  # the whole segment in one row group: worst case
        size = sum(p.stat().st_size for p in path.rglob("*.parquet"))
    return {"frames": n_frames, "cameras": cams, "image_hw": [h, w], "jpeg_bytes_mean": per_frame / cams,
            "write_s": time.perf_counter() - t, "file_mb": size / 2**20}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--mb", type=float, default=200.0)
    ap.add_argument("--format", default="mcap", choices=["mcap", "waymo-v2"])
    ap.add_argument("--encoding", default="protobuf", choices=["protobuf", "json", "ros2"])
    ap.add_argument("--cameras", type=int, default=6)
    ap.add_argument("--hw", default="480x640")
    ap.add_argument("--lookahead", type=float, default=1.0)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    hw = tuple(int(x) for x in args.hw.split("x"))
    with tempfile.TemporaryDirectory() as d:
        log = Path(d) / ("bench.mcap" if args.format == "mcap" else "v2")
        info = make_log(log, args.mb, args.encoding, args.cameras, hw, args.format)
        code = CHILD.format(root=str(ROOT), path=str(log), out=str(Path(d) / "shards"), lookahead=args.lookahead,
                            fmt=args.format)
        res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
        if res.returncode != 0:
            sys.stderr.write(res.stderr)
            raise SystemExit(res.returncode)
        r = json.loads(res.stdout.strip().splitlines()[-1])
    r.update(log=info, format=args.format, encoding=args.encoding, lookahead_s=args.lookahead)
    r["peak_above_imports_mb"] = r["peak_rss_mb"] - r["rss_after_imports_mb"]
    r["peak_above_imports_per_file_mb"] = r["peak_above_imports_mb"] / info["file_mb"]
    r["ingest_over_raw_iterate"] = r["ingest_s"] / r["raw_iterate_s"]
    print(json.dumps(r, indent=2))
    if args.out:
        from tritool.atomic import write_json_atomic

        write_json_atomic(args.out, r)


if __name__ == "__main__":
    main()
