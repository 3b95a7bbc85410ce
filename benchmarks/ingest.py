"""Ingest throughput against `cp` of the same source files, measured in the same run (issue 3).

    python benchmarks/ingest.py [--copies 8] [--out result.json] [--quick]

Builds a larger nuScenes layout by writing the bundled synthetic scenes (or `--real` ones) `--copies` times
under new scene names, every copy's images shifted and re-encoded (`_distinct`), and the same frames as MCAP
files (Foxglove protobuf, zstd chunks). For each layout and for 1 and 2 workers it reports MB/s
of source image/log bytes for `tritool ingest` and for `cp -r` of the same files to the same disk (the
physical limit: images pass through unchanged), and their ratio. Page cache is warmed before each timing
so both read from memory; both timings end with `sync`, so both include getting the bytes to the disk
(ingest itself fsyncs its shards and part records before writing the manifest). Target ratio to cp: >= 0.5.
The report carries the 1-minute load average before and after: on a shared machine, ingest (CPU: hashing,
validation) suffers from other jobs more than cp (I/O) does.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _loadavg() -> float | None:
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:  # not on every platform
        return None


def _warm(paths):
    for p in paths:
        if p.is_file():
            p.read_bytes()


def _files(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if p.is_file()]


def _time_cp(src: Path, dst: Path) -> float:
    _warm(_files(src))
    t0 = time.perf_counter()
    subprocess.run(["cp", "-r", str(src), str(dst)], check=True)
    subprocess.run(["sync"], check=False)
    return time.perf_counter() - t0


def _time_ingest(src: Path, out: Path, fmt: str, workers: int) -> float:
    from tritool.data.ingest import IngestOptions, ingest
    from tritool.data.sources import open_source

    _warm(_files(src))
    t0 = time.perf_counter()
    ingest(open_source(src, fmt), out, IngestOptions(workers=workers, command="bench"))
    subprocess.run(["sync"], check=False)
    return time.perf_counter() - t0


def _time_resume(src: Path, out: Path, fmt: str, workers: int) -> dict:
    """A rerun of a finished ingest (every unit skipped, the manifest rebuilt), against re-hashing its
    shards: what the rerun would cost if it verified every shard's sha256 (records from pool workers
    are re-hashed; those written after their shards' fsync are size-checked)."""
    from tritool.data.ingest import IngestOptions, ingest
    from tritool.data.shards import sha256_file
    from tritool.data.sources import open_source

    t0 = time.perf_counter()
    m = ingest(open_source(src, fmt), out, IngestOptions(workers=workers, command="bench"))
    rerun = time.perf_counter() - t0
    t0 = time.perf_counter()
    for s in m["shards"]:
        sha256_file(out / s["file"])
    return {"rerun_done_s": rerun, "rehash_all_s": time.perf_counter() - t0}


def _shifted(f, scene: str, index: int, dt_ns: int):
    """Frame f as frame `index` of `scene`, every timestamp moved by dt_ns (replicas must not share stamps)."""
    cams = [dataclasses.replace(c, timestamp_ns=c.timestamp_ns + dt_ns) for c in f.cameras]
    return dataclasses.replace(f, scene=scene, frame_index=index, timestamp_ns=f.timestamp_ns + dt_ns, cameras=cams)


def _distinct(jpeg: bytes, k: int) -> bytes:
    """Copy k of a JPEG as a different image of the same size: shifted by (k, 3k) pixels and re-encoded.
    Byte-identical copies would be unrealistic: in an MCAP file zstd finds the repeats inside a chunk and
    shrinks the log by 25% (real JPEGs do not compress: 869,230 -> 869,320 bytes for the six nuScenes
    images), which makes `cp` of the log look faster than any ingest of its frames could be. Quality 78
    keeps the nuScenes images at about their original size."""
    import cv2
    import numpy as np

    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_UNCHANGED)
    ok, enc = cv2.imencode(".jpg", np.roll(img, (k, 3 * k), axis=(0, 1)), [cv2.IMWRITE_JPEG_QUALITY, 78])
    assert ok
    return enc.tobytes()


def _copy_frame(f, k: int):
    """Frame f with every camera's image replaced by its k-th distinct copy (k = 0: the original bytes)."""
    if k == 0:
        return f
    cams = [dataclasses.replace(c, image_bytes=_distinct(c.image_bytes, k)) if c.image_format == "jpeg" else c
            for c in f.cameras]
    return dataclasses.replace(f, cameras=cams)


