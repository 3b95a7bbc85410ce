"""Ingest throughput against `cp` of the same source files, measured in the same run (issue 3).

    python benchmarks/ingest.py [--copies 8] [--out result.json] [--quick]
    python benchmarks/ingest.py --engine ray [--copies 8] [--ray-cpus 2] [--out result.json]

Builds a larger nuScenes layout by writing the bundled synthetic scenes (or `--real` ones) `--copies` times
under new scene names, every copy's images shifted and re-encoded (`_distinct`), and the same frames as MCAP
files (Foxglove protobuf, zstd chunks). For each layout and for 1 and 2 workers it reports MB/s
of source image/log bytes for `tritool ingest` and for `cp -r` of the same files to the same disk (the
physical limit: images pass through unchanged), and their ratio. Page cache is warmed before each timing
so both read from memory; both timings end with `sync`, so both include getting the bytes to the disk
(ingest itself fsyncs its shards and part records before writing the manifest). Target ratio to cp: >= 0.5.
The report carries the 1-minute load average before and after: on a shared machine, ingest (CPU: hashing,
validation) suffers from other jobs more than cp (I/O) does.

--engine ray (issue 25) compares `ingest --engine ray` (one Ray task per unit on a local cluster of --ray-cpus
CPUs, started once, outside the timings) with `--workers N` (N = --ray-cpus) on the same files in the same
run, alternating them per repeat: the ratio is the Ray engine's overhead per unit, as this machine has no
more cores to gain. It also times Ray's scheduling cost alone (no-op tasks with the ingest task's options,
submitted in one go) and `--workers 1` (one ingest process's rate; it keeps ~2 cores busy), from which it works
out, on paper, a fleet: --fleet-logs logs of --fleet-log-gb each on --fleet-nodes nodes of --fleet-cores cores,
one log per task of --fleet-cpus-per-unit CPUs.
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


def _time_ingest(src: Path, out: Path, fmt: str, workers: int, engine: str = "local") -> float:
    from tritool.jobs.ingest import IngestOptions, ingest
    from tritool.data.sources import open_source

    _warm(_files(src))
    t0 = time.perf_counter()
    ingest(open_source(src, fmt), out, IngestOptions(workers=workers, command="bench", engine=engine))
    subprocess.run(["sync"], check=False)
    return time.perf_counter() - t0


def _time_resume(src: Path, out: Path, fmt: str, workers: int) -> dict:
    """A rerun of a finished ingest (every unit skipped, the manifest rebuilt), against re-hashing its
    shards: what the rerun would cost if it verified every shard's sha256 (records from pool workers
    are re-hashed; those written after their shards' fsync are size-checked)."""
    from tritool.jobs.ingest import IngestOptions, ingest
    from tritool.store.writer import sha256_file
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
    from tritool.data.frame_shards import ShardSet
    from tritool.jobs.ingest import IngestOptions, ingest
    from tritool.data.sources import open_source
    from tritool.synthetic.nuscenes_writer import write_nuscenes
    from tritool.data.sources.mcap.write import write_mcap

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


def _noop_unit(x):
    return x


