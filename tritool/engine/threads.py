"""How many intra-op (OpenMP) threads a training process uses, and why.

fit's tensors at `cpu-small` sizes are small: each op is a short parallel region that ends in a barrier,
and libgomp's threads spin-wait at that barrier. When another process holds a core, the spinning thread
and the one it waits for share a time slice, so a 2-thread step on a 2-core machine slows from ~0.3 s to
0.7 s with spikes of 4 s (issue 22; 12 cpu-small steps under a 2-core load: 0.71 s/step with 2 threads,
0.50 with OMP_WAIT_POLICY=PASSIVE, 0.41 with one thread; PASSIVE costs 48% on a quiet machine, and it
would have to be in the environment before torch loads libgomp). So fit measures, once at its start,
how many of its cores are idle and uses one thread per idle core (`choose_threads`), in the default
(spinning) wait policy.

The probe (`idle_cores`) reads the kernel's per-CPU time counters (/proc/stat) twice, PROBE_S apart,
for the CPUs this process may run on, while this process sleeps: the idle + iowait share of that interval
is what other processes left free. A `nice` process counts as busy: the issue measured 4 s spikes of a
2-thread fit beside a `nice -n 19` process, while benchmarks/fit_busy.py here saw none (2 threads 3.33 steps/s
beside it, 1 thread 2.85: the one case where this rule costs, 14%); beside a nice-0 process 2 threads lose
2.5x, so the rule takes the smaller worst case.
Where /proc/stat is missing (not Linux) there is no probe and every core is used (torch's own default).

The count changes output bytes (reductions split by thread), so it is part of a run: saved as
`thread_choice` (config.json and every checkpoint: the count, how it was chosen, what the probe saw; the
train config keeps what was asked, `train.threads`, None for automatic) and a resume sets the recorded
count whatever the machine, the environment or the options say.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from typing import Callable, Mapping

PROBE_S = 0.25  # how long the probe watches the CPU counters
FREE_CORE = 0.75  # a thread is worth starting on a core that is at least this idle over the probe
MAX_THREADS = 1024  # a count from a checkpoint or an option beyond this is refused (libgomp would start them)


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


def choose_threads(cores: int, idle: float | None) -> int:
    """One thread per core that was at least FREE_CORE idle (at least 1, at most `cores`); every core when
    nothing was measured. The idle share is per machine, so on a shared machine each core's share is not
    known: `idle` 1.8 of 2 cores gives 2 threads, 1.7 gives 1."""
    if idle is None:
        return cores
    return max(1, min(cores, math.floor(idle + 1 - FREE_CORE + 1e-9)))


@dataclass(frozen=True)
class ThreadChoice:
    threads: int
    chosen_by: str  # "--threads" | "OMP_NUM_THREADS" | "probe" | "the run's record"
    cores: int
    idle_cores: float | None = None  # what the probe measured (chosen_by "probe")

    def as_dict(self) -> dict:
        return {"threads": self.threads, "chosen_by": self.chosen_by, "cores": self.cores,
                "idle_cores": self.idle_cores}

    def describe(self) -> str:
        n = f"{self.threads} intra-op thread{'s' if self.threads != 1 else ''}"
        if self.chosen_by == "probe":
            idle = "not measured" if self.idle_cores is None else f"{self.idle_cores:.2f} idle"
            return f"{n} ({idle} of {self.cores} cores at start)"
        return f"{n} ({self.chosen_by})"


def check_threads(n, what: str = "--threads") -> int:
    from tritool.errors import TritoolError

    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_THREADS:
        raise TritoolError(f"{what} must be a whole number from 1 to {MAX_THREADS}, got {n!r}")
    return n


def resolve_threads(requested: int | None, env: Mapping[str, str] | None = None,
                    probe: Callable[[], float | None] | None = None) -> ThreadChoice:
    """The thread count of a new run: `requested` (--threads / train.threads), else an OMP_NUM_THREADS the
    user set (respected as torch respects it; torchrun sets 1 per rank), else the probe's choice."""
    env = os.environ if env is None else env
    cores = cores_per_process()
    if requested is not None:
        return ThreadChoice(check_threads(requested, "train.threads"), "--threads", cores)
    value = env.get("OMP_NUM_THREADS", "").strip()
    if value:
        try:
            return ThreadChoice(check_threads(int(value), "OMP_NUM_THREADS"), "OMP_NUM_THREADS", cores)
        except ValueError:
            pass  # not a number (e.g. "4,2" nested levels): torch ignores it too; measure instead
    idle = (probe or idle_cores)()
    return ThreadChoice(choose_threads(cores, idle), "probe", cores, None if idle is None else round(idle, 3))
