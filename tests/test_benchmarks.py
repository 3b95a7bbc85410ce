"""Benchmarks run in CI-sized configurations (smoke test: they work and report; no timing assertions)."""

import json
import subprocess
import sys

from tritool.bench.prefill import PrefillConfig, run_prefill, token_counts
from tritool.tokens.budget import token_budget


def test_prefill_token_counts_equal_tokens_info():
    assert token_counts(4, 6, (96, 96, 48), (8, 8, 8)) == {"triplane": 180 * 6, "baseline": 160 * 4 * 6, "halfplane": True}
    assert token_counts(7, 1, (96, 96, 48), (4, 6, 6))["triplane"] == token_budget(patch=(4, 6, 6))["per_timestep"] == 704
    res = run_prefill(PrefillConfig(cams=[4], frames=[1, 2], repeats=1, warmup=0, image_hw=(32, 48)))
    for r in res["results"]:
        n = token_budget((96, 96, 48), tuple(r["patch"]), halfplane=True, cams=4)["per_timestep"]
        assert r["tokens"] == {"triplane": n * r["frames"], "baseline": 640 * r["frames"]}
        assert r["total_s"]["triplane"] > 0 and r["prefill_ratio"] > 0


def test_run_all_quick(repo_root, tmp_path):
    out = tmp_path / "bench.json"
    p = subprocess.run([sys.executable, str(repo_root / "benchmarks" / "run_all.py"), "--quick", "--out", str(out)],
                       capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-2000:]
    report = json.loads(out.read_text())
    for name, entry in report["benchmarks"].items():
        assert entry["returncode"] == 0 and "result" in entry, (name, entry.get("stderr_tail"))
