"""This machine as a process sees it: the cores it may run on and how idle they are right now.

Below every layer that decides something from the machine (fit's thread count, the loader's worker count,
benchmarks' records), so the data path does not import the training engine to count cores.

The probe (`idle_cores`) reads the kernel's per-CPU time counters (/proc/stat) twice, PROBE_S apart, for
the CPUs this process may run on, while this process sleeps: the idle + iowait share of that interval is
what other processes left free. A `nice` process counts as busy. Where /proc/stat is missing (not Linux)
there is no probe (None).
"""

from __future__ import annotations

import os
import time
from typing import Callable

PROBE_S = 0.25  # how long the probe watches the CPU counters


def cores_per_process() -> int:
    """The CPUs this process may run on (its affinity mask, else the machine's), split between the ranks
    torchrun started on this machine."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, cores // max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1"))))


def read_cpu_times(path: str = "/proc/stat") -> dict[int, tuple[int, int]] | None:
    """`parse_cpu_times` of /proc/stat, or None where it cannot be read."""
    try:
        with open(path) as f:
            return parse_cpu_times(f.read(1 << 20))
    except (OSError, ValueError, IndexError):
        return None


def parse_cpu_times(text: str) -> dict[int, tuple[int, int]] | None:
    """{cpu: (idle ticks, total ticks)} from /proc/stat's `cpuN` lines (idle = idle + iowait; total = user +
    nice + system + idle + iowait + irq + softirq + steal), None when there are none."""
    out = {}
    for line in text.splitlines():
        name, _, rest = line.partition(" ")
        if name.startswith("cpu") and name[3:].isdigit():
            v = [int(x) for x in rest.split()[:8]]
            out[int(name[3:])] = (v[3] + v[4], sum(v))
    return out or None


def idle_cores(sample_s: float = PROBE_S, read: Callable[[], dict | None] = read_cpu_times,
               sleep: Callable[[float], None] = time.sleep) -> float | None:
    """Idle cores among this process's CPUs over `sample_s` seconds (0 .. their number), measured while
    this process sleeps; None when the counters cannot be read."""
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    a = read()
    if a is None:
        return None
    sleep(sample_s)
    b = read()
    if b is None:
        return None
    idle = 0.0
    for cpu in (cpus if cpus is not None else sorted(a)):
        if cpu not in a or cpu not in b:
            continue
        d_idle, d_total = b[cpu][0] - a[cpu][0], b[cpu][1] - a[cpu][1]
        idle += d_idle / d_total if d_total > 0 else 1.0  # no tick at all: nothing ran on it
    return idle
