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


def test_generalisation_study_tiny(repo_root, tmp_path):
    """benchmarks/generalisation.py end to end at a tiny size: two nested training sets (1 and 2 scenes) scored on
    the same held-out scene, which neither trains on; a rerun reuses every finished step."""
    sys.path.insert(0, str(repo_root / "benchmarks"))
    from fit_busy import QUICK_SET

    cmd = [sys.executable, str(repo_root / "benchmarks" / "generalisation.py"), "--work", str(tmp_path / "g"),
           "--sizes", "1,2", "--heldout", "1", "--seed", "700", "--frames-per-scene", "2", "--image-size", "32x48",
           "--encoders", "small_cnn", "--steps", "2", "--frames", "2",
           *[a for s in QUICK_SET for a in ("--set", s)]]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    study = json.loads((tmp_path / "g" / "study.json").read_text())
    rows = [r for r in study["rows"] if r["resolution"] == "16x24"]
    assert [(r["encoder"], r["train_scenes"], r["steps"]) for r in rows] == [("small_cnn", 1, 2), ("small_cnn", 2, 2)]
    for size in (1, 2):
        cap = json.loads((tmp_path / "g" / f"small_cnn-{size}" / "capacity.json").read_text())
        assert cap["train_scenes"] == [f"synth-{700 + i:04d}" for i in range(size)]
        assert cap["heldout_scenes"] == ["synth-0702"]
    for r in rows:
        assert r["c"] is not None and r["previous_frame"] is not None and r["generalisation_loss_db"] is not None
    assert (tmp_path / "g" / "study.png").stat().st_size > 0 and "| small_cnn | 2 |" in (tmp_path / "g" / "study.md").read_text()
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0 and "$ tritool" not in again.stdout