def ray_comparison(a, tmp: Path, nus: Path, mc: Path) -> dict:
    """--engine ray against --workers N on the same files, the scheduling cost alone, and the fleet on paper."""
    import ray

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    os.environ["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])
    t0 = time.perf_counter()
    ray.init(num_cpus=a.ray_cpus, include_dashboard=False, log_to_driver=False, logging_level="warning")
    init_s = time.perf_counter() - t0
    try:
        noop = ray.remote(_noop_unit).options(num_cpus=1, max_retries=3, retry_exceptions=False)
        ray.get([noop.remote(i) for i in range(2 * a.ray_cpus)])  # workers started: not part of the per-task cost
        t0 = time.perf_counter()
        ray.get([noop.remote(i) for i in range(200)])
        per_task_ms = (time.perf_counter() - t0) / 200 * 1e3
        # The first ingest on fresh workers also pays their imports (tritool, cv2, pyarrow) and the source's
        # deserialization: timed apart, as what each `tritool ingest --engine ray` pays once after init.
        cold_s = _time_ingest(mc, tmp / "shards-cold", "mcap", 1, "ray")
        shutil.rmtree(tmp / "shards-cold")
        results = []
        for fmt, src in (("nuscenes", nus), ("mcap", mc)):
            from tritool.data.sources import open_source

            units = len(open_source(src, fmt).units())
            mb = sum(p.stat().st_size for p in _files(src)) / 1e6
            times = {"local_1": [], f"local_{a.ray_cpus}": [], "ray": []}
            for rep in range(a.repeats):
                for key, workers, engine in (("local_1", 1, "local"), (f"local_{a.ray_cpus}", a.ray_cpus, "local"),
                                             ("ray", 1, "ray")):
                    out = tmp / f"shards-{fmt}-{key}-{rep}"
                    times[key].append(_time_ingest(src, out, fmt, workers, engine))
                    shutil.rmtree(out)
            med = {k: statistics.median(v) for k, v in times.items()}
            local_n = med[f"local_{a.ray_cpus}"]
            results.append({"format": fmt, "units": units, "source_mb": mb, "repeats": a.repeats,
                            "ray_s": med["ray"], f"workers_{a.ray_cpus}_s": local_n, "workers_1_s": med["local_1"],
                            "all_s": times,
                            "ray_throughput_ratio": local_n / med["ray"],  # 1.0 = as fast as --workers N
                            "ray_overhead_per_unit_ms": (med["ray"] - local_n) / units * 1e3,
                            # one --workers 1 process: it keeps ~2 cores busy (adapter + writer thread)
                            "per_process_mb_s": mb / med["local_1"], "per_process_s_per_unit": med["local_1"] / units})
    finally:
        ray.shutdown()
    mcap = next(r for r in results if r["format"] == "mcap")
    # A fleet on paper: each log one unit (one task of --fleet-cpus-per-unit CPUs), run at the MCAP rate of one
    # ingest process measured here times the Ray ratio measured here; as many at once as the cluster has slots.
    slots = a.fleet_nodes * a.fleet_cores // a.fleet_cpus_per_unit
    rate = mcap["per_process_mb_s"] * min(1.0, mcap["ray_throughput_ratio"])
    log_s = a.fleet_log_gb * 1e3 / rate
    waves = -(-a.fleet_logs // slots)
    on_paper = {
        "logs": a.fleet_logs, "log_gb": a.fleet_log_gb, "nodes": a.fleet_nodes, "cores_per_node": a.fleet_cores,
        "cpus_per_unit": a.fleet_cpus_per_unit, "slots": slots, "waves": waves,
        "unit_mb_s": rate, "rate_used": "MCAP MB/s of one ingest process here (--workers 1) x min(1, Ray ratio here)",
        "hours": (waves * log_s + a.fleet_logs * per_task_ms / 1e3) / 3600,
        "scheduling_s": a.fleet_logs * per_task_ms / 1e3,
        "aggregate_write_mb_s": min(a.fleet_logs, slots) * rate,
        "assumes": "one log = one unit: a wave takes as long as one log (no straggler spread counted); the shared "
                   "file system sustains the aggregate write rate; this 2-core box's per-process rate",
    }
    return {"ray_init_s": init_s, "ray_first_ingest_s": cold_s, "ray_cpus": a.ray_cpus, "ray_noop_task_ms": per_task_ms,
            "results": results,
            "fleet_on_paper": on_paper}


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
    ap.add_argument("--engine", choices=("local", "ray"), default="local",
                    help="ray: ingest --engine ray against --workers N instead of cp (issue 25)")
    ap.add_argument("--ray-cpus", type=int, default=2, help="--engine ray: the local cluster's CPUs (= N)")
    ap.add_argument("--fleet-logs", type=int, default=1000)
    ap.add_argument("--fleet-log-gb", type=float, default=10.0, help="e.g. ~20 min of 7 cameras at 10 Hz")
    ap.add_argument("--fleet-nodes", type=int, default=100)
    ap.add_argument("--fleet-cores", type=int, default=32)
    ap.add_argument("--fleet-cpus-per-unit", type=int, default=2, help="one ingest process keeps ~2 cores busy")
    a = ap.parse_args(argv)
    copies = 1 if a.quick else a.copies
    if a.quick:
        a.repeats = 1
    results = []
    load_before = _loadavg()
    with tempfile.TemporaryDirectory(dir=ROOT / "runs" if (ROOT / "runs").exists() else None) as t:
        tmp = Path(t)
        nus, mc = build_sources(tmp, copies, a.real, a.frames_per_scene)
        if a.engine == "ray":
            report = {"benchmark": "ingest --engine ray", "baseline": f"--workers {a.ray_cpus}, same files, same run",
                      "copies": copies, "frames_per_scene": a.frames_per_scene, "cpus": os.cpu_count(),
                      **ray_comparison(a, tmp, nus, mc)}
            report["load_avg_1m"] = {"before": load_before, "after": _loadavg()}
            for r in report["results"]:
                print(f"{r['format']:9s} {r['units']} units {r['source_mb']:.1f} MB  ray {r['ray_s']:.2f} s  "
                      f"workers={a.ray_cpus} {r[f'workers_{a.ray_cpus}_s']:.2f} s  "
                      f"ratio {r['ray_throughput_ratio']:.2f}  overhead {r['ray_overhead_per_unit_ms']:.1f} ms/unit  "
                      f"one process {r['per_process_mb_s']:.1f} MB/s")
            f = report["fleet_on_paper"]
            print(f"ray no-op task {report['ray_noop_task_ms']:.2f} ms, init {report['ray_init_s']:.1f} s, first ingest "
                  f"(cold workers) {report['ray_first_ingest_s']:.2f} s; "
                  f"{f['logs']} logs x {f['log_gb']:g} GB on {f['nodes']} x {f['cores_per_node']} cores "
                  f"({f['slots']} units at once, {f['waves']} wave(s)): {f['hours']:.2f} h, "
                  f"{f['aggregate_write_mb_s'] / 1e3:.1f} GB/s written")
            if a.out:
                from tritool.atomic import write_json_atomic

                write_json_atomic(a.out, report)
            return report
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
        from tritool.atomic import write_json_atomic

        write_json_atomic(a.out, report)
    return report


if __name__ == "__main__":
    main()
