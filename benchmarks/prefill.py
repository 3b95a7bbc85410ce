"""The paper's Fig. 4 study on this machine: `tritool bench prefill` (see tritool/bench/prefill.py).

    python benchmarks/prefill.py [--quick] [--size tiny] [--out r.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> dict:
    from tritool.bench.prefill import PrefillConfig, bar_chart, run_prefill

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="CI size: 4 cameras, 1 frame, 1 repeat")
    ap.add_argument("--size", default="tiny")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", type=Path)
    a = ap.parse_args(argv)
    cfg = PrefillConfig(size=a.size, device=a.device)
    if a.quick:
        cfg.cams, cfg.frames, cfg.repeats, cfg.warmup = [4], [1], 1, 0
    res = run_prefill(cfg)
    for r in res["results"]:
        print(f"cams {r['cams']} frames {r['frames']} patch {r['patch']}: tokens {r['tokens']['triplane']} vs "
              f"{r['tokens']['baseline']}, total ratio {r['total_ratio']:.2f}, prefill ratio {r['prefill_ratio']:.2f}")
    if a.out:
        from tritool.atomic import write_json_atomic

        write_json_atomic(a.out, res)
        bar_chart(res, a.out.with_suffix(".png"))
    return res


if __name__ == "__main__":
    main()
