"""Shared benchmark harness: warm-up, repeated timing, medians, and peak memory where it can be read."""

from __future__ import annotations

import platform
import resource
import statistics
import time
from typing import Callable

import torch


def time_median(fn: Callable[[], object], repeats: int = 5, warmup: int = 1, sync: bool = False) -> dict:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        if sync:
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if sync:
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return {"median_s": statistics.median(times), "min_s": min(times), "max_s": max(times), "repeats": repeats}


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def matmul_s(device="cpu", repeats: int = 10, warmup: int = 2) -> float:
    """Seconds per 1024x1024 @ 1024x1024 float32 matmul on `device`, the machine's speed right then: the baseline
    the model benchmarks divide by, so their ratios hold on a busier or faster machine."""
    import torch

    dev = torch.device(device)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    a = torch.randn(1024, 1024, device=dev)
    for _ in range(warmup):
        a @ a
    sync()
    t = time.perf_counter()
    for _ in range(repeats):
        a @ a
    sync()
    return (time.perf_counter() - t) / repeats


def machine() -> dict:
    import os

    info = {"platform": platform.platform(), "python": platform.python_version(), "torch": torch.__version__,
            "cpus": os.cpu_count(), "torch_threads": torch.get_num_threads()}
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    return info


def run_case_subprocess(script: str, case: dict, env: dict, timeout: float) -> tuple[dict | None, str | None]:
    """Run `python script --worker JSON(case)` in a fresh process (clean peak-memory numbers).

    The worker prints its result as JSON on its last stdout line. Returns (result with wall_s, None) or
    (None, a one-line reason)."""
    import json
    import subprocess
    import sys

    t = time.perf_counter()
    try:
        proc = subprocess.run([sys.executable, script, "--worker", json.dumps(case)], env=env,
                              capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return None, f"timed out after {timeout:.0f} s"
    if proc.returncode != 0:
        return None, (proc.stderr.strip().splitlines() or ["?"])[-1]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    result["wall_s"] = time.perf_counter() - t
    return result, None
