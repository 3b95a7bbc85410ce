"""The paper's Table 2 question on this machine: `tritool bench policy` (see tritool/bench/policy.py).

    python benchmarks/policy.py [--quick] [--work DIR] [--out r.json] [--threads 1]

Trains the same small autoregressive policy on past-only, patch, triplane and Flex tokens (3 seeds) and scores
held-out planning scenes against learning-free references (constant velocity, nearest-past futures) with
scene-bootstrap intervals; the baseline of the timing columns is the 160-patch-token policy in the same process.
--quick is the CI smoke size (numbers mean nothing); without it, the default size (README "Do the tokens drive?"
states its cost as measured).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> dict:
    from tritool.bench.policy import PolicyBenchConfig, markdown_table, run_policy_bench, write_outputs

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="CI size: 2 scenes, 1 anchor each, a few steps")
    ap.add_argument("--work", type=Path, default=None, help="work folder (default: a temporary one with --quick, "
                                                            "else runs/bench-policy)")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        work = a.work or (Path(tmp) if a.quick else Path("runs/bench-policy"))
        cfg = PolicyBenchConfig.quick(work) if a.quick else PolicyBenchConfig(work=work)
        cfg.threads = a.threads
        res = run_policy_bench(cfg, log=lambda m: print(m, flush=True))
        print(markdown_table(res, "vision"))
        print(markdown_table(res, "all"))
        if a.out:
            write_outputs(res, a.out)
    return res


if __name__ == "__main__":
    main()
