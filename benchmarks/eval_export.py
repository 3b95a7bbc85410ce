"""Eval render time per frame and export frames/s, each against a baseline measured in the same process.

    python benchmarks/eval_export.py [--preset cpu-small] [--hw 320 512] [--cams 7] [--threads 2] [--out r.json]
                                     [--quick]

- eval: rendering every camera of one frame at H x W (chunked, no grad) vs the tokenizer forward (encode)
  of the same frame: how much of eval-recon is rendering.
- export: frames/s of encode + patchify + trajectory for the bundled sample scene vs decoding and resizing
  the same frames' JPEGs alone (the floor any exporter pays).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv=None) -> dict:
    from tritool.bench.harness import machine, peak_rss_mb, time_median
    from tritool.model.autoencoder import TriplaneAutoencoder
    from tritool.model.presets import get_preset

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--preset", default="cpu-small")
    ap.add_argument("--hw", type=int, nargs=2, default=[320, 512])
    ap.add_argument("--cams", type=int, default=7)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="CI size: 64x96, 1 repeat, 2 export frames")
    ap.add_argument("--threads", type=int, default=2, help="torch intra-op threads (recorded: machine.torch_threads)")
    ap.add_argument("--out", type=Path)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    H, W = (64, 96) if a.quick else a.hw
    reps = 1 if a.quick else a.repeats
    cfg = get_preset(a.preset)
    model = TriplaneAutoencoder(cfg).eval()
    h, w = cfg.image_hw
    images = torch.rand(1, a.cams, 3, h, w)
    from tritool.bench.prefill import _ring_rig

    T = _ring_rig(a.cams, "cpu")
    K_enc = torch.tensor([[w / 2, 0, (w - 1) / 2], [0, w / 2, (h - 1) / 2], [0, 0, 1.0]]).expand(1, a.cams, 3, 3)
    K_ren = torch.tensor([[W / 2, 0, (W - 1) / 2], [0, W / 2, (H - 1) / 2], [0, 0, 1.0]]).expand(1, a.cams, 3, 3)
    with torch.no_grad():
        enc = time_median(lambda: model.encode(images, K_enc, T), reps)
        planes = model.encode(images, K_enc, T)
        ren = time_median(lambda: model.renderer.render_image(planes, K_ren, T, H, W, chunk=16384), reps)
    result = {"benchmark": "eval_export", "machine": machine(), "preset": a.preset,
              "eval": {"cams": a.cams, "resolution": f"{H}x{W}", "render_frame_s": ren["median_s"],
                       "baseline_encode_frame_s": enc["median_s"], "ratio_render_to_encode": ren["median_s"] / enc["median_s"],
                       "rays_per_s": a.cams * H * W / ren["median_s"], "peak_rss_mb": peak_rss_mb()}}

    # export throughput on the bundled sample scene, untrained weights (speed does not depend on them)
    from tritool.data.dataset import load_view
    from tritool.jobs.ingest import IngestOptions, ingest
    from tritool.data.frame_shards import ShardSet
    from tritool.data.sources import open_source
    from tritool.engine.config import get_fit_preset
    from tritool.engine.train import save_checkpoint
    from tritool.jobs.export_tokens import ExportOptions, export_tokens

    with tempfile.TemporaryDirectory() as t:
        tmp = Path(t)
        ingest(open_source(ROOT / "sample_data" / "nuscenes", "nuscenes", dict(scenes=["synth-0000"])), tmp / "s",
               IngestOptions(command="bench"))
        fcfg = get_fit_preset(a.preset)
        (tmp / "run").mkdir()
        save_checkpoint(tmp / "run" / "model.pt", model, None, 0, fcfg)
        ds = ShardSet(tmp / "s")
        n = ds.manifest["totals"]["frames"]
        t0 = time.perf_counter()
        for f in ds.iter_frames():
            for c in f.cameras:
                load_view(c, tuple(cfg.image_hw))
        decode_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        export_tokens(tmp / "run", tmp / "s", tmp / "tok", ExportOptions(patch=(8, 8, 4), command="bench"))
        export_s = time.perf_counter() - t0
    result["export"] = {"frames": n, "frames_per_s": n / export_s, "baseline_decode_frames_per_s": n / decode_s,
                        "ratio_to_decode": decode_s / export_s}
    print(json.dumps(result, indent=2))
    if a.out:
        from tritool.atomic import write_json_atomic

        write_json_atomic(a.out, result)
    return result


if __name__ == "__main__":
    main()
