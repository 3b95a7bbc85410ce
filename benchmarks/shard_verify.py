"""What checking shards against their manifest's sha256 costs fit / eval-recon / export-tokens (issue 15
item 7), against decoding the same shards' images once, both measured in this process.

    python benchmarks/shard_verify.py [--data sample_data/nuscenes] [--repeats 5] [--out r.json] [--quick]
    python benchmarks/shard_verify.py --data ../shared/data/nuscenes-one-sample --val-scenes ''   # 1600x900 JPEGs

Ingests --data as `make demo` does (--val-scenes synth-0002), then times (median of --repeats, the
process's cache of verified shards cleared before each; files in the page cache, as on any rerun):
  verify_*_s   checking the shards a command opens against their manifest entries (size, then sha256):
               fit reads the train split's, eval-recon and export-tokens --split all every shard (eval also
               reads the training scenes for its mean-colour baseline)
  decode_all_s decoding every image of every frame once (OpenCV, as the data loader does): the least one
               epoch of fit or one eval pass pays on top
and the check's share of that decode, and of the README's demo times (fit 530 s, eval-recon 41 s).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DEMO_FIT_S, DEMO_EVAL_S = 530.0, 41.0  # README, "The demo": make demo's fit and eval-recon


def _median(fn, repeats: int) -> float:
    fn()  # warm-up: imports, the manifest's schema check (done once per process), page cache
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main(argv=None) -> dict:
    from tritool.data import frame_shards as shards_mod
    from tritool.data.images import decode_rgb
    from tritool.jobs.ingest import IngestOptions, ingest
    from tritool.data.sources import open_source

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", type=Path, default=ROOT / "sample_data" / "nuscenes")
    ap.add_argument("--val-scenes", default="synth-0002", help="as make demo; '' for the default split")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="CI size: 1 repeat")
    ap.add_argument("--out", type=Path)
    a = ap.parse_args(argv)
    repeats = 1 if a.quick else a.repeats
    with tempfile.TemporaryDirectory() as t:
        root = Path(t) / "shards"
        ingest(open_source(a.data, "auto"), root,
               IngestOptions(val_scenes=[v for v in a.val_scenes.split(",") if v] or None, command="bench"))

        ds = shards_mod.ShardSet(root, verify=False)
        res = {"data": str(a.data), "repeats": repeats}
        for split in ("train", "all"):
            keep = set(ds.scenes(split))
            mine = [i for i, s in enumerate(ds.manifest["shards"]) if keep.intersection(s["scenes"])]

            def check(mine=mine):  # what ShardSet(verify=True) adds before the first read of each shard
                shards_mod._VERIFIED.clear()
                assert all(ds.shard_problem(i) is None for i in mine)
            res[f"verify_{split}_s"] = _median(check, repeats)
            res[f"shards_{split}"] = len(mine)
        frames = list(ds.iter_frames())
        res["frames"] = len(frames)
        res["images"] = sum(len(f.cameras) for f in frames)
        res["shard_mb"] = sum(s["bytes"] for s in ds.manifest["shards"]) / 1e6
        res["decode_all_s"] = _median(lambda: [decode_rgb(c.image_bytes, c.image_format) for f in frames
                                               for c in f.cameras], repeats)
        res["verify_all_over_decode_all"] = res["verify_all_s"] / res["decode_all_s"]
        res["verify_train_over_demo_fit"] = res["verify_train_s"] / DEMO_FIT_S
        res["verify_all_over_demo_eval"] = res["verify_all_s"] / DEMO_EVAL_S
        res["verify_mb_per_s"] = res["shard_mb"] / max(res["verify_all_s"], 1e-9)
    print(f"{res['shard_mb']:.1f} MB of shards, {res['frames']} frames, {res['images']} images: "
          f"check {res['verify_train_s'] * 1e3:.1f} ms (fit's train split) / {res['verify_all_s'] * 1e3:.1f} ms "
          f"(all shards, {res['verify_mb_per_s']:.0f} MB/s); one decode of every image {res['decode_all_s']:.2f} s "
          f"(check = {100 * res['verify_all_over_decode_all']:.1f}% of it); of make demo's fit {DEMO_FIT_S:.0f} s: "
          f"{100 * res['verify_train_over_demo_fit']:.4f}%, eval {DEMO_EVAL_S:.0f} s: "
          f"{100 * res['verify_all_over_demo_eval']:.3f}%")
    if a.out:
        from tritool.atomic import write_json_atomic

        write_json_atomic(a.out, res)
    return res


if __name__ == "__main__":
    main()
