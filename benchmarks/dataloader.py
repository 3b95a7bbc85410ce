"""Training frames per second of the data path (shard row -> model inputs), against today's path before issue 16,
in the same run.

    python benchmarks/dataloader.py [--frames 12] [--repeats 3] [--workers 0,1,2] [--out r.json] [--quick]

Data: 7-camera frames of real-size JPEGs written as shards under /tmp: the six 1600x900 nuScenes sample
images (+ CAM_FRONT again as a 7th camera), distortion-free, and the three 1920x1280 Waymo v1 cameras
(FRONT, FRONT_LEFT, FRONT_RIGHT, repeated to 7), plumb_bob-distorted, from ../shared/data (smooth synthetic
JPEGs of the same sizes when it is absent; the report says which). Each frame: 7 cameras at 320x512 or 64x96.

- new: `FrameDataset` (DCT-scaled decode, cached undistortion tables, INTER_AREA) through `FrameLoader`;
- floor (0 workers): the bare libjpeg-turbo decodes at the same DCT scales, nothing else;
- baseline: the path before issue 16, kept here verbatim: full-size cv2.imdecode + BGR->RGB, full-size
  cv2.undistort where there is distortion, INTER_AREA to the target, in the same DataLoader.

Per-frame cost with 0 workers is one core (torch and OpenCV limited to one thread), measured as this process's
CPU time per frame (wall time too): the CPU-time ratios new/baseline are the targets of issue 16 (<= 0.45 at 320x512 and <= 0.15 at 64x96 distortion-free, <= 0.3 at 320x512
distorted). With workers, the main process only receives batches; on a 2-core machine 2 workers cannot
show their full gain. Measurements of the two paths alternate, medians over repeats.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
# DataLoader workers start from a forkserver, a fresh interpreter: let it import this checkout's tritool too
os.environ["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])

from tritool.data.dataset import FrameDataset  # noqa: E402
SHARED = ROOT.parent / "shared" / "data"
TARGETS = {("nuscenes", "320x512"): 0.45, ("nuscenes", "64x96"): 0.15, ("waymo", "320x512"): 0.3}
GPU_STEP_S = (0.3, 0.5)  # paper-preset GPU step: an estimate (no GPU measurement in this benchmark)


# ------------------------------------------------------------------------------------------ the old path


def old_load_view(cam, image_hw):
    """tritool.data.dataset.load_view before issue 16 (decode_view + resize_view), verbatim in behaviour."""
    from tritool.geometry.camera import resize_intrinsics

    img = cv2.imdecode(np.frombuffer(cam.image_bytes, dtype=np.uint8), cv2.IMREAD_COLOR)
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    K = np.asarray(cam.K, dtype=np.float64)
    D = np.asarray(cam.distortion, dtype=np.float64)
    if cam.distortion_model == "plumb_bob" and np.any(D != 0):
        img = cv2.undistort(img, K, D)
    elif cam.distortion_model == "equidistant" and np.any(D != 0):
        img = cv2.fisheye.undistortImage(img, K, D[:4], Knew=K)
    h0, w0 = img.shape[:2]
    H, W = image_hw
    if (h0, w0) != (H, W):
        img = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA if H < h0 else cv2.INTER_LINEAR)
        K = resize_intrinsics(K, (h0, w0), (H, W))
    image = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).float().div_(255.0)
    return image, torch.from_numpy(K).float()


class OldFrameDataset(FrameDataset):
    """FrameDataset.__getitem__ before issue 16."""

    def __getitem__(self, i):
        frame = self.shards.read_frame(self.refs[i])
        by = {c.name: c for c in frame.cameras}
        views = [old_load_view(by[n], self.image_hw) for n in self.cameras]
        return {"images": torch.stack([v[0] for v in views]), "K": torch.stack([v[1] for v in views]),
                "T_ego_cam": torch.stack([torch.from_numpy(np.asarray(by[n].T_ego_cam)).float() for n in self.cameras]),
                "T_world_ego": torch.from_numpy(frame.T_world_ego).double(), "scene": frame.scene,
                "frame_index": frame.frame_index, "timestamp_ns": frame.timestamp_ns}


# ------------------------------------------------------------------------------------------ data


def _smooth_jpeg(h, w, seed):
    from tritool.data.images import encode_jpeg

    rng = np.random.default_rng(seed)
    img = cv2.resize(rng.integers(0, 256, (h // 16, w // 16, 3), dtype=np.uint8), (w, h), interpolation=cv2.INTER_CUBIC)
    return encode_jpeg(img, 90)


def _rig_cameras(rig: str):
    """[(name, jpeg bytes, width, height, K, distortion model, D)] x 7, and where the images came from."""
    from tritool.geometry.camera import make_K

    cams = []
    if rig == "nuscenes":
        root = SHARED / "nuscenes-one-sample"
        if (root / "v1.0-trimmed" / "sample_data.json").exists():
            rows = json.loads((root / "v1.0-trimmed" / "sample_data.json").read_text())
            cal = {c["token"]: c for c in json.loads((root / "v1.0-trimmed" / "calibrated_sensor.json").read_text())}
            rows = sorted((r for r in rows if r["filename"].startswith("samples/CAM_")), key=lambda r: r["filename"])
            for r in rows:
                K = np.array(cal[r["calibrated_sensor_token"]]["camera_intrinsic"], dtype=np.float64)
                cams.append((r["filename"].split("/")[1], (root / r["filename"]).read_bytes(), r["width"],
                             r["height"], K, "none", np.zeros(0)))
            source = str(root)
        else:
            cams = [(f"CAM_{i}", _smooth_jpeg(900, 1600, i), 1600, 900, make_K(1266.0, 1266.0, 816.0, 491.0),
                     "none", np.zeros(0)) for i in range(6)]
            source = "synthetic 1600x900 JPEGs (../shared/data absent)"
    else:
        tf = SHARED / "waymo-v1-one-frame" / "pvps_data_one_frame.tfrecord"
        if tf.exists():
            from tritool.data.sources import open_source

            src = open_source(tf.parent, "waymo-v1")
            frame = next(f for f in src.frames(src.units()[0]))
            for c in frame.cameras:
                if (c.width, c.height) == (1920, 1280):
                    cams.append((c.name, c.image_bytes, c.width, c.height, c.K, c.distortion_model, c.distortion))
            source = str(tf)
        else:
            D = np.array([0.04, -0.33, 0.001, -0.0015, 0.0])
            cams = [(f"CAM_{i}", _smooth_jpeg(1280, 1920, 10 + i), 1920, 1280, make_K(2045.0, 2045.0, 950.0, 633.0),
                     "plumb_bob", D) for i in range(3)]
            source = "synthetic 1920x1280 JPEGs, Waymo-like plumb_bob (../shared/data absent)"
    base = list(cams)
    while len(cams) < 7:  # replicate to a 7-camera rig
        name, *rest = base[len(cams) % len(base)]
        cams.append((f"{name}_{len(cams)}", *rest))
    return cams[:7], source


def write_shards(rig: str, n_frames: int, out: Path) -> str:
    from tritool.data.frame import CameraImage, Frame
    from tritool.jobs.ingest import IngestOptions, ingest
    from tritool.data.sources.base import Source, Unit
    from tritool.geometry.se3 import make_T

    cams, source = _rig_cameras(rig)
    R = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0.0]])
    t0 = 1_700_000_000_000_000_000

    class Replicated(Source):
        format = "bench"

        def units(self):
            return [Unit(id=rig, scenes=(rig,))]

        def frames(self, unit):
            for i in range(n_frames):
                ts = t0 + i * 100_000_000
                yield Frame(scene=rig, frame_index=i, timestamp_ns=ts, T_world_ego=make_T(np.eye(3), [i * 1.0, 0, 0]),
                            cameras=[CameraImage(name=name, timestamp_ns=ts, image_bytes=data, image_format="jpeg",
                                                 width=w, height=h, K=K, T_ego_cam=make_T(R, [1.5, 0, 1.6]),
                                                 distortion_model=model, distortion=D)
                                     for name, data, w, h, K, model, D in cams])

    ingest(Replicated(path=out), out, IngestOptions(command="bench"))
    return source


# ------------------------------------------------------------------------------------------ timing


def _pass_s(ds, workers: int, loader_cache: dict) -> tuple[float, float | None]:
    """(wall seconds, CPU seconds of this process or None) for one pass over every frame of ds, one frame per
    batch (fit's batch_sampler shape). With workers the CPU is spent in them: only the wall time counts.
    Workers persist across passes (started in a warm-up pass not timed here)."""
    from tritool.data.dataset import FrameLoader

    if workers == 0:
        t, c = time.perf_counter(), time.process_time()
        for i in range(len(ds)):
            ds[i]
        return time.perf_counter() - t, time.process_time() - c
    key = (id(ds), workers)
    if key not in loader_cache:
        loader_cache[key] = FrameLoader(ds, batch_sampler=[[i] for i in range(len(ds))], workers=workers)
        for _ in loader_cache[key]:  # warm-up: start the workers, fill their caches
            pass
    t = time.perf_counter()
    for _ in loader_cache[key]:
        pass
    return time.perf_counter() - t, None


def _floor_pass(ds) -> float:
    """CPU seconds of the bare libjpeg-turbo decodes of ds's JPEGs at the scale the new path picks, nothing
    else: entropy decoding is paid in full at every DCT scale, so no decode-based path can go below this."""
    import simplejpeg

    from tritool.data.images import jpeg_reduction

    frames = [ds.shards.read_frame(r) for r in ds.refs]
    c = time.process_time()
    for f in frames:
        for cam in f.cameras:
            s = jpeg_reduction((cam.height, cam.width), [ds.image_hw])
            simplejpeg.decode_jpeg(cam.image_bytes, min_height=-(-cam.height // s) if s > 1 else 0,
                                   min_width=-(-cam.width // s) if s > 1 else 0)
    return time.process_time() - c


def main(argv=None) -> dict:
    from tritool.bench.harness import machine

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--workers", default="0,1,2")
    ap.add_argument("--sizes", default="320x512,64x96")
    ap.add_argument("--quick", action="store_true", help="CI size: 2 frames, 1 repeat, 0 and 1 workers")
    ap.add_argument("--out", type=Path)
    a = ap.parse_args(argv)
    if a.quick:
        a.frames, a.repeats, a.workers = 2, 1, "0,1"
    workers = [int(w) for w in a.workers.split(",")]
    sizes = [tuple(int(v) for v in s.split("x")) for s in a.sizes.split(",")]
    torch.set_num_threads(1)  # one core for the 0-worker numbers (workers run one thread each anyway)
    cv2.setNumThreads(1)
    result = {"benchmark": "dataloader", "machine": machine(), "frames": a.frames, "repeats": a.repeats,
              "cameras": 7, "gpu_step_s_estimate": list(GPU_STEP_S), "rigs": {}, "cases": []}
    with tempfile.TemporaryDirectory(prefix="tritool-bench-dataloader-", dir="/tmp") as t:
        for rig in ("nuscenes", "waymo"):
            out = Path(t) / rig
            result["rigs"][rig] = {"images": write_shards(rig, a.frames, out),
                                   "size": "1600x900" if rig == "nuscenes" else "1920x1280",
                                   "distortion": "none" if rig == "nuscenes" else "plumb_bob"}
            for H, W in sizes:
                new_ds = FrameDataset(out, split="train", cameras="all", image_hw=(H, W))
                old_ds = OldFrameDataset(out, split="train", cameras="all", image_hw=(H, W))
                new_ds[0], old_ds[0]  # warm-up: imports, undistortion tables
                loaders: dict = {}
                for w in workers:
                    wall = {"new": [], "baseline": []}
                    cpu = {"new": [], "baseline": [], "floor": []}
                    for _ in range(a.repeats):  # alternate, so load changes on a shared machine hit both
                        for name, ds in (("baseline", old_ds), ("new", new_ds)):
                            wall_s, c = _pass_s(ds, w, loaders)
                            wall[name].append(wall_s / a.frames)
                            if c is not None:
                                cpu[name].append(c / a.frames)
                        if w == 0:
                            cpu["floor"].append(_floor_pass(new_ds) / a.frames)
                    new_s, old_s = statistics.median(wall["new"]), statistics.median(wall["baseline"])
                    case = {"rig": rig, "resolution": f"{H}x{W}", "workers": w,
                            "new_frame_s": new_s, "baseline_frame_s": old_s,
                            "new_frames_per_s": 1 / new_s, "baseline_frames_per_s": 1 / old_s,
                            "ratio_new_to_baseline": new_s / old_s}
                    line = (f"{rig:8s} {H}x{W:<4d} workers {w}: new {new_s * 1e3:7.1f} ms/frame ({1 / new_s:6.1f} fps), "
                            f"baseline {old_s * 1e3:7.1f} ms/frame, ratio {new_s / old_s:.3f}")
                    if w == 0:
                        # One core: the CPU time of this (one-thread) process per frame, which waiting for a
                        # core on a shared machine does not inflate. The targets apply to it.
                        new_c, old_c = statistics.median(cpu["new"]), statistics.median(cpu["baseline"])
                        floor_c = statistics.median(cpu["floor"])
                        case.update({"new_frame_cpu_s": new_c, "baseline_frame_cpu_s": old_c,
                                     "cpu_ratio_new_to_baseline": new_c / old_c, "floor_frame_cpu_s": floor_c,
                                     "cpu_ratio_floor_to_baseline": floor_c / old_c})
                        target = TARGETS.get((rig, f"{H}x{W}"))
                        if target is not None:
                            case["target_ratio"] = target
                            case["meets_target"] = new_c / old_c <= target
                        # cores a GPU needs: the training process + enough workers to decode a frame per step
                        case["cores_per_gpu_at_step_s"] = {str(s): 1 + math.ceil(new_c / s) for s in GPU_STEP_S}
                        line += (f"; CPU {new_c * 1e3:.1f} vs {old_c * 1e3:.1f} ms/frame, ratio {new_c / old_c:.3f}, "
                                 f"bare reduced decode {floor_c / old_c:.3f}")
                        if target is not None:
                            line += f" (target <= {target})"
                    result["cases"].append(case)
                    print(line, flush=True)
                del loaders
    print(json.dumps(result, indent=2))
    if a.out:
        from tritool.atomic import write_json_atomic

        write_json_atomic(a.out, result)
    return result


if __name__ == "__main__":
    main()
