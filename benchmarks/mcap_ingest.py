"""MCAP ingest memory/time benchmark: peak RSS stays bounded (not proportional to the log size).

    python benchmarks/mcap_ingest.py                     # ~200 MB log, Foxglove protobuf, 6 cameras
    python benchmarks/mcap_ingest.py --mb 50 --encoding ros2 --out result.json

Writes a synthetic log of noise JPEGs (incompressible, so the file really is --mb megabytes) with
`tritool.data.synthetic.write_mcap`, then ingests it in a fresh subprocess (its ru_maxrss is its own).
Baselines measured in that same subprocess: RSS after imports (Python + pyarrow + mcap + OpenCV) and the
time for the mcap library alone to iterate every message of the file. Reported: peak RSS, peak RSS above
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
from tritool.data.ingest import IngestOptions, ingest
from tritool.data.sources import open_source

def rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

path, out = Path({path!r}), Path({out!r})
base_rss = rss_mb()
t = time.perf_counter()
n = 0
with open(path, "rb") as f:
    for _ in make_reader(f).iter_messages():
        n += 1
raw_s = time.perf_counter() - t
rss_after_raw = rss_mb()
t = time.perf_counter()
src = open_source(path, "mcap", lookahead_s={lookahead})
m = ingest(src, out, IngestOptions(command="bench"))
ingest_s = time.perf_counter() - t
st = m["source"]["units"][path.name]
print(json.dumps({{"messages": n, "raw_iterate_s": raw_s, "ingest_s": ingest_s, "rss_after_imports_mb": base_rss,
                  "rss_after_raw_iterate_mb": rss_after_raw, "peak_rss_mb": rss_mb(), "frames": m["totals"]["frames"],
                  "shard_bytes": m["totals"]["bytes"], "max_pending_images": st["max_pending_images"]}}))
"""


def make_log(path: Path, mb: float, encoding: str, cams: int, hw: tuple[int, int]) -> dict:
    import numpy as np

    sys.path.insert(0, str(ROOT))
    from tests.data.io_frames import T_ego_cam, T_world_ego_at
    from tritool.data.frame import CameraImage, Frame
    from tritool.data.images import encode_jpeg
    from tritool.data.synthetic.write_mcap import write_mcap
    from tritool.geometry.camera import make_K

    h, w = hw
    rng = np.random.default_rng(0)
    pool = [encode_jpeg(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), quality=95) for _ in range(4 * cams + 1)]
    per_frame = sum(len(p) for p in pool[:cams])
    n_frames = max(2, int(mb * 2**20 / per_frame))
    t0 = 1_700_000_000_000_000_000
    frames = []
    k = 0
    for i in range(n_frames):
        ts = t0 + i * 100_000_000
        cs = []
        for j in range(cams):
            data = pool[k % len(pool)]
            k += 1
            cs.append(CameraImage(name=f"CAM{j}", timestamp_ns=ts + j * 1_000_000, image_bytes=data, image_format="jpeg",
                                  width=w, height=h, K=make_K(500, 500, (w - 1) / 2, (h - 1) / 2),
                                  T_ego_cam=T_ego_cam(2 * np.pi * j / cams), T_world_ego=T_world_ego_at(ts + j * 1_000_000)))
        frames.append(Frame(scene="bench", frame_index=i, timestamp_ns=ts, T_world_ego=T_world_ego_at(ts), cameras=cs))
    t = time.perf_counter()
    write_mcap(frames, path, encoding)
    return {"frames": n_frames, "cameras": cams, "image_hw": [h, w], "jpeg_bytes_mean": per_frame / cams,
            "write_s": time.perf_counter() - t, "file_mb": path.stat().st_size / 2**20}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--mb", type=float, default=200.0)
    ap.add_argument("--encoding", default="protobuf", choices=["protobuf", "json", "ros2"])
    ap.add_argument("--cameras", type=int, default=6)
    ap.add_argument("--hw", default="480x640")
    ap.add_argument("--lookahead", type=float, default=1.0)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    hw = tuple(int(x) for x in args.hw.split("x"))
    with tempfile.TemporaryDirectory() as d:
        log = Path(d) / "bench.mcap"
        info = make_log(log, args.mb, args.encoding, args.cameras, hw)
        code = CHILD.format(root=str(ROOT), path=str(log), out=str(Path(d) / "shards"), lookahead=args.lookahead)
        res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
        if res.returncode != 0:
            sys.stderr.write(res.stderr)
            raise SystemExit(res.returncode)
        r = json.loads(res.stdout.strip().splitlines()[-1])
    r.update(log=info, encoding=args.encoding, lookahead_s=args.lookahead)
    r["peak_above_imports_mb"] = r["peak_rss_mb"] - r["rss_after_imports_mb"]
    r["peak_above_imports_per_file_mb"] = r["peak_above_imports_mb"] / info["file_mb"]
    r["ingest_over_raw_iterate"] = r["ingest_s"] / r["raw_iterate_s"]
    print(json.dumps(r, indent=2))
    if args.out:
        args.out.write_text(json.dumps(r, indent=2) + "\n")


if __name__ == "__main__":
    main()