def build_sources(tmp: Path, copies: int, real: Path | None = None, frames_per_scene: int = 1):
    """copies of every scene of the source, as nuScenes and MCAP layouts, each copy's images shifted and
    re-encoded (`_distinct`). frames_per_scene > 1 groups the copies of a scene into scenes (= units: one
    MCAP file each) of that many frames, 0.5 s apart, as real logs hold tens of frames per scene; 1 keeps
    each copy its own scene (per-unit costs count the most)."""
    from tritool.data.shards import ShardSet
    from tritool.data.ingest import IngestOptions, ingest
    from tritool.data.sources import open_source
    from tritool.synthetic.nuscenes_writer import write_nuscenes
    from tritool.synthetic.write_mcap import write_mcap

    base = tmp / "base"
    src_root = real if real is not None else ROOT / "sample_data" / "nuscenes"
    ingest(open_source(src_root, "nuscenes"), base, IngestOptions(command="bench"))
    ds = ShardSet(base)
    by_scene = {s: list(ds.iter_frames(scenes=[s])) for s in ds.scenes()}
    frames = {}
    for k in range(copies):
        for s, fs in by_scene.items():
            fs = [_copy_frame(f, k) for f in fs]
            if frames_per_scene <= 1:
                name = f"{s}-copy{k:02d}"
                frames[name] = [dataclasses.replace(f, scene=name) for f in fs]
                continue
            name = f"{s}-scene{k // frames_per_scene:03d}"
            first = len(frames.get(name, []))
            frames.setdefault(name, []).extend(
                _shifted(f, name, first + i, (k % frames_per_scene) * len(fs) * 500_000_000) for i, f in enumerate(fs))
    nus = tmp / "nuscenes"
    write_nuscenes(frames, nus)
    mc = tmp / "mcap"
    mc.mkdir()
    # one MCAP file per scene; for one-frame copies of a many-scene source only the first `copies` files
    n_mcap = len(frames) if frames_per_scene > 1 else max(2, copies)
    for name, fs in list(frames.items())[:n_mcap]:
        write_mcap([dataclasses.replace(f, cameras=[dataclasses.replace(c, depth_bytes=None) for c in f.cameras])
                    for f in fs], mc / f"{name}.mcap")
    return nus, mc


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--copies", type=int, default=8)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--quick", action="store_true", help="CI-sized: 1 copy, 1 repeat")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--real", type=Path, default=None,
                    help="replicate a real nuScenes layout instead (e.g. ../shared/data/nuscenes-one-sample: "
                         "1600x900 JPEGs of ~150 kB, where per-file overhead matters less)")
    ap.add_argument("--frames-per-scene", type=int, default=1,
                    help="group the copies into scenes (units) of this many frames (real scenes hold ~40)")
    a = ap.parse_args(argv)
    copies = 1 if a.quick else a.copies
    if a.quick:
        a.repeats = 1
    results = []
    load_before = _loadavg()
    with tempfile.TemporaryDirectory(dir=ROOT / "runs" if (ROOT / "runs").exists() else None) as t:
        tmp = Path(t)
        nus, mc = build_sources(tmp, copies, a.real, a.frames_per_scene)
        for fmt, src in (("nuscenes", nus), ("mcap", mc)):
            mb = sum(p.stat().st_size for p in _files(src)) / 1e6
            for workers in (1, 2):
                cps, ins = [], []
                resume = None
                for rep in range(a.repeats):  # medians: single copies of a few MB are noisy
                    cps.append(_time_cp(src, tmp / f"cp-{fmt}-{workers}-{rep}"))
                    ins.append(_time_ingest(src, tmp / f"shards-{fmt}-{workers}-{rep}", fmt, workers))
                    if rep == 0:
                        resume = _time_resume(src, tmp / f"shards-{fmt}-{workers}-{rep}", fmt, workers)
                    shutil.rmtree(tmp / f"cp-{fmt}-{workers}-{rep}")
                    shutil.rmtree(tmp / f"shards-{fmt}-{workers}-{rep}")
                cp_s, in_s = statistics.median(cps), statistics.median(ins)
                results.append({"format": fmt, "workers": workers, "source_mb": mb,
                                "ingest_mb_s": mb / in_s, "cp_mb_s": mb / cp_s, "ratio_to_cp": cp_s / in_s,
                                "ingest_s": in_s, "cp_s": cp_s, "repeats": a.repeats, **resume})
    report = {"benchmark": "ingest", "source": str(a.real or "sample_data/nuscenes"), "baseline": "cp -r of the same source files, same disk, warm cache, same run",
              "target_ratio": 0.5, "copies": copies, "frames_per_scene": a.frames_per_scene, "load_avg_1m": {"before": load_before, "after": _loadavg()},
              "cpus": os.cpu_count(), "results": results}
    for r in results:
        print(f"{r['format']:9s} workers={r['workers']}  {r['source_mb']:.1f} MB  ingest {r['ingest_mb_s']:.1f} MB/s  "
              f"cp {r['cp_mb_s']:.1f} MB/s  ratio {r['ratio_to_cp']:.2f}  rerun when done {r['rerun_done_s']:.3f} s "
              f"(re-hashing the shards: {r['rehash_all_s']:.3f} s)")
    if a.out:
        a.out.write_text(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
