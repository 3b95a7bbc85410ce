"""benchmarks/gpu_check.py --dry-run: every stage of the GPU check (data, ingest, fit --preset paper, eval-recon
on a held-out frame, export-tokens, bench prefill) through the same commands, tiny, on the CPU."""

import json
import subprocess
import sys


def test_gpu_check_dry_run(repo_root, tmp_path):
    out = tmp_path / "gpu_check.json"
    p = subprocess.run([sys.executable, str(repo_root / "benchmarks" / "gpu_check.py"), "--dry-run", "--out", str(out),
                        "--work", str(tmp_path / "work")], capture_output=True, text=True, timeout=1800)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    r = json.loads(out.read_text())
    st = r["stages"]
    assert r["dry_run"] is True and list(st) == ["data", "ingest", "fit", "eval", "export", "prefill_tiny"]
    assert all(s["ok"] for s in st.values()), {k: s.get("error") for k, s in st.items()}
    assert st["data"]["image_hw"] == [42, 56] and st["data"]["scenes"] == 3
    fit = st["fit"]
    assert "--preset paper" in fit["command"] and "--device cpu" in fit["command"]
    assert fit["steps_reached"] == fit["steps_planned"] == 6 and fit["time_budget"]["budget_s"] == 300.0
    assert 0 <= fit["data_wait_fraction"] <= 1 and fit["step_time_s_median"] > 0
    assert fit["gpu_max_allocated_mb"] is None and fit["autocast"].startswith("off")
    ev = st["eval"]
    assert ev["split"] == "heldout" and ev["scenes"] == ["gpu-02"] and ev["train_scenes"] == ["gpu-00", "gpu-01"]
    assert ev["frames"] == 1 and ev["cameras"] == 7 and ev["resolution"] == "42x56" and ev["psnr_mean"] > 0
    assert st["export"]["frames"] == 6  # every frame of the 3 scenes
    pre = st["prefill_tiny"]["results"]
    assert [(x["cams"], x["frames"]) for x in pre] == [(4, 1), (4, 1)] and set(r["prefill_best_total_ratio"]) == {"tiny"}
    # LPIPS runs in the dry run when the converted AlexNet weights are here, as on the GPU
    assert r["lpips"].startswith("on") or "no AlexNet weights" in r["lpips"]
